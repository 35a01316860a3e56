"""Calibrate the 450 MVA turbogenerator model (tg450) against Eckert et al.

Run from the repository root::

    .venv/bin/python docs/calibration/calibrate_tg450.py          # evaluate, print residuals (2 s)
    .venv/bin/python docs/calibration/calibrate_tg450.py --fit    # refit from tgbuild.TG450 (~2 min)
    .venv/bin/python docs/calibration/calibrate_tg450.py --write  # write model/machines/tg450*.toml

Without ``--write`` nothing under model/machines is touched. ``--write`` writes
model/machines/tg450.toml and tg450-modified.toml from the parameters (the fitted ones
with ``--fit``, else those stored in ``tgbuild.TG450``, which are the shipped ones).
``--params-out FILE`` saves the (fitted) parameters as JSON, ``--params-in FILE``
starts from such a file. To ship a refit: paste its values into ``tgbuild.TG450``.

Fit: scipy.optimize.least_squares (trust-region reflective) on the log of the adjusted
parameters (``FIT`` below; bounds keep every value plausible for the class of machine),
with a pull (``PULL`` = 0.3 per e-fold; 0.05 in the first stages) toward the start so
that under-determined directions stay put; forward-difference Jacobian on two
processes. The fit is local: it was run in stages from hand-set starting values, adding
targets and parameters as the physics required (docs/tg450.md, "How the fit was done"); rerunning it from the shipped values
reproduces them.

Targets (residual = error / scale):
* the six modes of Table 2 at 3600 rpm: frequency error / 1 %, damping-ratio error /
  half the tolerance max(30 % relative, 1 percentage point);
* horizontal SR mode at 3310 rpm (its critical speed): frequency 55.17 Hz (/ 1 %),
  damping ratio 20 % (/ 1 point);
* the same numbers kept inside ``BAND`` (85 %) of their tolerance bands (one-sided
  penalties, steep), so that the chart-shape penalties cannot push one out of them;
* the paper's mode numbers at 3600 rpm (Table 2: k = 1-5, 8): no other mode below SR h and
  exactly two between SR h and SR v, each at least ``MODE_GAP`` (3 %) away (one-sided);
* every rotor mode at 3600 and 6000 rpm (1000-6000 rpm in the report) stable with a
  damping ratio >= 0.2 %;
* thermal deflection per kelvin of SR1, SR2 at the middle of the paper's h and v
  figures (/ 2 %); it is set by the ring positions and the ring diameter D;
* the SR modes clean: >= 55 % of their kinetic energy on the slip-ring shaft (penalty);
* the shape of the paper's Figure 9 (q = 1e-3 1/s), as one-sided penalties: from the
  in-phase forward loop gain g(W) of SR1+SR2 (THEORY.md section 6) Re g > 0 below and
  < 0 above the vertical SR resonance, Im g < 0; and from the stability chart itself
  (``CHART_RPM``, dense at 5200-5450 rpm where the 87-88 Hz generator 3rd bending v mode
  crosses 1x and once turned the displacement model forward): displacement model
  backward with a margin (spiral rate omega / q <= -``DISP_MARGIN``) and its threshold at
  3600-4000 rpm three times its minimum below 3300 rpm, velocity model forward below
  4950 rpm and backward above;
* the velocity model's threshold and spiral rate at 3200, 3500, 3600 rpm within 2 % of
  those of the stage-3 model (``OBS_REF``, docs/tg450.md "How the fit was done"): the
  shipped recordings and the diagnosis tests stand on the velocity model at those speeds
  (after a refit, run recordings/make_recordings.py and the tests).

Modes are identified by shape (``tgbuild.classify``): the slip-ring shaft mode is the
h (v) mode with the largest kinetic-energy share on the slip-ring shaft; GEN 1st /
2nd bending are the lowest generator modes with U / S shape over the body.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# one BLAS thread per process: the fit runs its Jacobian on two forked processes
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

import tgbuild as tb  # noqa: E402
from model import modes, stability_chart  # noqa: E402

RPM = np.pi / 30

TABLE2 = {  # label: (Hz, damping ratio)
    "GEN1h": (9.99, 0.005), "GEN1v": (10.75, 0.003),
    "GEN2h": (26.57, 0.038), "GEN2v": (30.02, 0.002),
    "SRh": (55.19, 0.154), "SRv": (82.35, 0.025),
}
CRIT = (3310.0, 55.17, 0.20)  # rpm, Hz, damping ratio of the h SR mode at its critical speed
UM_PER_K = {"SR1": (2.8, 2.9), "SR2": (3.2, 3.3)}

# adjusted parameters: (path, lower, upper), fitted on a log scale (of -value for the
# negative speed exponent)
FIT = [
    (("ew_od",), 0.55, 0.75),
    (("seal_od",), 0.45, 0.60),
    (("DE", "kxx"), 3e8, 5e9), (("DE", "kyy"), 5e8, 1e10),
    (("DE", "cxx"), 5e5, 2e7), (("DE", "cyy"), 5e5, 2e7),
    (("NDE", "kxx"), 3e8, 5e9), (("NDE", "kyy"), 5e8, 1e10),
    (("NDE", "cxx"), 5e5, 2e7), (("NDE", "cyy"), 5e5, 2e7),
    (("END", "kxx"), 1e7, 1e9), (("END", "kyy"), 1e8, 3e9),
    (("END", "cxx"), 3e4, 2e6), (("END", "cyy"), 3e4, 2e6),
    (("ped_DE", "kx"), 5e8, 1e10), (("ped_DE", "ky"), 5e8, 2e10),
    (("ped_NDE", "kx"), 5e8, 1e10), (("ped_NDE", "ky"), 5e8, 2e10),
    (("ped_END", "kx"), 2e8, 5e9), (("ped_END", "ky"), 2e8, 5e9),
    (("sr_od",), 0.25, 0.35),
    (("sr_span",), 2.4, 3.4),
    (("sr1_pos",), 1.2, 2.6), (("sr2_pos",), 0.8, 2.2),
    (("sr_ring_mass",), 100.0, 400.0),
    (("srfan_pos",), 0.3, 2.8), (("srfan_mass",), 150.0, 400.0),
    (("end_journal_od",), 0.2, 0.3),
    (("sr_ring_od",), 0.38, 0.50),
    (("END", "ec"), -2.0, -0.3),  # speed exponent of the END bearing damping (negative)
    (("nde_ew_od",), 0.55, 0.8), (("nde_seal_od",), 0.45, 0.7),
]

# chart-shape targets from the in-phase forward loop gain g(W) of SR1+SR2 (THEORY.md s. 6):
# displacement threshold 1/Re g, velocity direction sign(Re g), acceleration threshold
# where Re g < 0, direction of the displacement model sign(Im g).
G_FORWARD_RPM = (1000, 1500, 2000, 2500, 3000, 3300, 3600, 3800, 4000, 4400, 4800)
G_BACKWARD_RPM = (5100, 5400, 5700, 6000)
PULL = 0.3  # pull toward the start per e-fold (0.05 in the first stages of the fit)
# velocity model at 3200, 3500, 3600 rpm (q = 1e-3): (threshold, spiral rate / q) of the
# stage-3 model; kept within OBS_TOL (log)
OBS_REF = {3200: (1.1522, 1.3469), 3500: (0.8943, 0.6924), 3600: (0.9607, 0.5535)}
OBS_TOL = 0.02
BAND = 0.85  # hard-ish limit: fraction of the tolerance band of Table 2 and the critical speed
DISP_MARGIN = 0.02  # displacement model: spiral rate omega / q <= -DISP_MARGIN at every chart speed
MODE_GAP = 0.03  # the nearest other mode at least 3 % above SR h (below it) and SR v (the third)
STEEP = 0.35  # Re g at 3800 rpm <= STEEP * max Re g at 2000-3000 rpm (threshold x ~3)


def get(p, path):
    for k in path[:-1]:
        p = p[k]
    return p[path[-1]]


def put(p, path, v):
    for k in path[:-1]:
        p = p[k]
    p[path[-1]] = float(v)


def pick(system, m, p):
    """Indices of the Table 2 modes in ``m`` (None if absent)."""
    g = tb.geometry(p)
    lab = tb.classify(system, m, g["body"], g["flange"][1])
    fr = tb.energy_fractions(system, m, g["flange"][1])
    out = {}
    for key in ("GEN1h", "GEN1v", "GEN2h", "GEN2v"):
        idx = [i for i, lb in enumerate(lab) if lb == key]
        out[key] = idx[0] if idx else None
    for d in "hv":
        idx = [i for i in range(len(lab)) if (m.horizontal_fraction[i] > 0.5) == (d == "h")]
        out["SR" + d] = max(idx, key=lambda i: fr[i, 1]) if idx else None
    return out


CHART_RPM = (1000, 1500, 2000, 2500, 3000, 3300, 3600, 3800, 4000, 4400, 4800, 5200, 5250, 5300, 5350, 5400,
             5450, 5600, 6000)


def _governing_omega(ch, mech):
    """Spiral rate (rad/s) of the governing (lowest-threshold) thermal mode per speed."""
    i = ch.mechanisms.index(mech)
    h = np.where(np.isnan(ch.h_star[i]), np.inf, ch.h_star[i])
    j = np.argmin(h, axis=1)
    om = ch.omega_rad_s[i][np.arange(len(j)), j]
    return np.where(np.isfinite(h.min(axis=1)), om, np.nan)


def loop_gain(system, rpms):
    """Forward loop gain of the in-phase bow (SR1 + SR2 with equal unit deflection)."""
    from model.thermal import ReducedProblem

    fwd = np.array([1, -1j, 1, -1j]) / 2
    left = np.array([1, 1j, 1, 1j]) / 2
    out = []
    for n in rpms:
        W = n * RPM
        E = ReducedProblem(system, W, ["SR1", "SR2"]).E(1j * W, derivative=False)[0]
        out.append(complex(left @ E @ fwd / 2))
    return np.array(out)


def evaluate(p, stab_speeds=(1000, 2000, 3000, 4000, 5000, 6000)):
    """Model numbers of every target."""
    s = tb.load(p)
    m = modes(s, 3600 * RPM, 16)
    idx = pick(s, m, p)
    res = {"modes": {}, "labels": idx}
    for key in TABLE2:
        i = idx[key]
        res["modes"][key] = (float(m.wd_hz[i]), float(m.damping_ratio[i])) if i is not None else (np.nan, np.nan)
    fr = tb.energy_fractions(s, m, tb.geometry(p)["flange"][1])
    res["sr_share"] = {d: float(fr[idx["SR" + d], 1]) if idx["SR" + d] is not None else 0.0 for d in "hv"}
    mc = modes(s, CRIT[0] * RPM, 16)
    i = pick(s, mc, p)["SRh"]
    res["crit"] = (float(mc.wd_hz[i]), float(mc.damping_ratio[i]))
    res["min_zeta"] = min(float(modes(s, n * RPM, 16).damping_ratio.min()) for n in stab_speeds)
    res["um_per_K"] = {h.name: tuple(float(v) for v in h.um_per_K) for h in s.hotspots}
    res["g"] = loop_gain(s, G_FORWARD_RPM + G_BACKWARD_RPM)
    ch = stability_chart(s, np.array(CHART_RPM) * RPM, q=1e-3, h_max=1e4)
    res["chart"] = {mech: (ch.governing(mech), _governing_omega(ch, mech) / 1e-3) for mech in ch.mechanisms}
    chv = stability_chart(s, np.array(sorted(OBS_REF)) * RPM, ("velocity",), q=1e-3)
    res["obs"] = (chv.governing("velocity"), _governing_omega(chv, "velocity") / 1e-3)
    res["n_below_SRh"] = int(np.sum(m.wd_hz < res["modes"]["SRh"][0] - 1e-9))
    res["order"] = tb.paper_order(s, m, idx)
    res["others_hz"] = sorted(float(m.wd_hz[i]) for i in range(len(m.wd_hz)) if i not in idx.values())
    return res


def residuals(p, x=None, x0=None, stab_speeds=(1000, 2000, 3000, 4000, 5000, 6000)):
    e = evaluate(p, stab_speeds)
    r, names = [], []

    def add(label, *values):
        r.extend(values)
        names.extend([label] * len(values))
    for key, (f, z) in TABLE2.items():
        fm, zm = e["modes"][key]
        if not np.isfinite(fm):
            add(f"{key} not found", 10.0, 10.0)
            continue
        add(f"{key} frequency", (fm - f) / f / 0.01)
        add(f"{key} damping", (zm - z) / (0.5 * max(0.3 * z, 0.01)))
    # stay inside the tolerance bands (85 % of them) of Table 2 and of the critical speed
    for key, (f, z) in TABLE2.items():
        fm, zm = e["modes"][key]
        if np.isfinite(fm):
            add(f"{key} frequency band", max(0.0, abs(fm - f) / (0.02 * f) - BAND) / 0.05)
            add(f"{key} damping band", max(0.0, abs(zm - z) / max(0.3 * z, 0.01) - BAND) / 0.05)
    add("SRh critical damping band", max(0.0, abs(e["crit"][1] - CRIT[2]) / max(0.3 * CRIT[2], 0.01) - BAND) / 0.05)
    add("SRh critical frequency", (e["crit"][0] - CRIT[1]) / CRIT[1] / 0.01)
    add("SRh critical damping", (e["crit"][1] - CRIT[2]) / 0.01)
    # clean slip-ring modes: most of their kinetic energy on the slip-ring shaft
    add("clean SR modes", *[max(0.0, 0.55 - e["sr_share"][d]) / 0.05 for d in "hv"])
    add("rotor stability", max(0.0, 0.002 - e["min_zeta"]) / 0.0005)
    # the paper's mode numbers (Table 2: k = 1-5 and 8): no other mode below SR h, exactly two
    # between SR h and SR v, each kept MODE_GAP away (sorted frequencies: continuous in p)
    oth, fh, fv = e["others_hz"], e["modes"]["SRh"][0], e["modes"]["SRv"][0]
    add("mode order: none below SR h", max(0.0, (1 + MODE_GAP) * fh - oth[0]) / (0.01 * fh))
    add("mode order: two between SR h and v", max(0.0, (1 + MODE_GAP) * fv - oth[2]) / (0.01 * fv))
    for nm, (th, tv) in UM_PER_K.items():  # within 10 % of both h and v: aim at the middle
        add(f"{nm} um/K", (e["um_per_K"][nm][0] - 0.5 * (th + tv)) / (0.5 * (th + tv)) / 0.02)
    g = e["g"]
    nf = len(G_FORWARD_RPM)
    add("loop gain: velocity forward below 4950", *[max(0.0, 0.05 - x) / 0.02 for x in g.real[:nf]])
    add("loop gain: velocity backward above", *[max(0.0, x + 0.05) / 0.02 for x in g.real[nf:]])
    add("loop gain: displacement backward", *[max(0.0, x + 0.01) / 0.01 for x in g.imag])
    i38 = G_FORWARD_RPM.index(3800)
    ref = max(g.real[G_FORWARD_RPM.index(n)] for n in (2000, 2500, 3000))
    add("loop gain: steep rise above SR h", max(0.0, g.real[i38] / ref - STEEP) / 0.05)
    # the stability chart itself (q = 1e-3 1/s): thresholds and spiral directions
    n = np.array(CHART_RPM)
    hd, od = e["chart"]["displacement"]
    hd = np.where(np.isnan(hd), 1e4, hd)
    low = np.log(hd[n <= 3300].min())
    rise = np.mean(np.log(hd[(n >= 3600) & (n <= 4000)])) - low
    add("chart: displacement x3 above SR h", max(0.0, np.log(3.0) - rise) / 0.05)
    add("chart: displacement backward", *[min(20.0, max(0.0, x + DISP_MARGIN) / 0.01) for x in od[np.isfinite(od)]])
    hv, ov = e["chart"]["velocity"]
    add("chart: velocity + below 4950, - above",
        *[min(20.0, max(0.0, 0.05 - x) / 0.02 if nn < 4950 else max(0.0, x + 0.05) / 0.02)
          for nn, x in zip(n, ov) if np.isfinite(x)])
    # the velocity model at the observed speeds as in the stage-3 model: threshold and
    # spiral rate / q
    for (hh, om), (n_, (h0, om0)) in zip(zip(*e["obs"]), sorted(OBS_REF.items())):
        add(f"velocity threshold at {n_:.0f} rpm vs OBS_REF", np.log(hh / h0) / OBS_TOL)
        add(f"velocity spiral rate at {n_:.0f} rpm vs OBS_REF", (om / om0 - 1) / OBS_TOL)
    if x is not None:
        add("pull toward the start", *(PULL * (x - x0)))
    e["residual_names"] = names
    return np.array(r), e


def report(p, e=None):
    e = e or evaluate(p)
    print(f"{'mode':8s} {'paper Hz':>9s} {'model Hz':>9s} {'err %':>7s} {'paper %':>8s} {'model %':>8s}  ok")
    for key, (f, z) in TABLE2.items():
        fm, zm = e["modes"][key]
        okf = abs(fm - f) <= 0.02 * f
        okz = abs(zm - z) <= max(0.3 * z, 0.01)
        print(f"{key:8s} {f:9.2f} {fm:9.2f} {100 * (fm - f) / f:7.2f} {100 * z:8.2f} {100 * zm:8.2f}  "
              f"{'yes' if okf and okz else 'NO'}")
    fc, zc = e["crit"]
    print(f"SRh at {CRIT[0]:.0f} rpm: {fc:.2f} Hz (1x = {CRIT[0] / 60:.2f} Hz), damping {100 * zc:.1f} % (paper ~20 %)")
    print(f"least rotor-mode damping 1000-6000 rpm: {100 * e['min_zeta']:.2f} %")
    print(f"modes below the SR h mode at 3600 rpm: {e['n_below_SRh']} (paper: 4)")
    print(f"paper's mode numbers k of the Table 2 modes at 3600 rpm: {e['order']} (paper: 1, 2, 3, 4, 5, 8); "
          f"other modes {', '.join(f'{f:.1f}' for f in e['others_hz'][:4])} Hz")
    for nm, (h, v) in e["um_per_K"].items():
        th, tv = UM_PER_K[nm]
        print(f"{nm}: {h:.3f} um/K (h) {v:.3f} (v); paper {th} / {tv}; "
              f"err {100 * (h - th) / th:+.1f} % / {100 * (v - tv) / tv:+.1f} %")


def print_residuals(r, names):
    """The residuals (error / scale) grouped by target: count, largest |r|, sum of squares."""
    groups: dict = {}
    for nm, v in zip(names, r):
        groups.setdefault(nm, []).append(float(v))
    print(f"residuals (error / scale; {len(r)} in all, sum of squares {float(np.sum(np.square(r))):.3g}):")
    print(f"  {'target':52s} {'n':>3s} {'largest':>8s} {'sum sq':>8s}")
    for nm, vs in groups.items():
        big = max(vs, key=abs)
        print(f"  {nm:52s} {len(vs):3d} {big:8.2f} {sum(v * v for v in vs):8.3g}")


_STATE: dict = {}


def _to_x(v, lo):
    """Fit variable of a parameter value: log(v), or log(-v) for negative parameters."""
    return float(np.log(v if lo > 0 else -v))


def _params(x):
    p = copy.deepcopy(_STATE["p0"])
    for (path, lo, _), v in zip(FIT, np.exp(x)):
        put(p, path, v if lo > 0 else -v)
    return p


def _fun(x):
    # the least damping falls monotonically with speed here: 3600 and 6000 rpm suffice
    return residuals(_params(x), x, _STATE["x0"], stab_speeds=(3600, 6000))[0]


def fit(p0, max_nfev=60):
    """least_squares on log(parameters); forward-difference Jacobian on 2 processes."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from scipy.optimize import least_squares

    x0 = np.array([_to_x(get(p0, path), a) for path, a, _ in FIT])
    lo = np.array([_to_x(a if a > 0 else b, a) for _, a, b in FIT])
    hi = np.array([_to_x(b if a > 0 else a, a) for _, a, b in FIT])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    _STATE.update(p0=copy.deepcopy(p0), x0=x0)
    step = 1e-3
    pool = ProcessPoolExecutor(2, mp_context=mp.get_context("fork"))

    def jac(x):
        f0 = _fun(x)
        xs = []
        for j in range(len(x)):
            xj = x.copy()
            xj[j] = x[j] + step if x[j] + step <= hi[j] else x[j] - step
            xs.append(xj)
        cols = list(pool.map(_fun, xs))
        return np.stack([(c - f0) / (xj - x).sum() for c, xj in zip(cols, xs)], axis=1)

    try:
        sol = least_squares(_fun, x0, jac=jac, bounds=(lo, hi), max_nfev=max_nfev, x_scale=1.0)
    finally:
        pool.shutdown()
    print(f"least_squares: {sol.message} ({sol.nfev} evaluations, {sol.njev} Jacobians, cost {sol.cost:.4g})")
    return _params(sol.x)


def modified(p):
    """tg450-modified: five-pad tilting-pad bearings (load between pads) at NDE and END."""
    return tb.tg450_modified(p)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", action="store_true", help="rerun the least-squares fit")
    ap.add_argument("--write", action="store_true", help="write model/machines/tg450*.toml")
    ap.add_argument("--max-nfev", type=int, default=60, help="function evaluations of the fit")
    ap.add_argument("--params-in", help="start from parameters in this JSON file (default: tgbuild.TG450)")
    ap.add_argument("--params-out", help="save the (fitted) parameters to this JSON file")
    args = ap.parse_args(argv)
    t0 = time.time()
    p = copy.deepcopy(tb.TG450)
    if args.params_in:
        p = json.loads(Path(args.params_in).read_text())
    if args.fit:
        p = fit(p, args.max_nfev)
        print("fitted parameters:")
        for path, lo, hi in FIT:
            print(f"  {'.'.join(path):16s} = {get(p, path):.4g}   [{lo:.3g}, {hi:.3g}]")
    if args.params_out:
        Path(args.params_out).write_text(json.dumps(p, indent=1))
    r, e = residuals(p)
    report(p, e)
    print_residuals(r, e["residual_names"])
    if args.write:
        out = ROOT / "model" / "machines"
        for q, hdr in ((p, tb.HEADER_450), (modified(p), tb.HEADER_450M)):
            f = out / f"{q['name']}.toml"
            f.write_text(tb.build(q, hdr))
            print(f"wrote {f.relative_to(ROOT)}")
    print(f"done in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
