"""What-if sweep benchmark: the same modifications serially, on 1 and on 2 Dask workers.

The explanation is fixed (no recording, no diagnosis): slip rings SR1+SR2, velocity heat
input, q = 1e-3 1/s, p such that h = 0.8 h* at rated speed, on the shipped tg450 (or
``--machine``). The modifications are one sweep, by default the DE bearing's direct
stiffnesses x0.5 .. x2 in 8 geometric steps (``--sweep``). Each run goes through
``monitor.apps.whatifs.run_whatifs``, the code of ``diagnose --sweep``; the cluster runs
start their LocalCluster of worker processes on 127.0.0.1 inside the timed call (as the
command does). Printed: wall time of each run, the speed-up against the serial run
measured in this same run, whether the results equal the serial ones bit for bit, and
the largest relative difference of any number. Dask starts its workers with one BLAS
thread (OMP_NUM_THREADS=1 and the like); a serial run with a multi-threaded BLAS sums in
another order, so its numbers can differ in the last digits (about 1e-13) while every
text, flag and verdict is the same; with OMP_NUM_THREADS=1 they are bit for bit equal.

    python benchmarks/bench_whatif.py [--machine tg450] [--sweep KEY=START:STOP:N[:log]] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import model  # noqa: E402
from monitor.apps.whatifs import run_whatifs  # noqa: E402
from monitor.diagnosis.whatif import baseline_study, study_grid, sweep_modifications  # noqa: E402


def _max_rel_diff(a, b) -> float:
    """Largest |a - b| / max(|a|, |b|) over the numbers of two equal-shaped JSON values;
    inf when anything but a number differs (a text, a flag, a shape)."""
    if isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys():
        return max((_max_rel_diff(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return max((_max_rel_diff(x, y) for x, y in zip(a, b)), default=0.0)
    if isinstance(a, float) and isinstance(b, float) and a != b:
        return abs(a - b) / max(abs(a), abs(b))
    return 0.0 if a == b else float("inf")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="tg450")
    ap.add_argument("--sweep", default="bearing.DE.kxx_factor+kyy_factor=0.5:2:8:log")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    system = model.load_machine(args.machine)
    hot = [h.name for h in system.hotspots][:2]
    mods = sweep_modifications(args.sweep)
    q = 1e-3
    rated, speeds = study_grid(system, mods[0])
    h_star = baseline_study(system, hot, "velocity", q, 1.0, rated, speeds)["h_star_rated"]
    w = rated * 3.141592653589793 / 30.0
    p = 0.8 * h_star * q / w ** 2  # h = p W^2 / q = 0.8 h* at rated speed
    runs, ref = [], None
    for label, workers in (("serial", 0), ("1 worker", 1), ("2 workers", 2)):
        t0 = time.perf_counter()
        st = run_whatifs(args.machine, system, hot, "velocity", q, p, mods, workers=workers)
        wall = time.perf_counter() - t0
        d = st.to_dict()
        d.pop("seconds"), d.pop("cluster")
        ref = d if ref is None else ref
        runs.append({"run": label, "wall_s": wall, "identical_to_serial": d == ref,
                     "max_rel_diff_to_serial": _max_rel_diff(d, ref)})
    base = runs[0]["wall_s"]
    for r in runs:
        r["speedup_vs_serial"] = base / r["wall_s"]
    out = {"machine": args.machine, "hotspots": hot, "sweep": args.sweep, "n": len(mods), "runs": runs}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"what-if sweep on {args.machine} ({'+'.join(hot)} / velocity), {len(mods)} modifications: {args.sweep}")
    print(f"{'run':<10} {'wall (s)':>9} {'vs serial':>10}  {'bit for bit':<11}  max relative difference")
    for r in runs:
        print(f"{r['run']:<10} {r['wall_s']:9.2f} {r['speedup_vs_serial']:9.2f}x  {str(r['identical_to_serial']):<11}  "
              f"{r['max_rel_diff_to_serial']:.1e}")
    return 0 if all(r["max_rel_diff_to_serial"] < 1e-9 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
