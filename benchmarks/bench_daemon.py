"""Benchmark of the live daemon: 100 machines x 8 probes over loopback TCP.

Starts ``spiralwatch daemon`` (real tracker, MCAP sink, HTTP metrics) as a subprocess on
127.0.0.1 with ephemeral ports, then:

1. **throughput**: one client sends JSON lines as fast as TCP flow control lets it
   (every line stamped with its send time as the sample time), for ``--seconds`` or
   ``--max-samples``; the sustained rate is the daemon's own accepted counter over the
   measuring window (after a warm-up);
2. **latency**: the client sends at the plant rate (1 sample per probe per second) and
   at ``--latency-fraction`` of the measured throughput, paced, one scan of all probes
   at a time; end-to-end latency = the time of the tracker update minus the
   sample's send time, as the daemon reports it (``spiralwatch_lag_seconds`` summary
   over its last 10000 samples, scraped several times and pooled by median);

and prints samples/s, peak RSS (VmHWM of the daemon) and latency p50/p95. A scan of
800 lines shares one send time, so the latency includes the wait of a line behind the
lines of its scan. Bounded in count and time (about 100 s with the defaults); nothing
leaves 127.0.0.1.

    .venv/bin/python benchmarks/bench_daemon.py [--machines 100 --probes 8 --seconds 40]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from monitor.apps.daemon.health import http_get, metric_value, parse_metrics  # noqa: E402

CODE = ("from monitor import cmd_daemon\nfrom monitor.cli import main\n"
        "raise SystemExit(main(['daemon', '--config', {cfg!r}, '--log-level', 'warning']))")


def config_text(n_machines: int, n_probes: int, checkpoint_interval_s: float = 30.0) -> str:
    probes = ", ".join(f'"P{j + 1}"' for j in range(n_probes))
    machines = "".join(f'\n[[machine]]\nname = "M{i:03d}"\nprobes = [{probes}]\n' for i in range(n_machines))
    return f"""
[daemon]
checkpoint_dir = "state"
checkpoint_interval_s = {checkpoint_interval_s}
flush_interval_s = 1.0
[limits]
machine_rate = 0
connection_rate = 0
queue_batches = 256
{machines}
[sources.tcp]
host = "127.0.0.1"
port = 0
[sinks.mcap]
dir = "rec"
[sinks.http]
host = "127.0.0.1"
port = 0
"""


class Sender(threading.Thread):
    """Sends one line per machine and probe per step; t = send time of the step."""

    def __init__(self, addr, n_machines, n_probes, rate=None, max_samples=10**9):
        super().__init__(daemon=True)
        self.addr = addr
        self.rate = rate  # samples/s, None = as fast as possible
        self.max_samples = max_samples
        self.stop = threading.Event()
        self.sent = 0
        rng = np.random.default_rng(1)
        self.templates = []
        for i in range(n_machines):
            for j in range(n_probes):
                self.templates.append((f'{{"machine":"M{i:03d}","t":%.6f,"probe":"P{j + 1}",'
                                       '"amplitude_um_pp":%.4f,"phase_lag_deg":%.4f,"speed_rpm":3600.0}\n'))
        self.n = len(self.templates)
        self.base_a = rng.uniform(20, 60, self.n)
        self.base_p = rng.uniform(0, 360, self.n)
        self.k = 0
        self.last_t = 0.0

    def step_bytes(self) -> bytes:
        t = max(time.time(), self.last_t + 1e-6)
        self.last_t = t
        k = self.k
        self.k += 1
        # a slow forward spiral plus noise on every probe
        ang = 2 * np.pi * k / 1200.0
        a = self.base_a + 4.0 * np.cos(ang) + np.random.normal(0, 0.2, self.n)
        p = (self.base_p - np.degrees(ang) + np.random.normal(0, 0.3, self.n)) % 360.0
        return "".join(tpl % (t, ai, pi) for tpl, ai, pi in zip(self.templates, a.tolist(), p.tolist())).encode()

    def run(self):
        with socket.create_connection(self.addr) as s:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t_start = time.monotonic()
            while not self.stop.is_set() and self.sent < self.max_samples:
                if self.rate is not None:
                    due = t_start + self.sent / self.rate
                    wait = due - time.monotonic()
                    if wait > 0:
                        time.sleep(min(wait, 0.01))
                        continue
                s.sendall(self.step_bytes())
                self.sent += self.n


def scrape(port):
    status, body = http_get("127.0.0.1", port, "/metrics", timeout=30)
    assert status == 200, status
    return parse_metrics(body)


def accepted(m):
    return metric_value(m, "spiralwatch_samples_accepted_total")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", type=int, default=100)
    ap.add_argument("--probes", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=30.0, help="throughput phase (default 30 s)")
    ap.add_argument("--warmup", type=float, default=5.0)
    ap.add_argument("--max-samples", type=int, default=3_000_000)
    ap.add_argument("--latency-seconds", type=float, default=20.0, help="per latency rate (default 20 s)")
    ap.add_argument("--latency-fraction", type=float, default=0.5)
    ap.add_argument("--latency-rate", type=float, help="offered samples/s of the latency phase "
                    "(default: --latency-fraction x the measured throughput)")
    ap.add_argument("--checkpoint-interval", type=float, default=30.0)
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="spiralwatch-bench-daemon-"))
    cfg = work / "daemon.toml"
    cfg.write_text(config_text(args.machines, args.probes, args.checkpoint_interval))
    env = dict(os.environ, CI="true", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    log = open(work / "daemon.log", "wb")
    t_launch = time.monotonic()
    cmd = [sys.executable, "-c", CODE.format(cfg=str(cfg))]
    if os.environ.get("BENCH_DAEMON_CMD"):  # e.g. a profiling wrapper taking the config path
        cmd = os.environ["BENCH_DAEMON_CMD"].split() + [str(cfg)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        info = None
        while info is None:
            if proc.poll() is not None:
                raise SystemExit(f"daemon exited: {(work / 'daemon.log').read_text()[-2000:]}")
            try:
                info = json.loads((work / "state" / "daemon.json").read_text())
            except (OSError, ValueError):
                time.sleep(0.05)
        start_s = time.monotonic() - t_launch
        addr = ("127.0.0.1", info["tcp"]["port"])
        hport = info["http"]["port"]
        n_streams = args.machines * args.probes
        print(f"daemon ready in {start_s:.1f} s: {args.machines} machines x {args.probes} probes = "
              f"{n_streams} streams (pid {proc.pid})")

        # ---- 1. throughput
        snd = Sender(addr, args.machines, args.probes, rate=None, max_samples=args.max_samples)
        snd.start()
        time.sleep(args.warmup)
        m0, t0 = scrape(hport), time.monotonic()
        lat_sat = []
        while time.monotonic() - t0 < args.seconds and snd.is_alive():
            time.sleep(min(5.0, args.seconds / 4))
            m = scrape(hport)
            lat_sat.append((metric_value(m, "spiralwatch_lag_seconds", quantile="0.5"),
                            metric_value(m, "spiralwatch_lag_seconds", quantile="0.95")))
        m1, t1 = scrape(hport), time.monotonic()
        snd.stop.set()
        snd.join(30)
        rate = (accepted(m1) - accepted(m0)) / (t1 - t0)
        depth = metric_value(m1, "spiralwatch_queue_depth")
        # let the queue drain before the paced phase
        drain_t = time.monotonic()
        while True:
            m = scrape(hport)
            if accepted(m) >= snd.sent - 0.5 or time.monotonic() - drain_t > 60:
                break
            time.sleep(0.2)
        print(f"throughput: {rate:,.0f} samples/s sustained over {t1 - t0:.0f} s "
              f"({accepted(m1) - accepted(m0):,.0f} samples; {snd.sent:,} sent in total; queue depth at the end "
              f"{depth:,.0f})")
        print(f"  latency at saturation (queueing included): p50 {statistics.median(x[0] for x in lat_sat):.3f} s, "
              f"p95 {statistics.median(x[1] for x in lat_sat):.3f} s")

        # ---- 2. latency at fixed, sustainable rates: plant rate (1 Hz per probe) and a fraction
        rates = [args.latency_rate] if args.latency_rate else [float(n_streams), args.latency_fraction * rate]
        k_next, t_last = snd.k + 10, snd.last_t
        for paced in rates:
            snd2 = Sender(addr, args.machines, args.probes, rate=paced, max_samples=args.max_samples)
            snd2.k, snd2.last_t = k_next, t_last
            snd2.start()
            time.sleep(min(5.0, args.latency_seconds / 3))
            a0, ta = accepted(scrape(hport)), time.monotonic()
            lat = []
            while time.monotonic() - ta < args.latency_seconds:
                time.sleep(2.0)
                m = scrape(hport)
                lat.append((metric_value(m, "spiralwatch_lag_seconds", quantile="0.5"),
                            metric_value(m, "spiralwatch_lag_seconds", quantile="0.95")))
            a1, tb = accepted(m), time.monotonic()
            snd2.stop.set()
            snd2.join(30)
            k_next, t_last = snd2.k + 10, snd2.last_t
            p50 = statistics.median(x[0] for x in lat) * 1e3
            p95 = statistics.median(x[1] for x in lat) * 1e3
            print(f"latency at {paced:,.0f} samples/s offered ({(a1 - a0) / (tb - ta):,.0f} accepted/s, "
                  f"{paced / n_streams:.1f} Hz per probe): send -> tracker update p50 {p50:.1f} ms, p95 {p95:.1f} ms")
            time.sleep(1.0)

        m = scrape(hport)
        peak = metric_value(m, "process_peak_resident_memory_bytes")
        rej = sum(v for (n, _l), v in m.items() if n == "spiralwatch_samples_rejected_total")
        files = metric_value(m, "spiralwatch_files_written_total")
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(120)
        stop_s = time.monotonic() - t_stop
        size = sum(p.stat().st_size for p in (work / "rec").rglob("*.mcap"))
        ck = (work / "state" / "checkpoint.json").stat().st_size
        print(f"peak RSS of the daemon: {peak / 2**20:.0f} MiB; rejected {rej:.0f}; {files:.0f} MCAP files, "
              f"{size / 2**20:.1f} MiB ({size / max(accepted(m), 1):.0f} B/sample); checkpoint {ck / 2**20:.1f} MiB")
        print(f"clean stop (drain, close {files:.0f} files, final checkpoint) in {stop_s:.1f} s, exit code {rc}")
        return 0 if rc == 0 else 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
