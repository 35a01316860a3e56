"""Fleet benchmark: one archive replayed and diagnosed on 1 and on 2 Dask workers.

The archive is N recordings (default 40) built from the shipped recordings, cycled and
renamed into per-machine folders, so each task is a real replay + diagnosis of a real
test-stand log (mixed lengths: the paper test, the modified machine, the displacement
case, the speed survey). Both runs use a LocalCluster of worker processes on 127.0.0.1
started in this run; the speed-up is wall(1 worker) / wall(2 workers), with the
serial in-process wall time beside it as the baseline of Dask's own overhead. The
results of both cluster runs must equal the serial ones (checked, printed).

Issue 18 asks for >= 1.7x on 2 cores; that needs the 2 cores free for the benchmark.

Live part (``--live``): a real ``nats-server -js`` on 127.0.0.1 started in this run, and
``spiralwatch daemon`` processes with the NATS source and the real tracker:

1. throughput: ``--live-samples`` samples of ``--machines`` machines x ``--probes`` probes
   are published first; then 1 daemon, and (new consumers) 2 daemons (partitions 0 and
   1 of 2), read them all; the wall time runs from the daemons being ready until every
   message is acknowledged, i.e. recorded and flushed to MCAP (samples/s = samples / wall);
2. lag: samples stamped with the publish time are published at ``--rate`` samples/s for
   ``--lag-seconds`` into fresh daemons (1, then 2); lag p50/p95 is the daemons' own
   ``spiralwatch_lag_seconds`` (tracker update time minus sample time).

    python benchmarks/bench_fleet.py [--recordings 40] [--live | --live-only] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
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


# --------------------------------------------------------------------------- live: NATS into daemons


DAEMON_TOML = """
[daemon]
checkpoint_dir = "{name}/state"
flush_interval_s = 1.0
checkpoint_interval_s = 30.0
{partition}
[limits]
machine_rate = 0
queue_batches = 256
{machines}
[sources.nats]
url = "{url}"
site = "{site}"
consumer_prefix = "{name}"
[sinks.mcap]
dir = "{name}/rec"
[sinks.alarms]
path = "{name}/alarms.jsonl"
[sinks.http]
port = 0
"""
CODE = "from monitor.cli import main\nraise SystemExit(main(['daemon', '--config', {cfg!r}]))"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    """nats-server -js on 127.0.0.1 (Debian's nats-server)."""

    def __init__(self, store: Path):
        exe = shutil.which("nats-server") or "/usr/sbin/nats-server"
        self.port = _free_port()
        self.url = f"nats://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen([exe, "-js", "-a", "127.0.0.1", "-p", str(self.port), "--store_dir", str(store)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(400):
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.05)
        raise SystemExit("nats-server did not start")

    def close(self):
        self.proc.terminate()
        self.proc.wait(10)


def _machine_names(n):
    return [f"U{k:03d}" for k in range(n)]


def _spiral(k_machine, probe_j, k, t):
    """A sample dict of a slowly turning 1x vector (the tracker's ordinary work)."""
    import cmath
    import math

    z = (30 + 6 * cmath.exp(2j * math.pi * k / 300.0)) * cmath.exp(-0.5j * math.pi * probe_j + 0.1j * k_machine)
    return abs(2 * z), (-math.degrees(cmath.phase(z))) % 360.0


async def _publish(url, machines, probes, site, n_samples, rate=None, t0=None, dt=1.0):
    """Publish n_samples in scan order (all machines, all probes, then the next scan).
    ``rate`` None: as fast as possible with sample times from t0; else paced, stamped now."""
    import nats
    from nats.js.errors import NotFoundError

    nc = await nats.connect(url)
    js = nc.jetstream()
    try:
        await js.stream_info("SPIRALWATCH")
    except NotFoundError:
        await js.add_stream(name="SPIRALWATCH", subjects=["spiralwatch.>"])
    sent, k, t_start = 0, 0, time.monotonic()
    while sent < n_samples:
        t = t0 + k * dt if rate is None else time.time()
        for km, m in enumerate(machines):
            for j, p in enumerate(probes):
                a, ph = _spiral(km, j, k, t)
                msg = {"machine": m, "t": t, "probe": p, "amplitude_um_pp": a, "phase_lag_deg": ph, "speed_rpm": 3600.0}
                await nc.publish(f"spiralwatch.{site}.{m}.samples", json.dumps(msg).encode(),
                                 headers={"Nats-Msg-Id": f"{m}|{p}|{t!r}"})
                sent += 1
        k += 1
        if rate is not None:
            await nc.flush()
            wait = t_start + sent / rate - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
        elif k % 20 == 0:
            await nc.flush()
    await nc.flush()
    await nc.close()
    return sent


async def _pending(url, prefix):
    import nats

    nc = await nats.connect(url)
    js = nc.jetstream()
    infos = [c for c in await js.consumers_info("SPIRALWATCH") if c.name.startswith(prefix + "_")]
    await nc.close()
    return sum(c.num_pending + c.num_ack_pending for c in infos), len(infos)


class LiveDaemon:
    def __init__(self, work: Path, name: str, url: str, site: str, machines, probes, partition=None):
        from monitor.apps.daemon.checkpoint import RUNTIME_NAME

        ms = "".join(f'[[machine]]\nname = "{m}"\nprobes = {json.dumps(list(probes))}\n' for m in machines)
        cfg = work / f"{name}.toml"
        cfg.write_text(DAEMON_TOML.format(name=name, url=url, site=site, machines=ms,
                                          partition=f'partition = "{partition}"' if partition else ""))
        env = dict(os.environ, CI="true", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
        self.name, self.log_path = name, work / f"{name}.log"
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-c", CODE.format(cfg=str(cfg))], cwd=ROOT, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        runtime = work / name / "state" / RUNTIME_NAME
        while True:
            if self.proc.poll() is not None:
                raise SystemExit(f"daemon {name} exited: {(work / f'{name}.log').read_text()[-2000:]}")
            try:
                info = json.loads(runtime.read_text())
                if info.get("pid") == self.proc.pid:
                    self.http = info["http"]["port"]
                    return
            except (OSError, ValueError):
                pass
            time.sleep(0.05)

    def lag(self):
        from monitor.apps.daemon.health import http_get, metric_value, parse_metrics

        _status, body = http_get("127.0.0.1", self.http, "/metrics", timeout=30)
        m = parse_metrics(body)
        return (metric_value(m, "spiralwatch_lag_seconds", quantile="0.5"),
                metric_value(m, "spiralwatch_lag_seconds", quantile="0.95"))

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise SystemExit(f"daemon {self.name} did not stop on SIGTERM within 60 s; log:\n"
                             f"{self.log_path.read_text()[-3000:]}") from None
        finally:
            self.log.close()


def live_bench(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="spiralwatch-bench-fleet-"))
    broker = Broker(work / "js")
    machines = _machine_names(args.machines)
    probes = [f"P{j}" for j in range(args.probes)]
    out = {"machines": args.machines, "probes": args.probes, "samples": args.live_samples}
    try:
        t0 = time.time() - 2 * 86400
        sent = asyncio.run(_publish(broker.url, machines, probes, "tput", args.live_samples, t0=t0))
        out["samples"] = sent
        for n in (1, 2):
            name = f"tput{n}"
            ds = [LiveDaemon(work, f"{name}p{i}", broker.url, "tput", machines, probes,
                             f"{i} of {n}" if n > 1 else None) for i in range(n)]
            t = time.perf_counter()
            while True:
                left = sum(asyncio.run(_pending(broker.url, f"{name}p{i}"))[0] for i in range(n))
                if left == 0:
                    break
                time.sleep(0.2)
            wall = time.perf_counter() - t
            for d in ds:
                d.stop()
            out[f"throughput_{n}"] = {"wall_s": wall, "samples_per_s": sent / wall}
        for n in (1, 2):
            name = f"lag{n}"
            ds = [LiveDaemon(work, f"{name}p{i}", broker.url, name, machines, probes,
                             f"{i} of {n}" if n > 1 else None) for i in range(n)]
            pub = threading.Thread(target=lambda: asyncio.run(_publish(
                broker.url, machines, probes, name, int(args.rate * args.lag_seconds), rate=args.rate)))
            pub.start()
            pub.join()
            time.sleep(2.0)  # the last flush
            lags = [d.lag() for d in ds]
            for d in ds:
                d.stop()
            out[f"lag_{n}"] = {"rate": args.rate, "p50_s": max(x[0] for x in lags), "p95_s": max(x[1] for x in lags)}
    finally:
        broker.close()
        shutil.rmtree(work, ignore_errors=True)
    return out


def print_live(out: dict) -> None:
    print(f"live: {out['machines']} machines x {out['probes']} probes, {out['samples']} samples through "
          f"nats-server -js into spiralwatch daemons (real tracker, MCAP recording; acknowledged once flushed)")
    t1, t2 = out["throughput_1"], out["throughput_2"]
    print(f"  {'daemons':<10}{'wall s':>10}{'samples/s':>12}{'vs 1':>8}")
    print(f"  {'1':<10}{t1['wall_s']:>10.1f}{t1['samples_per_s']:>12.0f}{1.0:>7.2f}x")
    ratio = t2["samples_per_s"] / t1["samples_per_s"]
    print(f"  {'2':<10}{t2['wall_s']:>10.1f}{t2['samples_per_s']:>12.0f}{ratio:>7.2f}x")
    for n in (1, 2):
        lg = out[f"lag_{n}"]
        print(f"  lag at {lg['rate']:g} samples/s into {n} daemon(s): p50 {lg['p50_s']:.3f} s, p95 {lg['p95_s']:.3f} s "
              "(worst daemon)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=40)
    ap.add_argument("--live", action="store_true", help="also the live part (NATS into 1 and 2 daemons)")
    ap.add_argument("--live-only", action="store_true", help="only the live part")
    ap.add_argument("--machines", type=int, default=40)
    ap.add_argument("--probes", type=int, default=4)
    ap.add_argument("--live-samples", type=int, default=40000)
    ap.add_argument("--rate", type=float, default=800.0, help="samples/s offered in the lag run (default 800: "
                                                              "100 machines x 8 probes at 1 Hz)")
    ap.add_argument("--lag-seconds", type=float, default=15.0)
    ap.add_argument("--no-serial", action="store_true", help="skip the serial baseline (compare 1 vs 2 workers)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    live = None
    if args.live or args.live_only:
        live = live_bench(args)
        if not args.json:
            print_live(live)
        if args.live_only:
            if args.json:
                print(json.dumps({"live": live, "load_average_1min": os.getloadavg()[0]}))
            return 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        build_archive(root, args.recordings)
        t_serial, serial = None, None
        if not args.no_serial:
            t = time.perf_counter()
            serial = run_fleet(root, workers=0)
            t_serial = time.perf_counter() - t
        walls, rows = {}, {}
        for w in (1, 2):
            t = time.perf_counter()
            res = run_fleet(root, workers=w)
            walls[w] = time.perf_counter() - t
            rows[w] = res.rows
    ref = serial.rows if serial is not None else rows[1]
    out = {"recordings": args.recordings, "cpu_count": os.cpu_count(), "serial_s": t_serial,
           "one_worker_s": walls[1], "two_workers_s": walls[2], "speedup_2_vs_1": walls[1] / walls[2],
           "identical": rows[1] == ref and rows[2] == ref, "load_average_1min": os.getloadavg()[0]}
    if live is not None:
        out["live"] = live
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.recordings} recordings (shipped logs, replay + diagnosis each), {os.cpu_count()} cores, "
              f"1-min load average at the end {out['load_average_1min']:.1f}")
        print(f"  {'run':<24}{'wall s':>10}{'vs 1 worker':>14}")
        if t_serial is not None:
            print(f"  {'serial (no Dask)':<24}{t_serial:>10.1f}{walls[1] / t_serial:>13.2f}x")
        print(f"  {'LocalCluster, 1 worker':<24}{walls[1]:>10.1f}{1.0:>13.2f}x")
        print(f"  {'LocalCluster, 2 workers':<24}{walls[2]:>10.1f}{out['speedup_2_vs_1']:>13.2f}x")
        print(f"  results identical ({'to the serial run' if serial is not None else '1 vs 2 workers'}): "
              f"{out['identical']}")
    return 0 if out["identical"] else 1

if __name__ == "__main__":
    raise SystemExit(main())
