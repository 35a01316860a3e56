"""Build the 1180 MVA, 3000 rpm machine (tg1180) and its fix (tg1180-modified).

Run from the repository root::

    .venv/bin/python docs/calibration/make_tg1180.py            # evaluate, print the checks
    .venv/bin/python docs/calibration/make_tg1180.py --fit      # retune (a few minutes)
    .venv/bin/python docs/calibration/make_tg1180.py --write    # write model/machines/tg1180*.toml

The paper (Eckert et al., section 4.4 and Table 1) gives only observations for this
machine: a backward spiral at 3000 rpm (rated), a forward one at 2350 rpm, none at
3200 rpm, and a slip-ring-shaft critical speed of 2830 rpm, removed by lengthening the
slip-ring bearing span by more than one metre. The machine is built like tg450
(tgbuild.py) with the dimensions of a 1180 MVA two-pole rotor, and tuned with
scipy.optimize.least_squares (log-parameters, weak pull to the start) to:

* the lightly damped (vertical) slip-ring-shaft mode crossing 1x at 2830 rpm with
  2.5 % damping; the heavily damped horizontal one crossing at 2500 rpm with ~15 %
  (as in tg450, the horizontal mode is the softer and more damped one);
* velocity model (q = 1e-3 1/s): forward at 2350 rpm, backward at 3000 rpm, and a
  threshold at 3200 rpm at least 1.5 times the larger of those at 2350 and 3000 rpm,
  so that one heat ratio (H_1180 below) is unstable at 2350 and 3000 but stable at 3200;
* every rotor mode stable (damping >= 0.2 %) at 1000-4000 rpm.

The modified machine is tg1180 with the END bearing 1.2 m further out (tgbuild.tg1180_modified).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import calibrate_tg450 as cal  # noqa: E402
import tgbuild as tb  # noqa: E402
from model import modes, stability_chart  # noqa: E402

RPM = np.pi / 30
CRIT_V = (2830.0, 0.025)   # rpm, damping ratio
CRIT_H = (2500.0, 0.15)
CHECK_RPM = (2350.0, 3000.0, 3200.0)
H_1180 = None  # set below from the shipped machine: see heat_ratio()

FIT = [
    (("NDE", "kxx"), 3e8, 5e9), (("NDE", "kyy"), 1e9, 2e10),
    (("END", "kxx"), 3e7, 2e9), (("END", "kyy"), 2e8, 5e9),
    (("END", "cxx"), 3e4, 3e6), (("END", "cyy"), 3e4, 3e6),
    (("ped_END", "kx"), 3e8, 8e9), (("ped_END", "ky"), 3e8, 8e9),
    (("ped_NDE", "kx"), 1e9, 2e10), (("ped_NDE", "ky"), 1e9, 2e10),
    (("sr_od",), 0.30, 0.45),
    (("sr_span",), 3.0, 4.5),
    (("sr_ring_mass",), 150.0, 500.0),
]


def sr_crossing(system, p, d, rpms):
    """Speed (rpm) and damping where the SR mode of direction d ('h'/'v') crosses 1x."""
    f, z = [], []
    for n in rpms:
        m = modes(system, n * RPM, 16)
        i = cal.pick(system, m, p)["SR" + d]
        f.append(m.wd_hz[i]), z.append(m.damping_ratio[i])
    g = np.array(f) - np.array(rpms) / 60
    for k in range(len(rpms) - 1):
        if g[k] >= 0 > g[k + 1]:
            t = g[k] / (g[k] - g[k + 1])
            return rpms[k] + t * (rpms[k + 1] - rpms[k]), z[k] + t * (z[k + 1] - z[k])
    return np.nan, np.nan


def evaluate(p):
    s = tb.load(p)
    e = {}
    for d, (n0, _) in (("v", CRIT_V), ("h", CRIT_H)):
        m = modes(s, n0 * RPM, 16)
        i = cal.pick(s, m, p)["SR" + d]
        e["at_" + d] = (float(m.wd_hz[i]), float(m.damping_ratio[i]))  # at the target crossing speed
        e["crit_" + d] = sr_crossing(s, p, d, [n0 - 150, n0 - 50, n0 + 50, n0 + 150])
    ch = stability_chart(s, np.array(CHECK_RPM) * RPM, mechanisms=("velocity",), q=1e-3, h_max=1e4)
    e["h_vel"] = ch.governing("velocity")
    e["om_vel"] = cal._governing_omega(ch, "velocity") / 1e-3
    e["min_zeta"] = min(float(modes(s, n * RPM, 16).damping_ratio.min()) for n in (1000, 3000, 4000))
    e["um_per_K"] = {h.name: float(h.um_per_K[0]) for h in s.hotspots}
    return e


def residuals(p, x=None, x0=None):
    e = evaluate(p)
    # the SR mode's damped frequency equals 1x at the target critical speed
    r = [(e["at_v"][0] - CRIT_V[0] / 60) / (CRIT_V[0] / 60) / 0.005, (e["at_v"][1] - CRIT_V[1]) / 0.005,
         (e["at_h"][0] - CRIT_H[0] / 60) / (CRIT_H[0] / 60) / 0.01, (e["at_h"][1] - CRIT_H[1]) / 0.02]
    h, om = np.where(np.isnan(e["h_vel"]), 1e4, e["h_vel"]), e["om_vel"]
    r.append(min(5.0, max(0.0, 0.05 - om[0]) / 0.05) if np.isfinite(om[0]) else 5.0)  # forward 2350
    r.append(min(5.0, max(0.0, om[1] + 0.05) / 0.05) if np.isfinite(om[1]) else 5.0)  # backward 3000
    r.append(max(0.0, np.log(1.5) - np.log(h[2] / max(h[0], h[1]))) / 0.05)           # margin at 3200
    r.append(max(0.0, 0.002 - e["min_zeta"]) / 0.0005)
    if x is not None:
        r += list(0.05 * (x - x0))
    return np.array(r), e


def heat_ratio(e):
    """A heat ratio unstable at 2350 and 3000 rpm but stable at 3200 rpm (geometric mean)."""
    h = np.where(np.isnan(e["h_vel"]), np.inf, e["h_vel"])
    lo, hi = max(h[0], h[1]), h[2]
    return float(np.sqrt(lo * hi)) if np.isfinite(hi) else 2 * lo


def report(p, e):
    cv, ch_ = e["crit_v"], e["crit_h"]
    print(f"{p['name']}: SR v mode crosses 1x at {cv[0]:.0f} rpm (paper 2830), damping {100 * cv[1]:.1f} %")
    print(f"{p['name']}: SR h mode crosses 1x at {ch_[0]:.0f} rpm, damping {100 * ch_[1]:.1f} %")
    for n, h, om in zip(CHECK_RPM, e["h_vel"], e["om_vel"]):
        d = "-" if not np.isfinite(h) else ("forward" if om > 0 else "backward")
        print(f"  velocity model at {n:.0f} rpm: threshold {h:.3g}, {d}")
    print(f"  least rotor-mode damping 1000-4000 rpm: {100 * e['min_zeta']:.2f} %;",
          "um/K:", {k: round(v, 2) for k, v in e["um_per_K"].items()})


_STATE: dict = {}


def _params(x):
    p = copy.deepcopy(_STATE["p0"])
    for (path, lo, _), v in zip(FIT, np.exp(x)):
        cal.put(p, path, v if lo > 0 else -v)
    return p


def _fun(x):
    return residuals(_params(x), x, _STATE["x0"])[0]


def fit(p0, max_nfev=40):
    from scipy.optimize import least_squares

    x0 = np.array([cal._to_x(cal.get(p0, path), a) for path, a, _ in FIT])
    lo = np.array([cal._to_x(a, a) for _, a, _ in FIT])
    hi = np.array([cal._to_x(b, a) for _, a, b in FIT])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    _STATE.update(p0=copy.deepcopy(p0), x0=x0)
    sol = least_squares(_fun, x0, bounds=(lo, hi), diff_step=1e-3, max_nfev=max_nfev)
    print(f"least_squares: {sol.message} ({sol.nfev} evaluations, cost {sol.cost:.4g})")
    return _params(sol.x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", action="store_true")
    ap.add_argument("--write", action="store_true", help="write model/machines/tg1180*.toml")
    ap.add_argument("--max-nfev", type=int, default=40)
    ap.add_argument("--params-in")
    ap.add_argument("--params-out")
    args = ap.parse_args(argv)
    t0 = time.time()
    p = json.loads(Path(args.params_in).read_text()) if args.params_in else copy.deepcopy(tb.TG1180)
    if args.fit:
        p = fit(p, args.max_nfev)
        for path, lo, hi in FIT:
            print(f"  {'.'.join(path):16s} = {cal.get(p, path):.4g}   [{lo:.3g}, {hi:.3g}]")
    if args.params_out:
        Path(args.params_out).write_text(json.dumps(p, indent=1))
    r, e = residuals(p)
    report(p, e)
    H = heat_ratio(e)
    print(f"heat ratio p W^2/q unstable at 2350 and 3000 rpm, stable at 3200 rpm: {H:.3g}")
    pm = tb.tg1180_modified(p)
    sm = tb.load(pm)
    cv = sr_crossing(sm, pm, "v", list(np.arange(1500, 3001, 100.0)))
    chh = sr_crossing(sm, pm, "h", list(np.arange(1200, 3001, 100.0)))
    chm = stability_chart(sm, np.array([3000.0]) * RPM, mechanisms=("velocity",), q=1e-3, h_max=1e4)
    print(f"{pm['name']}: SR v crossing {cv[0]:.0f} rpm, SR h crossing {chh[0]:.0f} rpm; "
          f"velocity threshold at 3000 rpm {chm.governing('velocity')[0]:.3g} (vs {H:.3g})")
    print("residuals:", np.array2string(r, precision=2))
    if args.write:
        out = ROOT / "model" / "machines"
        for q, hdr in ((p, tb.HEADER_1180), (pm, tb.HEADER_1180M)):
            f = out / f"{q['name']}.toml"
            f.write_text(tb.build(q, hdr))
            print(f"wrote {f.relative_to(ROOT)}")
    print(f"done in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
