"""How the cost of one thermal solve and of one stability chart grows with the mesh.

The generator-like rotor of benchmarks/rotors.py (three bearings in pedestals, two
slip-ring hot spots) with 25, 50, 100, 200 and 400 shaft nodes (4 DOFs per node plus 6
pedestal DOFs). Per size, measured in this run with one BLAS thread:

* one thermal solve at 3600 rpm (velocity heat input, h = 4) with the fast reduced solver;
* the same with the dense reference (all eigenvalues of Eq. 8), up to ``--dense-max`` nodes;
* one stability chart, 3 mechanisms x 400 speeds (20-600 rad/s), one process.

"growth" is the local exponent d log(CPU time) / d log(nodes) against the previous size
(CPU time, best of ``--repeat``, moves less than wall time when the machine is shared). The
banded LU costs O(n b^2) and a banded solve O(n b) with bandwidth b fixed by the element
(b = 9 here), so the reduced solver and the chart should grow about linearly, the dense
solver like n^3.

    python benchmarks/bench_scaling.py [--nodes 25,50,100,200,400] [--dense-max 100] [--repeat 3] [--markdown] [--json]
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--nodes", default="25,50,100,200,400", help="comma-separated shaft node counts")
ap.add_argument("--dense-max", type=int, default=100, help="largest node count for the dense solve (default 100)")
ap.add_argument("--repeat", type=int, default=3, help="best of N for the fast timings (default 3)")
ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
ap.add_argument("--json", action="store_true", help="print one JSON object")
opts = ap.parse_args()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from rotors import generator_like  # noqa: E402

from model.series import operators  # noqa: E402
from model.stability import stability_chart  # noqa: E402
from model.thermal import shared_heat_ratio, thermal_modes  # noqa: E402


def best(fn, n):
    """(best wall s, best CPU s, result) of n runs: CPU time is less sensitive to a shared machine."""
    wall, cpu = [], []
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t), cpu.append(time.process_time() - c)
    return min(wall), min(cpu), out


W = 3600 * np.pi / 30
SPEEDS = np.linspace(20.0, 600.0, 400)
rows = []
for nodes in (int(v) for v in opts.nodes.split(",")):
    system = generator_like(nodes)
    inputs = shared_heat_ratio(system, W, "velocity", 4.0, 1e-3)
    t_fast, c_fast, fast = best(lambda: thermal_modes(system, W, inputs, "reduced"), opts.repeat)
    row = {"nodes": nodes, "dofs": system.n, "bandwidth": operators(system).kl, "thermal_fast_s": t_fast,
           "thermal_fast_cpu_s": c_fast, "thermal_dense_s": None, "thermal_dense_cpu_s": None,
           "dense_abs_diff_rad_s": None}
    if nodes <= opts.dense_max:
        t_dense, c_dense, dense = best(lambda: thermal_modes(system, W, inputs, "dense"), 1)
        row["thermal_dense_s"], row["thermal_dense_cpu_s"] = t_dense, c_dense
        row["dense_abs_diff_rad_s"] = float(np.max(np.abs(np.sort_complex(fast.eigenvalues)
                                                          - np.sort_complex(dense.eigenvalues))))
    t_chart, c_chart, chart = best(lambda: stability_chart(system, SPEEDS), opts.repeat)
    row.update({"chart_s": t_chart, "chart_cpu_s": c_chart, "chart_factorizations": chart.diagnostics["factorizations"],
                "chart_exact_cases": chart.diagnostics["exact_cases"],
                "thresholds": int(np.isfinite(chart.h_star).sum())})
    rows.append(row)

for key in ("thermal_fast_cpu_s", "thermal_dense_cpu_s", "chart_cpu_s"):
    for prev, row in zip(rows, rows[1:]):
        a, b = prev[key], row[key]
        row[key + "_growth"] = None if a is None or b is None else float(np.log(b / a) / np.log(row["nodes"] / prev["nodes"]))

if opts.json:
    print(json.dumps({"speed_rpm": 3600, "chart_speeds": len(SPEEDS), "rows": rows}))
    sys.exit(0)


def g(v, fmt):
    return "-" if v is None else format(v, fmt)


head = ["nodes", "DOFs", "band", "thermal fast ms wall/CPU", "growth", "thermal dense s wall/CPU", "growth",
        "|fast-dense| rad/s", "chart 3x400 s wall/CPU", "growth", "LU", "exact cases"]
lines = []
for r in rows:
    dense = "-" if r["thermal_dense_s"] is None else f"{r['thermal_dense_s']:.2f} / {r['thermal_dense_cpu_s']:.2f}"
    lines.append([str(r["nodes"]), str(r["dofs"]), str(r["bandwidth"]),
                  f"{r['thermal_fast_s'] * 1e3:.1f} / {r['thermal_fast_cpu_s'] * 1e3:.1f}",
                  g(r.get("thermal_fast_cpu_s_growth"), ".2f"), dense,
                  g(r.get("thermal_dense_cpu_s_growth"), ".2f"), g(r["dense_abs_diff_rad_s"], ".1e"),
                  f"{r['chart_s']:.3f} / {r['chart_cpu_s']:.3f}", g(r.get("chart_cpu_s_growth"), ".2f"),
                  str(r["chart_factorizations"]),
                  str(r["chart_exact_cases"])])
if opts.markdown:
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for line in lines:
        print("| " + " | ".join(line) + " |")
else:
    width = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(head)]
    print("  ".join(h.rjust(w) for h, w in zip(head, width)))
    for line in lines:
        print("  ".join(c.rjust(w) for c, w in zip(line, width)))
