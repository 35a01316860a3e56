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

3. **RSS** over ``--minutes`` (default 2; the issue asks for 10: ``--minutes 10``) at the
   plant rate, sampled every 10 s from the daemon's own metrics;
4. **checkpoint stall and restore** of the fleet, in-process (:func:`checkpoint_bench`):
   ``--machines`` trackers of ``--probes`` probes each warmed with ``--warm-scans`` scans,
   then one periodic checkpoint while a feeder offers 800 samples/s: the time the
   checkpoint holds the event loop (sum of its steps, longest step, longest 10 ms
   heartbeat overshoot) against the baseline of encoding every tracker on the loop
   (what the daemon did before), and the restore time of the fleet from the files. The
   tracker's own state size is issue 12's: this measures the current tracker.

and prints samples/s, peak RSS (VmHWM of the daemon) and latency p50/p95. A scan of
800 lines shares one send time, so the latency includes the wait of a line behind the
lines of its scan. Bounded in count and time; nothing leaves 127.0.0.1.

    .venv/bin/python benchmarks/bench_daemon.py [--machines 100 --probes 8 --seconds 40 --minutes 10]
    .venv/bin/python benchmarks/bench_daemon.py --checkpoint-only [--warm-scans 1000]
"""

from __future__ import annotations

import argparse
import asyncio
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

CODE = ("import monitor.cli.daemon\nfrom monitor.cli import main\n"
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


def wait_ready(proc, work: Path) -> dict:
    """The daemon's runtime file (ports) once this daemon process has written it."""
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"daemon exited: {(work / 'daemon.log').read_text()[-2000:]}")
        try:
            info = json.loads((work / "state" / "daemon.json").read_text())
            if info.get("pid") == proc.pid:
                return info
        except (OSError, ValueError):
            pass
        time.sleep(0.05)


def scrape(port):
    status, body = http_get("127.0.0.1", port, "/metrics", timeout=30)
    assert status == 200, status
    return parse_metrics(body)


def accepted(m):
    return metric_value(m, "spiralwatch_samples_accepted_total")


def checkpoint_bench(n_machines: int, n_probes: int, warm_scans: int, work: Path) -> None:
    """Checkpoint stall and restore of a warmed fleet, in-process (docstring, item 4)."""
    from monitor.apps.daemon import checkpoint as dck
    from monitor.apps.daemon import core as dm
    from monitor.apps.daemon.config import load_config
    from monitor.io.records import Sample

    text = config_text(n_machines, n_probes, 3600.0).replace("[sources.tcp]", "[sources.tcp]\nidle_timeout_s = 3600")
    (work / "ck.toml").write_text(text)
    cfg = load_config(work / "ck.toml")
    d = dm.Daemon(cfg)
    d._restore(None)
    rng = np.random.default_rng(2)
    t0 = time.time() - warm_scans - 3600.0
    t_warm = time.perf_counter()
    base_a = rng.uniform(20, 60, n_probes)
    for mr in d.machines.values():  # warm every tracker directly (the daemon's path costs the same per update)
        for k in range(warm_scans):
            ang = 2 * np.pi * k / 1200.0
            for j, p in enumerate(mr.cfg.probes):
                ph = (100.0 * j - np.degrees(ang) + rng.normal(0, 0.3)) % 360.0
                mr.tracker.update(Sample(t0 + k, p, base_a[j] + 4 * np.cos(ang), ph, 3600.0))
                mr.tracker.tracker.pop_alarms()
            mr.accepted += n_probes
            mr.last_t = {p: t0 + k for p in mr.cfg.probes}
    warm_s = time.perf_counter() - t_warm
    sizes = [len(dck._encode_machine(mr.tracker, d._machine_fields(mr))) for mr in list(d.machines.values())[:3]]
    print(f"checkpoint bench: {n_machines} x {n_probes} trackers warmed with {warm_scans} scans each in "
          f"{warm_s:.0f} s; state {statistics.mean(sizes) / 2**20:.2f} MiB per machine (current tracker, issue 12)")

    # baseline: what the daemon did before, every tracker encoded on the loop
    t = time.perf_counter()
    for mr in d.machines.values():
        json.dumps(d._machine_fields(mr) | {"tracker": mr.tracker.to_dict()}, separators=(",", ":"))
    base = time.perf_counter() - t

    async def periodic():
        (cfg.checkpoint_dir / "machines").mkdir(parents=True, exist_ok=True)
        d.queue = asyncio.Queue()
        beat = asyncio.create_task(d._heartbeat())
        names = list(d.machines)
        stop = asyncio.Event()

        async def feeder():  # 800 samples/s offered while the checkpoint runs
            k = warm_scans
            while not stop.is_set():
                for name in names:
                    for p in d.machines[name].cfg.probes:
                        d.process({"machine": name, "t": t0 + k, "probe": p, "amplitude_um_pp": 30.0,
                                   "phase_lag_deg": float(k % 360), "speed_rpm": 3600.0}, "bench")
                    await asyncio.sleep(1.0 / len(names))
                k += 1

        f = asyncio.create_task(feeder())
        await asyncio.sleep(1.0)
        quiet = d.loop_lag_max  # the feeder alone: the overshoot the machine shows without a checkpoint
        await d.write_checkpoint_async()
        stop.set()
        await f
        beat.cancel()
        return quiet

    quiet = asyncio.run(periodic())
    st = d.ck_stats
    print(f"checkpoint at steady state ({st['machines_written']} machines written, {st['duration_s']:.1f} s wall): "
          f"event loop held {st['loop_s'] * 1e3:.1f} ms in total (target <= 50 ms), longest step "
          f"{st['max_step_s'] * 1e3:.1f} ms, longest heartbeat overshoot {st['loop_lag_max_s'] * 1e3:.1f} ms "
          f"(without a checkpoint: {quiet * 1e3:.1f} ms); "
          f"baseline (encode on the loop) {base * 1e3:.0f} ms: {base / max(st['loop_s'], 1e-9):.0f}x less")
    t = time.perf_counter()
    ck = dck.read_checkpoint(cfg.checkpoint_dir)
    d2 = dm.Daemon(cfg)
    d2._restore(ck)
    restore = time.perf_counter() - t
    n_ok = sum(mr.restored_clean for mr in d2.machines.values())
    print(f"restore of the fleet from the checkpoint: {restore:.2f} s (target <= 2 s); {n_ok} of "
          f"{len(d2.machines)} trackers restored")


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
    ap.add_argument("--minutes", type=float, default=2.0, help="RSS phase at the plant rate (issue: 10)")
    ap.add_argument("--warm-scans", type=int, default=600, help="scans per tracker before the checkpoint bench")
    ap.add_argument("--checkpoint-only", action="store_true", help="only the in-process checkpoint bench")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="spiralwatch-bench-daemon-"))
    if args.checkpoint_only:
        try:
            checkpoint_bench(args.machines, args.probes, args.warm_scans, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return 0
    cfg = work / "daemon.toml"
    cfg.write_text(config_text(args.machines, args.probes, args.checkpoint_interval))
    env = dict(os.environ, CI="true", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    log = open(work / "daemon.log", "wb")
    t_launch = time.monotonic()
    cmd = [sys.executable, "-c", CODE.format(cfg=str(cfg))]
    if os.environ.get("BENCH_DAEMON_CMD"):  # e.g. a profiling wrapper taking the config path
        cmd = os.environ["BENCH_DAEMON_CMD"].split() + [str(cfg)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        info = wait_ready(proc, work)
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

        # ---- 3. RSS over a bounded run at the plant rate
        snd3 = Sender(addr, args.machines, args.probes, rate=float(n_streams), max_samples=10**12)
        snd3.k, snd3.last_t = k_next, t_last
        snd3.start()
        rss = []
        t_rss = time.monotonic()
        while time.monotonic() - t_rss < args.minutes * 60:
            time.sleep(min(10.0, args.minutes * 60 / 6))
            rss.append(metric_value(scrape(hport), "process_resident_memory_bytes"))
        snd3.stop.set()
        snd3.join(30)
        print(f"RSS over {args.minutes:g} min at {n_streams} samples/s: start {rss[0] / 2**20:.0f} MiB, end "
              f"{rss[-1] / 2**20:.0f} MiB, max {max(rss) / 2**20:.0f} MiB ({len(rss)} scrapes)")
        m = scrape(hport)
        ck_loop = metric_value(m, "spiralwatch_checkpoint_loop_seconds")
        if ck_loop:
            print(f"last periodic checkpoint in the run: event loop held {ck_loop * 1e3:.1f} ms in total, "
                  f"longest heartbeat overshoot "
                  f"{metric_value(m, 'spiralwatch_checkpoint_loop_lag_max_seconds') * 1e3:.1f} ms, wall "
                  f"{metric_value(m, 'spiralwatch_checkpoint_duration_seconds'):.1f} s")
        peak = metric_value(m, "process_peak_resident_memory_bytes")
        rej = sum(v for (n, _l), v in m.items() if n == "spiralwatch_samples_rejected_total")
        files = metric_value(m, "spiralwatch_files_written_total")
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(120)
        stop_s = time.monotonic() - t_stop
        size = sum(p.stat().st_size for p in (work / "rec").rglob("*.mcap"))
        ck = sum(p.stat().st_size for p in (work / "state").rglob("*.json"))
        print(f"peak RSS of the daemon: {peak / 2**20:.0f} MiB; rejected {rej:.0f}; {files:.0f} MCAP files, "
              f"{size / 2**20:.1f} MiB ({size / max(accepted(m), 1):.0f} B/sample); checkpoint {ck / 2**20:.1f} MiB")
        print(f"clean stop (drain, close {files:.0f} files, final checkpoint) in {stop_s:.1f} s, exit code {rc}")
        # ---- restore of what this run checkpointed
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        info = wait_ready(proc, work)
        m = scrape(info["http"]["port"])
        print(f"restart: restore of the checkpoint took {metric_value(m, 'spiralwatch_restore_seconds'):.2f} s")
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
        checkpoint_bench(args.machines, args.probes, args.warm_scans, work)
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
