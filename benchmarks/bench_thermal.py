"""Thermal eigenvalue and stability-chart speed (issue: model, benchmarks).

1. A 100-node generator-like rotor (406 DOFs, two slip-ring hot spots): the fast
   reduced solver against the dense reference (all eigenvalues of the 816-state
   augmented system, Eq. 8) on the same thermal eigenvalues. Target: >= 100x.
2. A full stability chart, 3 mechanisms x 400 speeds, all thermal modes, on 1 and on
   2 processes. Target: < 2 s on this 2-core machine.

Both are measured in the same run; BLAS runs single-threaded (``--threads``) because
OpenBLAS's two threads on a 2-core VM make dense timings vary by an order of magnitude.

    python benchmarks/bench_thermal.py [--threads 1] [--json]
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

args = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
args.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
args.add_argument("--repeat", type=int, default=3, help="best of N for the fast timings (default 3)")
args.add_argument("--json", action="store_true", help="print one JSON object")
opts = args.parse_args()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = str(opts.threads)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from rotors import generator_like  # noqa: E402

from model.stability import stability_chart  # noqa: E402
from model.thermal import shared_heat_ratio, thermal_modes  # noqa: E402


def best(fn, n):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


system = generator_like(100)
W = 3600 * np.pi / 30
results = {"dofs": system.n, "hotspots": len(system.hotspots), "blas_threads": opts.threads, "cases": []}
for mech, h in (("displacement", 1.0), ("velocity", 4.0), ("acceleration", 2.0)):
    inputs = shared_heat_ratio(system, W, mech, h, 1e-3)
    t_fast, fast = best(lambda: thermal_modes(system, W, inputs, "reduced"), opts.repeat)
    t_dense, dense = best(lambda: thermal_modes(system, W, inputs, "dense"), 1)
    diff = np.max(np.abs(np.sort_complex(fast.eigenvalues) - np.sort_complex(dense.eigenvalues)))
    results["cases"].append({"mechanism": mech, "h": h, "fast_s": t_fast, "dense_s": t_dense,
                             "ratio": t_dense / t_fast, "max_abs_diff_rad_s": float(diff)})
speeds = np.linspace(20.0, 600.0, 400)
chart_times = {}
for workers in (1, 2):
    t, chart = best(lambda: stability_chart(system, speeds, workers=workers), opts.repeat)
    chart_times[workers] = t
results["chart"] = {"speeds": len(speeds), "mechanisms": 3, "thermal_modes": len(system.hotspots),
                    "seconds_1_process": chart_times[1], "seconds_2_processes": chart_times[2],
                    "thresholds_found": int(np.isfinite(chart.h_star).sum()),
                    "failures": len(chart.diagnostics["failures"])}
if opts.json:
    print(json.dumps(results))
else:
    print(f"rotor: {system.n} DOFs, {len(system.hotspots)} hot spots, BLAS threads {opts.threads}")
    for c in results["cases"]:
        print(f"  {c['mechanism']:12s} h={c['h']:<4g} fast {c['fast_s'] * 1e3:7.2f} ms  dense {c['dense_s']:6.2f} s"
              f"  ratio {c['ratio']:7.0f}x  |diff| {c['max_abs_diff_rad_s']:.1e} rad/s")
    ch = results["chart"]
    print(f"  stability chart 3 x {ch['speeds']} speeds x {ch['thermal_modes']} modes: "
          f"{ch['seconds_1_process']:.2f} s (1 process), {ch['seconds_2_processes']:.2f} s (2 processes); "
          f"{ch['thresholds_found']} thresholds, {ch['failures']} failures")
