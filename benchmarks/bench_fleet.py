"""Fleet benchmark: one archive replayed and diagnosed on 1 and on 2 Dask workers.

The archive is N recordings (default 40) built from the shipped recordings, cycled and
renamed into per-machine folders, so each task is a real replay + diagnosis of a real
test-stand log (mixed lengths: the paper test, the modified machine, the displacement
case, the speed survey). Both runs use a LocalCluster of worker processes on 127.0.0.1
started in this run; the speed-up is wall(1 worker) / wall(2 workers), with the
serial in-process wall time beside it as the baseline of Dask's own overhead. The
results of both cluster runs must equal the serial ones (checked, printed).

Issue 18 asks for >= 1.7x on 2 cores; that needs the 2 cores free for the benchmark.

    python benchmarks/bench_fleet.py [--recordings 40] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from monitor.apps.fleet import run_fleet  # noqa: E402

SOURCES = ("paper_test_3600rpm.mcap", "modified_3600rpm.mcap", "displacement_backward.mcap", "speed_survey.mcap")


def build_archive(root: Path, n: int) -> None:
    for i in range(n):
        src = ROOT / "recordings" / SOURCES[i % len(SOURCES)]
        dst = root / f"unit{i % 8:02d}" / f"{i:03d}_{src.name}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=40)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        build_archive(root, args.recordings)
        t = time.perf_counter()
        serial = run_fleet(root, workers=0)
        t_serial = time.perf_counter() - t
        walls, same = {}, {}
        for w in (1, 2):
            t = time.perf_counter()
            res = run_fleet(root, workers=w)
            walls[w] = time.perf_counter() - t
            same[w] = res.rows == serial.rows
    out = {"recordings": args.recordings, "cpu_count": os.cpu_count(), "serial_s": t_serial,
           "one_worker_s": walls[1], "two_workers_s": walls[2], "speedup_2_vs_1": walls[1] / walls[2],
           "identical_to_serial": same[1] and same[2], "load_average_1min": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.recordings} recordings (shipped logs, replay + diagnosis each), {os.cpu_count()} cores, "
              f"1-min load average at the end {out['load_average_1min']:.1f}")
        print(f"  {'run':<22}{'wall s':>10}{'vs 1 worker':>14}")
        print(f"  {'serial (no Dask)':<22}{t_serial:>10.1f}{walls[1] / t_serial:>13.2f}x")
        print(f"  {'LocalCluster, 1 worker':<22}{walls[1]:>10.1f}{1.0:>13.2f}x")
        print(f"  {'LocalCluster, 2 workers':<22}{walls[2]:>10.1f}{out['speedup_2_vs_1']:>13.2f}x")
        print(f"  results identical to the serial run: {out['identical_to_serial']}")
    return 0 if out["identical_to_serial"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
