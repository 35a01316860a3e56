"""Thermal eigenvalue and stability-chart speed (issue: model, benchmarks).

1. A 100-node generator-like rotor (406 DOFs, two slip-ring hot spots): the fast
   reduced solver against the dense reference (all eigenvalues of the 816-state
   augmented system, Eq. 8) on the same thermal eigenvalues. Target: >= 100x.
2. A full stability chart, 3 mechanisms x 400 speeds, all thermal modes, on 1 and on
   2 processes, on the same rotor and on tg450 (1000-6000 rpm), in seconds and as a
   multiple of one dense thermal solve of that rotor measured in this run. Target: < 2 s
   wall on this 2-core machine (aim 0.5 s). The chart uses the series method (one LU
   per speed, model/series.py); its thresholds are compared with the exact reduced
   solver (``method="exact"``, one LU per evaluation) on the same speeds.

Both are measured in the same run; BLAS runs single-threaded (``--threads``) because
OpenBLAS's two threads on a 2-core VM make dense timings vary by an order of magnitude.

    python benchmarks/bench_thermal.py [--threads 1] [--repeat 3] [--json] [--no-exact]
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
args.add_argument("--no-exact", action="store_true", help="skip the exact-solver charts (they take 5-20 s each)")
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


from model import load_machine  # noqa: E402


def chart_case(system, speeds, label):
    """Chart timings (1 and 2 processes), one dense solve at the middle speed, exact check."""
    W = float(np.median(speeds))
    t_dense, _ = best(lambda: thermal_modes(system, W, shared_heat_ratio(system, W, "velocity", 1.0, 1e-3), "dense"), 1)
    out = {"rotor": label, "dofs": system.n, "speeds": len(speeds), "mechanisms": 3,
           "thermal_modes": len(system.hotspots), "dense_solve_s": t_dense}
    for workers in (1, 2):
        t, chart = best(lambda: stability_chart(system, speeds, workers=workers), opts.repeat)
        out[f"seconds_{workers}_process"] = t
        out[f"x_dense_{workers}_process"] = t / t_dense
    out["thresholds_found"] = int(np.isfinite(chart.h_star).sum())
    out["failures"] = len(chart.diagnostics["failures"])
    out["exact_cases"] = chart.diagnostics["exact_cases"]
    out["factorizations"] = chart.diagnostics["factorizations"]
    if not opts.no_exact:
        t, ex = best(lambda: stability_chart(system, speeds, method="exact"), 1)
        f = np.isfinite(ex.h_star) & np.isfinite(chart.h_star)
        Wb = np.broadcast_to(speeds[None, :, None], f.shape)[f]
        out.update({"exact_seconds": t, "same_nan_pattern": bool(np.array_equal(np.isnan(ex.h_star), np.isnan(chart.h_star))),
                    "max_rel_diff_h": float(np.max(np.abs(chart.h_star[f] / ex.h_star[f] - 1), initial=0)),
                    "max_diff_omega_over_W": float(np.max(np.abs(chart.omega_rad_s[f] - ex.omega_rad_s[f]) / Wb, initial=0))})
    return out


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
results["charts"] = [chart_case(system, np.linspace(20.0, 600.0, 400), "generator_like(100)"),
                     chart_case(load_machine("tg450"), np.linspace(1000.0, 6000.0, 400) * np.pi / 30, "tg450")]
if opts.json:
    print(json.dumps(results))
else:
    print(f"rotor: {system.n} DOFs, {len(system.hotspots)} hot spots, BLAS threads {opts.threads}")
    for c in results["cases"]:
        print(f"  {c['mechanism']:12s} h={c['h']:<4g} fast {c['fast_s'] * 1e3:7.2f} ms  dense {c['dense_s']:6.2f} s"
              f"  ratio {c['ratio']:7.0f}x  |diff| {c['max_abs_diff_rad_s']:.1e} rad/s")
    for ch in results["charts"]:
        print(f"  stability chart {ch['rotor']} ({ch['dofs']} DOFs), 3 mechanisms x {ch['speeds']} speeds x "
              f"{ch['thermal_modes']} modes: {ch['seconds_1_process']:.3f} s = {ch['x_dense_1_process']:.3f} x one dense "
              f"solve (1 process), {ch['seconds_2_process']:.3f} s = {ch['x_dense_2_process']:.3f} x (2 processes); "
              f"one dense solve {ch['dense_solve_s']:.2f} s")
        print(f"    {ch['thresholds_found']} thresholds, {ch['failures']} failures, {ch['factorizations']} LU "
              f"factorisations, {ch['exact_cases']} speed/mechanism cases sent to the exact solver")
        if "exact_seconds" in ch:
            print(f"    exact solver chart {ch['exact_seconds']:.2f} s; same NaN pattern {ch['same_nan_pattern']}, "
                  f"max |h/h_exact - 1| {ch['max_rel_diff_h']:.1e}, max |d omega|/W {ch['max_diff_omega_over_W']:.1e}")
