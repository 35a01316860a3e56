"""Campbell diagram speed against ROSS's run_campbell, measured in the same run.

The compressor fixture (ROSS's compressor_example, 56 nodes, 12 seals) at 21 speeds
from 0 to 10000 rpm. ROSS 2.3.0 runs in its own virtual environment
(benchmarks/.ross-venv, created on first use with ``plotly<6``; ROSS is never a
dependency of spiralwatch) through ross_campbell_worker.py. Both sides use one BLAS
thread. We ask ROSS for 12 frequencies (``run_campbell(..., frequencies=12)``), which
keeps the 8 lowest lateral modes among its axial and torsional ones, and spiralwatch
for 8 modes (it tracks 12). Target: >= 20x faster with the same frequencies.

    python benchmarks/bench_campbell.py [--repeat 3] [--json] [--skip-ross]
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
ap.add_argument("--skip-ross", action="store_true", help="only time spiralwatch")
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
RPM = np.linspace(0.0, 10000.0, 21)
system = load_machine(ROTOR)
times = []
for _ in range(opts.repeat):
    t = time.perf_counter()
    ours = campbell_diagram(system, RPM * np.pi / 30, 8)
    times.append(time.perf_counter() - t)
out = {"rotor": ROTOR.name, "n_speeds": len(RPM), "spiralwatch_seconds": min(times),
       "spiralwatch_method": ours.diagnostics.get("method")}
if not opts.skip_ross:
    from ross_env import run_ross_worker

    ross = run_ross_worker(HERE / "ross_campbell_worker.py",
                           [str(ROTOR), "--speeds-rpm-min", "0", "--speeds-rpm-max", "10000", "--n", str(len(RPM)),
                            "--repeat", str(opts.repeat), "--frequencies", "12", "--threads", "1"])
    out["ross_seconds"] = ross["seconds"]
    out["ross_version"] = ross["ross_version"]
    out["ratio"] = ross["seconds"] / out["spiralwatch_seconds"]
    # same frequencies: ROSS's lateral modes (run_modal, ascending) against ours sorted,
    # where the bearing and seal tables are defined (4000-10000 rpm): outside them ROSS
    # extrapolates its splines and spiralwatch holds the end values, on purpose
    rel = []
    for s, r in enumerate(ross["modal_wd_rad_s"]):
        if RPM[s] < 4000 or not len(r):
            continue
        mine = np.sort(ours.wd_rad_s[s][np.isfinite(ours.wd_rad_s[s])])[:8]
        ref = np.sort(np.asarray(r, float))[: len(mine)]
        rel.append(float(np.max(np.abs(mine / ref - 1))))
    out["max_rel_freq_diff"] = max(rel)
    out["speeds_compared"] = len(rel)
if opts.json:
    print(json.dumps(out))
else:
    print(f"compressor, {len(RPM)} speeds: spiralwatch {out['spiralwatch_seconds']:.3f} s "
          f"({out['spiralwatch_method']})")
    if "ross_seconds" in out:
        print(f"ROSS {out['ross_version']} run_campbell: {out['ross_seconds']:.2f} s -> ratio {out['ratio']:.1f}x; "
              f"max relative difference of the 8 lowest frequencies {out['max_rel_freq_diff']:.1e} "
              f"at the {out['speeds_compared']} speeds inside the bearing tables (4000-10000 rpm)")
