"""Campbell diagram speed against ROSS's run_campbell, measured in the same run.

The compressor fixture (ROSS's compressor_example, 56 nodes, 12 seals) at 21 speeds
from 0 to 10000 rpm. ROSS 2.3.0 runs in its own virtual environment
(benchmarks/.ross-venv, created on first use with ``plotly<6``; ROSS is never a
dependency of spiralwatch) through ross_campbell_worker.py. Both sides use one BLAS
thread. We ask ROSS for 12 frequencies (``run_campbell(..., frequencies=12)``), which
keeps the 8 lowest lateral modes among its axial and torsional ones, and spiralwatch
for 8 modes (it tracks 12). Target: >= 20x faster (aim 50x) with the same frequencies
(8 lowest lateral, relative difference <= 5e-3 at every speed).

The table lists per speed where the two interpolate the bearing and seal tables the
same way and where not: inside the tables spiralwatch uses PCHIP and ROSS its cubic
spline (they differ between table points); outside the tables (below 4000 rpm here) ROSS
extrapolates its spline and spiralwatch holds the end values, on purpose, so the models
differ there and the frequencies are listed but not held to 5e-3.

Without ROSS (``--skip-ross``, or when its venv cannot be installed) the ratio is taken
against the ROSS run saved in benchmarks/ross_campbell_baseline.json (``--save-baseline``
writes it), and the output says so: that ratio mixes two runs and two machine loads.

    python benchmarks/bench_campbell.py [--repeat 3] [--json] [--skip-ross] [--save-baseline]
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--repeat", type=int, default=3, help="best of N (default 3)")
ap.add_argument("--json", action="store_true", help="print one JSON object")
ap.add_argument("--skip-ross", action="store_true", help="do not run ROSS; compare with the saved baseline")
ap.add_argument("--save-baseline", action="store_true", help="save this ROSS run as the baseline")
opts = ap.parse_args()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

from model import load_machine  # noqa: E402
from model.campbell import campbell_diagram  # noqa: E402

ROTOR = HERE.parent / "tests" / "data" / "compressor.ross.toml"
BASELINE = HERE / "ross_campbell_baseline.json"
RPM = np.linspace(0.0, 10000.0, 21)
system = load_machine(ROTOR)


def time_ours(n):
    """Best wall and CPU seconds of n Campbell diagrams (and the last result)."""
    wall, cpu, res = [], [], None
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        res = campbell_diagram(system, RPM * np.pi / 30, 8)
        wall.append(time.perf_counter() - t), cpu.append(time.process_time() - c)
    return min(wall), min(cpu), res


t_wall, t_cpu, ours = time_ours(opts.repeat)
out = {"rotor": ROTOR.name, "n_speeds": len(RPM), "spiralwatch_seconds": t_wall, "spiralwatch_cpu_seconds": t_cpu,
       "spiralwatch_method": ours.diagnostics.get("method")}
ross = None
if not opts.skip_ross:
    from ross_env import run_ross_worker

    try:
        ross = run_ross_worker(HERE / "ross_campbell_worker.py",
                               [str(ROTOR), "--speeds-rpm-min", "0", "--speeds-rpm-max", "10000", "--n", str(len(RPM)),
                                "--repeat", str(opts.repeat), "--frequencies", "12", "--threads", "1"])
        out["ross_source"] = "measured in this run"
        # time ours again after ROSS: the machine load may have changed meanwhile; keep the best
        t2_wall, t2_cpu, _ = time_ours(opts.repeat)
        out["spiralwatch_seconds"] = min(out["spiralwatch_seconds"], t2_wall)
        out["spiralwatch_cpu_seconds"] = min(out["spiralwatch_cpu_seconds"], t2_cpu)
        if opts.save_baseline:
            BASELINE.write_text(json.dumps({k: ross[k] for k in ("ross_version", "seconds", "cpu_seconds", "speeds_rpm",
                                                                 "modal_wd_rad_s")},
                                           indent=1) + "\n")
    except RuntimeError as err:  # ROSS cannot be installed or run here
        out["ross_error"] = str(err).splitlines()[0]
if ross is None and BASELINE.exists():
    ross = json.loads(BASELINE.read_text())
    out["ross_source"] = f"saved baseline {BASELINE.name} (another run, another machine load)"
if ross is not None:
    out["ross_seconds"] = ross["seconds"]
    out["ross_version"] = ross["ross_version"]
    out["ratio"] = ross["seconds"] / out["spiralwatch_seconds"]
    if ross.get("cpu_seconds"):
        out["ross_cpu_seconds"] = ross["cpu_seconds"]
        out["cpu_ratio"] = ross["cpu_seconds"] / out["spiralwatch_cpu_seconds"]
    lo = max(float(t.speeds[0]) for t in system.tables) * 30 / np.pi
    hi = min(float(t.speeds[-1]) for t in system.tables) * 30 / np.pi
    rows = []
    for s, r in enumerate(ross["modal_wd_rad_s"]):
        mine = np.sort(ours.wd_rad_s[s][np.isfinite(ours.wd_rad_s[s])])[:8]
        ref = np.sort(np.asarray(r, float))[: len(mine)]
        inside = lo - 1e-6 <= RPM[s] <= hi + 1e-6
        rows.append({"rpm": float(RPM[s]), "inside_tables": bool(inside),
                     "max_rel_freq_diff": float(np.max(np.abs(mine / ref - 1))) if len(ref) else None,
                     "interpolation": "PCHIP vs ROSS spline" if inside else "held vs ROSS spline extrapolated"})
    out["table_range_rpm"] = [lo, hi]
    out["speeds"] = rows
    inside = [r["max_rel_freq_diff"] for r in rows if r["inside_tables"] and r["max_rel_freq_diff"] is not None]
    out["max_rel_freq_diff"] = max(inside)
    out["speeds_compared"] = len(inside)
    out["agree_5e-3"] = bool(out["max_rel_freq_diff"] <= 5e-3)
if opts.json:
    print(json.dumps(out))
else:
    print(f"compressor, {len(RPM)} speeds: spiralwatch {out['spiralwatch_seconds']:.3f} s wall, "
          f"{out['spiralwatch_cpu_seconds']:.3f} s CPU ({out['spiralwatch_method']})")
    if "ross_error" in out:
        print(f"ROSS could not run here: {out['ross_error']}")
    if "ross_seconds" in out:
        cpu = (f"; CPU {out['ross_cpu_seconds']:.2f} s -> {out['cpu_ratio']:.1f}x" if "cpu_ratio" in out else "")
        print(f"ROSS {out['ross_version']} run_campbell: {out['ross_seconds']:.2f} s wall ({out['ross_source']}) "
              f"-> ratio {out['ratio']:.1f}x{cpu}")
        print(f"  rpm    8 lowest lateral: max |f/f_ROSS - 1|   bearing/seal tables ({out['table_range_rpm'][0]:.0f}-"
              f"{out['table_range_rpm'][1]:.0f} rpm)")
        for r in out["speeds"]:
            d = "-" if r["max_rel_freq_diff"] is None else f"{r['max_rel_freq_diff']:.1e}"
            print(f"  {r['rpm']:5.0f}  {d:>8s}{'  ' if r['inside_tables'] else ' *'}                  "
                  f"{'inside' if r['inside_tables'] else 'outside'}: {r['interpolation']}")
        print(f"  inside the tables: max {out['max_rel_freq_diff']:.1e} at {out['speeds_compared']} speeds "
              f"({'within' if out['agree_5e-3'] else 'NOT within'} 5e-3); * = models differ on purpose")
