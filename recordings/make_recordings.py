"""Regenerate the shipped recordings from the scenario files next to them, and check them.

Run from the repository root::

    .venv/bin/python recordings/make_recordings.py            # simulate, write, read back, fit
    .venv/bin/python recordings/make_recordings.py --check    # only read back and fit
    .venv/bin/python recordings/make_recordings.py paper_test_3600rpm   # one recording

Each recording NAME is simulated from ``NAME.toml`` (the same as ``spiralwatch simulate
NAME.toml -o NAME.mcap``) and written as zstd-compressed MCAP; those listed in ``CSV``
are also written as CSV (long layout). The check reads every file back with
``monitor.io.mcapfile.read_mcap`` and fits z(t) = c + b exp((alpha + i omega) t) to the
noisy samples of one probe over the window of interest (``monitor.apps.simulate.fit_spiral``),
next to the ground truth the file carries (the model's thermal eigenvalue).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from monitor.io.mcapfile import read_mcap, write_mcap  # noqa: E402
from monitor.apps.simulate import fit_spiral, load_scenario, phasors, simulate  # noqa: E402

#: recording -> list of (probe, window start h, window end h after the start, what is fitted)
CHECKS = {
    "paper_test_3600rpm": [("NDE X", 57 / 60, 110 / 60, "brushes in: growing forward spiral"),
                           ("DE pedestal H", 57 / 60, 110 / 60, "same mode at the DE pedestal"),
                           ("NDE X", 110 / 60 + 0.01, 5.5, "brushes out: straight return")],
    "speed_survey": [("NDE X", 2.5, 4.0, "3200 rpm: limit circle"),
                     ("NDE X", 7.25, 7.6, "3500 rpm: growing"),
                     ("NDE X", 11.09, 11.42, "3600 rpm: growing")],
    "modified_3600rpm": [("NDE X", 57 / 60, 110 / 60, "brushes in: small spiral")],
    "long_steady_no_spiral": [("NDE X", 0.0, 168.0, "no spiral (a fit finds none)")],
    "displacement_backward": [("NDE X", 1.5, 4.0, "rub: backward spiral growing"),
                              ("DE X", 6.0, 9.0, "limit circle")],
}
CSV = ("paper_test_3600rpm",)
MAX_BYTES = 5_000_000


def make(name: str, here: Path = HERE) -> Path:
    sc = load_scenario(here / f"{name}.toml")
    sim = simulate(sc)
    for w in sim.warnings:
        print(f"  warning: {w}")
    rec = sim.recording
    out = here / f"{name}.mcap"
    write_mcap(out, rec.samples, events=rec.events, metadata=rec.metadata, truth=rec.truth, compression="zstd")
    if name in CSV:
        from monitor.io.csvfile import write_csv

        csv = here / f"{name}.csv"
        # samples only, no metadata line: a plain historian export that names no machine
        # (tests/test_replay.py: replay and diagnose say why they need --machine)
        write_csv(csv, rec.samples, layout="long")
        csv.chmod(0o644)  # io_csv writes through mkstemp (mode 0600)
    return out


def _straightness(t, z):
    """Largest distance of the points from the chord start-end, relative to the chord length."""
    a, b = z[0], z[-1]
    d = b - a
    if abs(d) == 0:
        return math.nan
    dist = np.abs(((z - a) * np.conj(d)).imag) / abs(d)
    return float(np.max(dist) / abs(d))


def check(name: str, here: Path = HERE) -> list[str]:
    path = here / f"{name}.mcap"
    rec = read_mcap(path)
    size = path.stat().st_size
    t0 = rec.metadata.start_time
    lines = [f"{name}: {size / 1e6:.2f} MB, {len(rec.samples)} samples, {len(rec.events)} events, "
             f"truth {0 if rec.truth is None else len(rec.truth)} rows; read report: {rec.report.summary()}"]
    if size > MAX_BYTES:
        lines.append(f"  ERROR: {size} bytes > {MAX_BYTES}")
    tr = rec.truth
    for probe, h0, h1, what in CHECKS.get(name, []):
        t, z = phasors(rec.samples, probe)
        sel = (t >= t0 + h0 * 3600) & (t <= t0 + h1 * 3600)
        ts = tr["t_s"].to_numpy()
        mid = np.argmin(np.abs(ts - (t0 + 0.5 * (h0 + h1) * 3600)))
        truth = (tr["alpha_per_s"][mid], tr["omega_rad_s"][mid], tr["period_s"][mid], tr["direction"][mid])
        if "straight" in what:
            zt = (tr[f"z_re_um[{probe}]"] + 1j * tr[f"z_im_um[{probe}]"]).to_numpy()
            ws = (ts >= t0 + h0 * 3600) & (ts <= t0 + h1 * 3600)
            start = zt[0]
            lines.append(f"  {probe:14s} {h0:5.2f}-{h1:5.2f} h  {what}: truth path off the chord by "
                         f"{_straightness(ts[ws], zt[ws]):.2e} of its length; ends {2 * abs(zt[ws][-1] - start):.2f} "
                         f"um pp from the start vector (moved {2 * abs(zt[ws][0] - start):.2f}); "
                         f"truth alpha {truth[0]:+.3e} 1/s, omega {truth[1]:+.1e}")
            continue
        try:
            f = fit_spiral(t[sel], z[sel])
            ws = (ts >= t0 + h0 * 3600) & (ts <= t0 + h1 * 3600)
            ft = fit_spiral(ts[ws], (tr[f"z_re_um[{probe}]"] + 1j * tr[f"z_im_um[{probe}]"]).to_numpy()[ws],
                            omega0=f.omega_rad_s, alpha0=f.alpha_per_s)
        except (ValueError, RuntimeError) as err:
            lines.append(f"  {probe:14s} {h0:5.2f}-{h1:5.2f} h  {what}: fit failed ({err})")
            continue
        truth = tuple(math.nan if v is None else v for v in truth[:3]) + (truth[3] or "none",)
        per_t = truth[2] / 60 if math.isfinite(truth[2]) else math.inf
        lines.append(
            f"  {probe:14s} {h0:5.2f}-{h1:5.2f} h  {what}: fit period {f.period_s / 60:7.1f} min {f.direction:8s} "
            f"alpha {f.alpha_per_s:+.2e} 1/s |b| {2 * abs(f.b):6.2f} um pp rms {f.rms_um:.2f} um  |  "
            f"model period {per_t:7.1f} min {truth[3]:8s} alpha {truth[0]:+.2e} 1/s  |  noiseless truth fit "
            f"{ft.period_s / 60:.1f} min, alpha {ft.alpha_per_s:+.2e} 1/s  (n={int(sel.sum())})")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help=f"recordings (default: all: {', '.join(CHECKS)})")
    ap.add_argument("--check", action="store_true", help="only read back and fit the existing files")
    ap.add_argument("--dir", type=Path, default=HERE, help="directory of the scenarios and outputs (default: here)")
    args = ap.parse_args(argv)
    names = args.names or list(CHECKS)
    for nm in names:
        if not args.check:
            print(f"simulating {nm} ...")
            make(nm, args.dir)
        print("\n".join(check(nm, args.dir)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
