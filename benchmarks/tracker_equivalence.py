"""Equivalence check of two SpiralTracker implementations (issue 12, the stage refactor).

Runs the tracker of a source tree on a fixed set of inputs and records what it outputs:
every distinct estimate (all fields), every alarm (with its estimate), the counters and
the segments at the end. Each run is checkpointed half-way (to_dict -> JSON ->
from_dict) and goes on with the restored tracker, so the restore is checked too. Two
recordings are then compared: strings, booleans and integers exactly, floats to 1e-12
(relative, absolute below 1).

Inputs: ~20 cases of bench_tracker.py's issue-12 matrix (dropouts, 1-8 probes, 1 s and
10 s logging), the three 20 rpm/min speed changes, the eight no-spiral streams (scaled to
0.1 day), a 2 h quiet 8-probe machine, and the shipped recordings/*.mcap (samples and
events through monitor.io.mcapfile.iter_messages).

    python benchmarks/tracker_equivalence.py record --root /path/to/tree --out ref.pkl
    python benchmarks/tracker_equivalence.py compare ref.pkl new.pkl
    python benchmarks/tracker_equivalence.py check --ref /path/to/main/tree [--ref-out ref.pkl]

``record`` imports monitor from ``--root`` (the tree's own benchmarks/bench_tracker.py
builds the cases), so run it in a subprocess per tree; ``check`` does both and compares.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parents[1]


def _bench(root: Path):
    spec = importlib.util.spec_from_file_location("bench_tracker", root / "benchmarks" / "bench_tracker.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # it puts root first on sys.path
    import monitor

    if not Path(monitor.__file__).resolve().is_relative_to(root.resolve()):
        raise SystemExit(f"monitor imported from {monitor.__file__}, not from {root}")
    return mod


def _inputs(b, n_cases: int):
    """(name, items) with items a list of ('s', Sample) or ('e', Event)."""
    cases = b.build_gap_matrix()
    cases = cases[:: max(len(cases) // n_cases, 1)][:n_cases]
    for c in cases:
        yield f"gap case {c['id']}", [("s", s) for s in b.spiral_samples(c)[0]]
    for spec in b.runup_streams():
        if spec["rate"] == 20.0:
            yield spec["name"], [("s", s) for s in b.runup_samples(spec)]
    for spec in b.no_spiral_streams(0.1):
        samples, events = b.stream_samples(spec)
        items = [(s.t, 0, ("s", s)) for s in samples] + [(e.t, -1, ("e", e)) for e in events]
        items.sort(key=lambda r: (r[0], r[1]))
        yield f"stream {spec['name']}", [r[2] for r in items]
    yield "quiet 8 probes 2 h", [("s", s) for s in b.quiet_samples(2.0, 8)]
    from monitor.io.mcapfile import iter_messages
    from monitor.io.records import Event, Sample

    for path in sorted((b.Path(b.__file__).resolve().parents[1] / "recordings").glob("*.mcap")):
        items = []
        for _topic, _t, obj in iter_messages(path):
            if isinstance(obj, Sample):
                items.append(("s", obj))
            elif isinstance(obj, Event):
                items.append(("e", obj))
        yield f"recording {path.name}", items


def record(root: Path, n_cases: int) -> dict:
    b = _bench(root)
    from monitor.tracking.tracker import SpiralTracker, TrackerConfig

    out = {}
    for name, items in _inputs(b, n_cases):
        trk = SpiralTracker(TrackerConfig())
        ests, last = [], None
        half = len(items) // 2
        c0 = time.process_time()
        for k, (kind, obj) in enumerate(items):
            if k == half:
                trk = SpiralTracker.from_dict(json.loads(json.dumps(trk.to_dict())))
                last = None
            if kind == "s":
                e = trk.update(obj)
                if e is not last:
                    last = e
                    if e is not None:
                        ests.append((k, e.to_dict()))
            else:
                trk.event(obj)
        cpu = time.process_time() - c0
        out[name] = {"estimates": ests, "alarms": [a.to_dict() for a in trk.alarms], "counters": trk.counters,
                     "segments": [s.to_dict() for s in trk.segments], "n": len(items), "cpu_s": cpu}
        print(f"  {name}: {len(items)} inputs, {len(ests)} estimates, {len(trk.alarms)} alarms, {cpu:.1f} s",
              file=sys.stderr)
    return out


def _diff(a, b, path, out, tol=1e-12):
    if len(out) >= 20:
        return
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            out.append(f"{path}: keys {sorted(set(a) ^ set(b))}")
        for k in a.keys() & b.keys():
            _diff(a[k], b[k], f"{path}.{k}", out, tol)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", out, tol)
    elif isinstance(a, float) or isinstance(b, float):
        if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or isinstance(a, bool) != isinstance(b, bool):
            out.append(f"{path}: {a!r} != {b!r}")
        elif not (a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol * max(1.0, abs(a), abs(b))):
            out.append(f"{path}: {a!r} != {b!r}")
    elif a != b or type(a) is not type(b):
        out.append(f"{path}: {a!r} != {b!r}")


def compare(ref: dict, new: dict) -> int:
    bad = 0
    if set(ref) != set(new):
        print(f"inputs differ: {sorted(set(ref) ^ set(new))}")
        bad += 1
    n_est = n_al = 0
    for name in sorted(ref.keys() & new.keys()):
        r, n = ref[name], new[name]
        diffs = []
        for key in ("estimates", "alarms", "counters", "segments"):
            _diff(r[key], n[key], key, diffs)
        n_est += len(r["estimates"])
        n_al += len(r["alarms"])
        speed = f"cpu {r['cpu_s']:.1f} -> {n['cpu_s']:.1f} s"
        if diffs:
            bad += 1
            print(f"DIFFERENT {name} ({speed}):")
            for d in diffs[:10]:
                print(f"    {d}")
        else:
            print(f"identical {name}: {len(r['estimates'])} estimates, {len(r['alarms'])} alarms ({speed})")
    cr, cn = sum(v["cpu_s"] for v in ref.values()), sum(v["cpu_s"] for v in new.values())
    vec = sum(v["n"] for v in ref.values())
    print(f"{len(ref)} inputs, {n_est} estimates, {n_al} alarms compared: {'ALL IDENTICAL' if not bad else f'{bad} DIFFER'}"
          f"; cpu {cr:.1f} s -> {cn:.1f} s ({vec / cr:.0f} -> {vec / cn:.0f} inputs/s, ratio {cr / cn:.2f}; "
          "the two runs are not interleaved)")
    return 1 if bad else 0


def _record_sub(root: Path, out: Path, n_cases: int):
    env = dict(os.environ, PYTHONPATH=str(root))
    subprocess.run([sys.executable, __file__, "record", "--root", str(root), "--out", str(out), "--cases", str(n_cases)],
                   env=env, check=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--root", type=Path, default=HERE)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--cases", type=int, default=20)
    c = sub.add_parser("compare")
    c.add_argument("ref", type=Path)
    c.add_argument("new", type=Path)
    k = sub.add_parser("check")
    k.add_argument("--ref", type=Path, required=True, help="source tree of the reference (e.g. a worktree of main)")
    k.add_argument("--ref-out", type=Path, default=None, help="reuse/keep the reference recording here")
    k.add_argument("--cases", type=int, default=20)
    a = ap.parse_args(argv)
    if a.cmd == "record":
        sys.path.insert(0, str(a.root))
        a.out.write_bytes(pickle.dumps(record(a.root, a.cases)))
        return 0
    if a.cmd == "compare":
        return compare(pickle.loads(a.ref.read_bytes()), pickle.loads(a.new.read_bytes()))
    ref_out = a.ref_out or Path("/tmp") / f"tracker_equivalence_ref_{os.getpid()}.pkl"
    if not ref_out.exists():
        _record_sub(a.ref, ref_out, a.cases)
    new_out = Path("/tmp") / f"tracker_equivalence_new_{os.getpid()}.pkl"
    _record_sub(HERE, new_out, a.cases)
    return compare(pickle.loads(ref_out.read_bytes()), pickle.loads(new_out.read_bytes()))


if __name__ == "__main__":
    sys.exit(main())
