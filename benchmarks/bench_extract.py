"""Extraction speed (issue 17): 8 probes at 25.6 kHz, one core, as a ratio to real time.

The signal: a steady 3600 rpm stretch and a 600 -> 3600 rpm run-up (both 20 s by default),
8 probe channels (1x, 2x, gap, 20 dB noise) and a keyphasor notch, synthesised with numpy.
Timed: :func:`monitor.extract.extract` per revolution (the slowest setting; per N revolutions
costs the same plus nothing), CPU time of this process (``time.process_time``), best of
``--repeat``. Printed: seconds of signal per second of CPU, for the target >= 50x, and a
baseline measured in the same run, a single pass over the same data (``X.sum(axis=1)``),
so a loaded machine shows as a slow baseline.

    OMP_NUM_THREADS=1 python benchmarks/bench_extract.py [--seconds 20] [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from monitor.extract import ProbeSignal, extract  # noqa: E402

FS = 25600.0
PROBES = 8


def signals(seconds: float, f0: float, f1: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * FS)) / FS
    f = f0 + (f1 - f0) * t / seconds
    th = 2 * np.pi * np.cumsum(f) / FS
    psi = (th + np.pi) % (2 * np.pi) - np.pi
    kp = -8 - 4 * np.clip(0.5 + psi / 0.05, 0, 1) * np.clip(0.5 + (0.25 - psi) / 0.05, 0, 1)
    kp += 0.02 * rng.standard_normal(t.size)
    X = np.empty((PROBES, t.size))
    for j in range(PROBES):
        z = (20 + 3 * j) * np.exp(-1j * np.deg2rad(40 * j))
        x = (z * np.exp(1j * th)).real + (0.2 * z * np.exp(2j * th)).real
        X[j] = -8 + 7.87e-3 * (x + abs(z) / np.sqrt(2) / 10 * rng.standard_normal(t.size))
    return kp, X


def bench(seconds: float, repeat: int) -> dict:
    out = {}
    for name, (f0, f1) in {"steady 3600 rpm": (60.0, 60.0), "run-up 600-3600 rpm": (10.0, 60.0)}.items():
        kp, X = signals(seconds, f0, f1)
        probes = [ProbeSignal(name=f"P{j}", data=X[j], um_per_unit=1 / 7.87e-3, unit="V") for j in range(PROBES)]
        best, base = np.inf, np.inf
        for _ in range(repeat):
            c = time.process_time()
            X.sum(axis=1)
            base = min(base, time.process_time() - c)
            c = time.process_time()
            ex = extract(probes, kp, FS, per_revs=1)
            best = min(best, time.process_time() - c)
        out[name] = {"signal_s": seconds, "cpu_s": best, "ratio_real_time": seconds / best,
                     "baseline_pass_s": base, "ratio_to_baseline": best / max(base, 1e-9), "vectors": ex.n}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = bench(a.seconds, a.repeat)
    if a.json:
        print(json.dumps({"schema": "spiralwatch.bench_extract/1", "probes": PROBES, "sample_rate_hz": FS,
                          "target_ratio": 50, "cases": res}))
        return 0
    print(f"extraction of {PROBES} probes at {FS / 1000:g} kHz, one core (target >= 50x real time)")
    for name, r in res.items():
        ok = "ok" if r["ratio_real_time"] >= 50 else "BELOW TARGET"
        print(f"  {name:22}: {r['ratio_real_time']:6.1f}x real time ({r['cpu_s']:.3f} s CPU for {r['signal_s']:g} s, "
              f"{r['vectors']} vectors/probe); {r['ratio_to_baseline']:.0f}x one pass over the data "
              f"({r['baseline_pass_s'] * 1e3:.1f} ms)  {ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
