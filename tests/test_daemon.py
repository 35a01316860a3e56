"""The live daemon: configuration, validation reasons, sources, sinks, kill -9 durability.

Unit tests use a fake tracker (:class:`FakeTracker`, through ``tracker_class``) and run
the daemon in-process; the end-to-end tests start ``spiralwatch daemon`` as a subprocess
with the real tracker, on ephemeral loopback ports.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from monitor.apps.daemon import core as dm
from monitor.apps.daemon import adapter as dadapter
from monitor.apps.daemon import checkpoint as dcheckpoint
from monitor.apps.daemon import config as dconfig
from monitor.apps.daemon import errors as derrors
from monitor.apps.daemon import ratelimit as dratelimit
from monitor.apps.daemon.health import http_get, metric_value, parse_metrics
from monitor.io.mcapfile import McapSink, read_mcap
from monitor.io.records import Metadata, Sample

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "daemon.md"
MAGIC = b"\x89MCAP0\r\n"


# =========================================================================== a fake tracker


@dataclass(frozen=True)
class FakeEstimate:
    t: float
    state: str
    turned_deg: float

    def to_dict(self):
        return {"t": self.t, "state": self.state, "turned_deg": self.turned_deg}


class FakeTracker:
    """Counts unwrapped phase rotation: > threshold -> suspected, > 2 x -> confirmed."""

    def __init__(self, threshold_deg: float = 90.0):
        self.threshold_deg = threshold_deg
        self.last = {}
        self.turned = 0.0
        self.n = 0
        self.state = "steady"
        self._alarms = []

    def update(self, s):
        if s.probe in self.last:
            d = (s.phase_lag_deg - self.last[s.probe] + 180.0) % 360.0 - 180.0
            self.turned += abs(d)
        self.last[s.probe] = s.phase_lag_deg
        self.n += 1
        new = ("spiral confirmed" if self.turned > 2 * self.threshold_deg else
               "rotation suspected" if self.turned > self.threshold_deg else "steady")
        if new != self.state:
            self._alarms.append({"t": s.t, "kind": new.split()[-1], "state": new, "reason": f"{self.state} -> {new}"})
            self.state = new
        return FakeEstimate(s.t, self.state, self.turned)

    def pop_alarms(self):
        out, self._alarms = self._alarms, []
        return out

    def to_dict(self):
        return {"threshold_deg": self.threshold_deg, "last": dict(self.last), "turned": self.turned, "n": self.n,
                "state": self.state}

    @classmethod
    def from_dict(cls, d):
        tr = cls(d["threshold_deg"])
        tr.last, tr.turned, tr.n, tr.state = dict(d["last"]), d["turned"], d["n"], d["state"]
        return tr


FAKE = "test_daemon:FakeTracker"


# =========================================================================== helpers


def _toml(tmp_path: Path, text: str, name="daemon.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _spiral_lines(machine, probes, t0, n, dt=5.0, period=1200.0, start=0):
    """(lines, samples): a growing forward spiral on every probe, time order."""
    lines, samples = [], []
    for k in range(start, start + n):
        t = t0 + k * dt
        for j, p in enumerate(probes):
            z = (30 + 8 * np.exp(2j * np.pi * k * dt / period) * (1 + 1e-4 * k)) * np.exp(-0.5j * np.pi * j)
            s = Sample.from_phasor(t, p, z, 3600.0)
            phi = 0.0 if s.phase_lag_deg >= 360.0 else s.phase_lag_deg
            s = Sample(s.t, p, s.amplitude_um_pp, phi, 3600.0)
            samples.append(s)
            lines.append(json.dumps({"machine": machine, "t": s.t, "probe": p, "amplitude_um_pp": s.amplitude_um_pp,
                                     "phase_lag_deg": s.phase_lag_deg, "speed_rpm": s.speed_rpm}))
    return lines, samples


def _key(s):
    return (s.t, s.probe, s.amplitude_um_pp, s.phase_lag_deg, s.speed_rpm, s.quality)


def _recorded(rec_dir: Path, machine: str):
    """Samples of all the machine's MCAP files in file order, and the read reports."""
    out, reports = [], []
    d = rec_dir / dconfig.safe_name(machine)
    files = sorted(d.glob("*.mcap"), key=lambda p: int(re.search(r"_(\d{6})\.mcap$", p.name).group(1)))
    for f in files:
        r = read_mcap(f)
        reports.append((f, r.report))
        out.extend(Sample(*row) for row in r.samples.itertuples(index=False, name=None))
    return out, reports


def _wait(fn, timeout=20.0, what="condition", interval=0.02):
    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        last = fn()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what} (last: {last!r})")


def _env():
    env = dict(os.environ)
    env.update({"CI": "true", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])})
    return env


_LIVE: list = []  # daemons started by the running test (killed at teardown)


@pytest.fixture(autouse=True)
def _no_daemon_left_behind():
    yield
    while _LIVE:
        d = _LIVE.pop()
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait(10)
        if not d.log.closed:
            d.log.close()


class DaemonProcess:
    """``spiralwatch daemon --config`` in a subprocess (the real entry point)."""

    CODE = ("import monitor.cli.daemon\nfrom monitor.cli import main\n"
            "raise SystemExit(main(['daemon', '--config', {cfg!r}]))")

    def __init__(self, cfg: Path, state: Path, log: Path):
        self.state = state
        self.log_path = log
        self.log = open(log, "ab")
        self.proc = subprocess.Popen([sys.executable, "-c", self.CODE.format(cfg=str(cfg))], cwd=ROOT, env=_env(),
                                     stdout=self.log, stderr=subprocess.STDOUT)
        _LIVE.append(self)
        self.info = _wait(self._ready, 30.0, "the daemon to be ready")

    def _ready(self):
        if self.proc.poll() is not None:
            raise AssertionError(f"daemon exited with {self.proc.returncode}:\n{self.log_path.read_text()[-3000:]}")
        try:
            info = json.loads((self.state / dcheckpoint.RUNTIME_NAME).read_text())
        except (OSError, ValueError):
            return None
        return info if info.get("pid") == self.proc.pid else None

    @property
    def tcp(self):
        return ("127.0.0.1", self.info["tcp"]["port"])

    def metrics(self):
        status, body = http_get("127.0.0.1", self.info["http"]["port"], "/metrics", timeout=30)
        assert status == 200
        return parse_metrics(body)

    def health(self):
        status, body = http_get("127.0.0.1", self.info["http"]["port"], "/healthz", timeout=30)
        return status, json.loads(body)

    def value(self, name, **labels):
        return metric_value(self.metrics(), name, **labels)

    def stop(self, sig=signal.SIGTERM, timeout=20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout)
        finally:
            self.log.close()
        return rc

    def kill(self):
        self.proc.kill()
        self.proc.wait(10)
        self.log.close()


def _send(addr, lines, chunk=500):
    with socket.create_connection(addr, timeout=10) as s:
        for i in range(0, len(lines), chunk):
            data = lines[i:i + chunk]
            s.sendall(b"".join((x if isinstance(x, bytes) else x.encode()) + b"\n" for x in data))


BASE_TOML = """
[daemon]
checkpoint_dir = "state"
flush_interval_s = {flush}
checkpoint_interval_s = {ckpt}
[limits]
connection_rate = {crate}
connection_burst = {cburst}
machine_rate = 0
[[machine]]
name = "TG1"
machine_file = "demo_sr"
probes = ["DE X", "DE Y"]
{machine_extra}
[sources.tcp]
port = 0
[sinks.mcap]
dir = "rec"
chunk_size = 1048576
[sinks.alarms]
path = "alarms.jsonl"
[sinks.http]
port = 0
"""


def _base(flush=0.2, ckpt=0.5, crate=0, cburst=1000, machine_extra="", extra=""):
    return BASE_TOML.format(flush=flush, ckpt=ckpt, crate=crate, cburst=cburst, machine_extra=machine_extra) + extra


# =========================================================================== configuration


def _docs_example() -> str:
    text = DOCS.read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert blocks, "docs/daemon.md has no ```toml block"
    return max(blocks, key=len)


def test_docs_example_config_is_complete_and_valid(tmp_path):
    import tomllib

    data = tomllib.loads(_docs_example())
    cfg = dconfig.parse_config(data, base=tmp_path, source="docs/daemon.md")
    assert [m.name for m in cfg.machines] == ["TG1", "BFP-2"]
    assert cfg.machine("TG1").probes == ("DE X", "DE Y", "NDE X", "NDE Y")
    assert cfg.machine("TG1").probe_info[0].z_m == pytest.approx(0.3)  # geometry from the machine file
    assert cfg.tcp.port == 7878 and cfg.http.port == 9108 and cfg.rerun.url.startswith("rerun+http://")
    assert cfg.opcua[0].probes[1].phase == "ns=2;s=TG1.DE_Y.Phase" and cfg.opcua[0].queue_size == 100
    assert cfg.tail[0].format == "csv" and cfg.tail[0].path == tmp_path / "incoming/bfp2.csv"
    assert cfg.checkpoint_dir == tmp_path / "state" and cfg.mcap.dir == tmp_path / "recordings"
    # every table and key the parser knows is shown in the example (the docs are complete)
    for f in dconfig.Limits.__dataclass_fields__:
        assert f in data["limits"], f"[limits] {f} missing from the docs example"
    assert set(data["daemon"]) == {"checkpoint_dir", "checkpoint_interval_s", "flush_interval_s", "replay_on_start",
                                   "log_level"}
    assert set(data["sinks"]["mcap"]) == set(dconfig.McapConfig.__dataclass_fields__)
    # the secrets and files are shown commented out (they must exist to parse)
    files = {"certificate", "private_key", "server_certificate", "username", "password"}
    assert set(data["sources"]["opcua"][0]) - {"probe"} == set(dconfig.OpcuaConfig.__dataclass_fields__) - {
        "probes"} - files
    assert set(data["sources"]["tcp"]) == set(dconfig.TcpConfig.__dataclass_fields__) - {"token", "tls_cert",
                                                                                         "tls_key"}
    text = _docs_example()
    for key in (*files - {"password"}, "password_file", "token_file", "tls_cert", "tls_key"):
        assert f"# {key} = " in text, key


@pytest.mark.parametrize("patch, match", [
    (("[limits]", "[limits]\nmax_amplitude = 5"), r"\[limits\]: unknown key 'max_amplitude'"),
    (('probes = ["DE X", "DE Y"]', 'probes = ["DE X", "XX"]'), r"probe 'XX' is not a probe of 'demo_sr'"),
    (('machine_file = "demo_sr"', 'machine_file = "nosuch"'), r"machine_file = 'nosuch'"),
    (("[sources.tcp]\nport = 0", "[sources.tcp]\nport = 70000"), r"port = 70000 must be <= 65535"),
    (("flush_interval_s = 0.2", "flush_interval_s = -1"), r"flush_interval_s = -1 must be > 0"),
    (("[sources.tcp]\nport = 0", ""), r"no source"),
    (("[sources.tcp]", '[[machine]]\nname = "TG/1"\nprobes = ["X"]\n[[machine]]\nname = "TG 1"\nprobes = ["X"]\n'
      "[sources.tcp]"), r"machines 'TG/1' and 'TG 1' would share the recording directory 'TG_1'"),
    (None, r"\[machine.tracker\]: tracker options rejected by monitor.tracking.tracker:SpiralTracker: .*bogus"),
])
def test_config_errors_name_file_table_and_key(tmp_path, patch, match):
    text = _base(machine_extra="[machine.tracker]\nbogus = 1") if patch is None else _base().replace(*patch)
    with pytest.raises(derrors.DaemonConfigError, match=match):
        dconfig.load_config(_toml(tmp_path, text))


def test_check_command_through_the_cli(tmp_path, capsys):
    import monitor.cli.daemon  # noqa: F401 - registers the command
    from monitor.cli import main

    cfg = _toml(tmp_path, _base())
    assert main(["daemon", "--config", str(cfg), "--check", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["schema"] == "spiralwatch.daemon.check/1"
    assert out["machines"][0]["probes"] == ["DE X", "DE Y"]
    bad = _toml(tmp_path, _base().replace("[sinks.http]", "[sinks.htp]"), "bad.toml")
    assert main(["daemon", "--config", str(bad), "--check"]) == 2
    assert "unknown key 'htp'" in capsys.readouterr().err


# =========================================================================== small parts


def test_token_bucket_and_rate_limited_reject_log(caplog):
    b = dratelimit.TokenBucket(10.0, 5, now=0.0)
    assert sum(b.take(0.0) for _ in range(20)) == 5  # the burst
    assert sum(b.take(1.0) for _ in range(20)) == 5  # 10/s refills up to the burst only
    assert all(dratelimit.TokenBucket(0, 1, 0.0).take(0.0) for _ in range(100))  # 0 = unlimited
    import logging

    logger = logging.getLogger("test.rejects")
    rl = dratelimit.RejectLog(logger, interval_s=10.0, burst=3)
    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        for i in range(50):
            rl("nan", "tcp", f"#{i}", now=1.0)
        rl.tick(12.0)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 4 and "rejected 47 more inputs (nan)" in lines[-1]


def test_opcua_pairing_rule():
    from monitor.apps.daemon.opcua import _Pairer

    p = _Pairer("M", "X", tolerance=0.0, timeout=5.0)
    assert p.add("amplitude", 100.0, 10.0, "good", now=0.0, speed=None) == []
    assert p.add("phase", 100.0, 45.0, "good", now=0.0, speed=None) == []  # waits for a speed
    out = p.ready((3600.0, "good"))
    assert [(s["t"], s["amplitude_um_pp"], s["phase_lag_deg"], s["speed_rpm"]) for s in out] == [(100.0, 10.0, 45.0, 3600.0)]
    # timestamps must match exactly without a tolerance; the odd halves expire
    assert p.add("amplitude", 101.0, 11.0, "good", 1.0, (3600.0, "good")) == []
    assert p.add("phase", 101.5, 46.0, "good", 1.0, (3600.0, "good")) == []
    assert sorted(p.expire(now=7.0)) == [(101.0, "amplitude"), (101.5, "phase")]
    # with a tolerance the closest partner is taken; the amplitude's time is the sample time
    q = _Pairer("M", "X", tolerance=0.2, timeout=5.0)
    q.add("phase", 200.05, 1.0, "good", 0.0, (3000.0, "good"))
    q.add("phase", 199.9, 2.0, "good", 0.0, (3000.0, "good"))
    out = q.add("amplitude", 200.0, 5.0, "suspect", 0.0, (3000.0, "good"))
    assert [(s["t"], s["phase_lag_deg"], s["quality"]) for s in out] == [(200.0, 1.0, "suspect")]
    assert q.expire(now=0.0) == [(199.9, "phase")]  # overtaken by a newer pair


def test_tracker_adapter_with_fake_and_real_tracker():
    from monitor.tracking.tracker import SpiralTracker

    fake = dadapter.TrackerAdapter.create(FAKE, {"threshold_deg": 10.0})
    real = dadapter.TrackerAdapter.create(dadapter.DEFAULT_TRACKER, {"noise_um": 0.2}, ("X",))
    assert isinstance(real.tracker, SpiralTracker) and real.tracker.config.probes == ("X",)
    states, alarms = [], []
    for k in range(300):
        z = 30 + 8 * np.exp(2j * np.pi * k * 10 / 1200)
        s = Sample.from_phasor(1.7e9 + 10 * k, "X", z, 3600.0)
        s = Sample(s.t, "X", s.amplitude_um_pp, s.phase_lag_deg % 360.0 if s.phase_lag_deg < 360 else 0.0, 3600.0)
        fake.update(s)
        u = real.update(s)
        states.append(u.state)
        alarms += [a["kind"] for a in u.alarms]
        if k == 150:  # round trip in the middle of the spiral: identical futures
            real = dadapter.TrackerAdapter.from_dict(json.loads(json.dumps(real.to_dict())))
            fake = dadapter.TrackerAdapter.from_dict(json.loads(json.dumps(fake.to_dict())))
    assert states[-1] == "spiral confirmed" and "confirmed" in alarms
    assert fake.tracker.state == "spiral confirmed"


def _daemon_for_process(tmp_path, **limits):
    lim = "\n".join(f"{k} = {v}" for k, v in limits.items())
    text = _base().replace("[limits]", "[limits]\n" + lim).replace('machine_file = "demo_sr"\n', "") \
        .replace('probes = ["DE X", "DE Y"]', f'probes = ["DE X", "DE Y"]\ntracker_class = "{FAKE}"')
    d = dm.Daemon(dconfig.load_config(_toml(tmp_path, text)))
    d._restore(None)
    return d


def test_every_reject_reason_is_counted(tmp_path):
    d = _daemon_for_process(tmp_path, max_amplitude_um_pp=500.0, max_speed_rpm=20000.0)
    t = time.time() - 1000.0

    def s(**kw):
        base = {"machine": "TG1", "t": t, "probe": "DE X", "amplitude_um_pp": 20.0, "phase_lag_deg": 10.0,
                "speed_rpm": 3600.0}
        base.update(kw)
        return {k: v for k, v in base.items() if v is not ...}

    assert d.process(s(), "test")
    cases = [
        ([1, 2], "not an object"), (s(machine=...), "missing field"), (s(machine=7), "wrong type"),
        (s(machine="TG9"), "unknown machine"), (s(t=...), "missing field"), (s(t=True), "wrong type"),
        (s(t="yesterday"), "bad time"), (s(t=float("nan")), "nan"), (s(t=1e300), "time out of range"),
        (s(t=10.0), "time out of range"), (s(t=time.time() + 1e5), "future"), (s(probe=...), "missing field"),
        (s(probe=5), "wrong type"), (s(probe="NDE X"), "unknown probe"), (s(amplitude_um_pp="12"), "wrong type"),
        (s(amplitude_um_pp=None), "wrong type"), (s(speed_rpm=...), "missing field"),
        (s(amplitude_um_pp=float("inf")), "nan"), (s(amplitude_um_pp=10 ** 400), "nan"),
        (s(amplitude_um_pp=-1.0), "negative amplitude"), (s(amplitude_um_pp=501.0), "amplitude too large"),
        (s(phase_lag_deg=361.0), "phase out of range"), (s(phase_lag_deg=-0.5), "phase out of range"),
        (s(speed_rpm=-1.0), "negative speed"), (s(speed_rpm=1e6), "speed too large"),
        (s(quality="great"), "unknown quality"), (s(quality=1), "wrong type"),
        (s(), "duplicate"), (s(amplitude_um_pp=21.0), "duplicate time"), (s(t=t - 1.0), "time backwards"),
        ({"machine": "TG1", "t": t, "event": "explosion"}, "unknown event kind"),
        ({"machine": "TG1", "t": t, "event": "load", "value": "high"}, "wrong type"),
    ]
    for item, reason in cases:
        before = d.rejected.get(reason, 0)
        assert not d.process(item, "test"), (item, reason)
        assert d.rejected.get(reason, 0) == before + 1, (item, reason, d.rejected)
    assert d.process(s(t=t + 1, phase_lag_deg=360.0), "test")  # 360 is 0
    assert d.process(s(t=time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t + 2)) + "Z"), "test")  # ISO time
    assert d.process({"machine": "TG1", "t": t, "event": "brushes_in", "text": "x"}, "test")
    assert d.machines["TG1"].accepted == 3 and d.machines["TG1"].events == 1
    assert sum(d.rejected.values()) == len(cases)
    assert set(d.rejected) <= set(dm.REJECT_REASONS)
    # the resume point: after a restart a resend is "already recorded"
    d.machines["TG1"].resume_t = {"DE X": t + 100.0}
    assert not d.process(s(t=t + 50.0), "test") and d.rejected["already recorded"] == 1


def test_machine_flood_limit(tmp_path):
    d = _daemon_for_process(tmp_path)
    d.machines["TG1"].bucket = dratelimit.TokenBucket(10, 20, now=0.0)
    t = time.time() - 1000.0
    ok = [d.process({"machine": "TG1", "t": t + i, "probe": "DE X", "amplitude_um_pp": 1.0, "phase_lag_deg": 1.0,
                     "speed_rpm": 1.0}, "test", recv=0.0) for i in range(100)]
    assert sum(ok) == 20 and d.rejected["flood"] == 80


def test_metrics_are_prometheus_text_and_http_routes_need_the_token(tmp_path):
    from monitor.apps.daemon.health import HttpServer

    d = _daemon_for_process(tmp_path)
    t = time.time() - 1000.0
    for i in range(20):
        d.process({"machine": "TG1", "t": t + i, "probe": "DE X", "amplitude_um_pp": 1.0, "phase_lag_deg": float(i),
                   "speed_rpm": 1.0}, "test")
    d.reject('say "hi"\n', "test")
    parsed = parse_metrics(d.render_metrics().decode())
    assert metric_value(parsed, "spiralwatch_samples_accepted_total", machine="TG1") == 20
    assert metric_value(parsed, "spiralwatch_samples_rejected_total", reason='say "hi"\n') == 1  # escaped
    assert metric_value(parsed, "spiralwatch_lag_seconds_count") == 20
    assert 989.0 < metric_value(parsed, "spiralwatch_lag_seconds", quantile="0.5") < 992.0  # lags 981..1000 s
    assert metric_value(parsed, "process_resident_memory_bytes") > 1e6  # prometheus_client's process collector

    async def run(token):
        srv = HttpServer("127.0.0.1", 0, lambda: ("unhealthy", {"why": "test"}), d.render_metrics, token=token)
        await srv.start()
        try:
            return await asyncio.to_thread(lambda: [http_get("127.0.0.1", srv.port, p, token=tk) for p, tk in
                                                    (("/metrics", token), ("/healthz", token), ("/nope", token),
                                                     ("/metrics", None), ("/metrics", "wrong"))])
        finally:
            await srv.close()

    (s1, b1), (s2, b2), (s3, _), (s4, b4), (s5, _) = asyncio.run(run("s3cret"))
    assert s1 == 200 and "spiralwatch_samples_accepted_total" in b1
    assert s2 == 503 and json.loads(b2) == {"status": "unhealthy", "why": "test"}
    assert s3 == 404 and s4 == 401 and s5 == 401 and "s3cret" not in b4
    (s1, _), *_ = asyncio.run(run(None))
    assert s1 == 200  # no token configured: open (on loopback)


def test_atomic_json_write_leaves_old_or_new(tmp_path):
    p = tmp_path / "c.json"
    dcheckpoint.write_json_atomic(p, {"a": 1})
    dcheckpoint.write_json_atomic(p, {"a": 2})
    assert json.loads(p.read_text()) == {"a": 2}
    assert [x.name for x in tmp_path.iterdir()] == ["c.json"]  # no temporary left


# =========================================================================== in-process daemon


def _inproc_config(tmp_path, body: str) -> dconfig.DaemonConfig:
    text = f"""
[daemon]
checkpoint_dir = "state"
flush_interval_s = 0.05
checkpoint_interval_s = 0.2
[limits]
machine_rate = 0
connection_rate = 0
{body}
"""
    return dconfig.load_config(_toml(tmp_path, text))


async def _until(fn, timeout=10.0, what="condition"):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if fn():
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_tail_csv_and_mcap_follow_growth_and_resume(tmp_path):
    csv_path = tmp_path / "in" / "m1.csv"
    mcap_path = tmp_path / "in" / "m2.mcap"
    csv_path.parent.mkdir()
    body = f"""
[[machine]]
name = "M1"
probes = ["X", "Y"]
tracker_class = "{FAKE}"
[[machine]]
name = "M2"
probes = ["X"]
tracker_class = "{FAKE}"
[[sources.tail]]
path = "in/m1.csv"
machine = "M1"
poll_interval_s = 0.02
[[sources.tail]]
path = "in/m2.mcap"
machine = "M2"
poll_interval_s = 0.02
[sinks.mcap]
dir = "rec"
"""
    cfg = _inproc_config(tmp_path, body)
    t0 = 1.75e9

    def row(k, probe="X"):
        return f"{t0 + k:.3f},{probe},{10 + k},{(5 * k) % 360},3000\n"

    async def first_run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            csv_path.write_text("# exported by the plant historian\ntime,probe,amplitude,phase,speed\n"
                                + row(0) + row(0, "Y") + row(1) + "1750000002.0,X,1")  # partial last line
            await _until(lambda: d.machines["M1"].accepted == 3, what="3 CSV samples")
            await asyncio.sleep(0.1)
            assert d.machines["M1"].accepted == 3  # the partial line waits
            with open(csv_path, "a") as f:
                f.write("2,45,3000\n" + "oops,X,1,2,3\n" + row(3))
            await _until(lambda: d.machines["M1"].accepted == 5, what="5 CSV samples")
            assert d.rejected.get("malformed row") == 1
            # MCAP: messages appear only when a chunk closes
            sink = McapSink(mcap_path, Metadata(machine="M2"), chunk_size=1 << 20, flush_interval_s=None)
            for k in range(5):
                sink.write_sample(Sample(t0 + k, "X", 5.0 + k, 10.0 * k, 3000.0))
            sink._file.flush()  # bytes of an open chunk reach the file: still invisible
            await asyncio.sleep(0.15)
            assert d.machines["M2"].accepted == 0
            sink.flush()
            await _until(lambda: d.machines["M2"].accepted == 5, what="5 MCAP samples")
            for k in range(5, 8):
                sink.write_sample(Sample(t0 + k, "X", 5.0 + k, 10.0 * k, 3000.0))
            sink.close()
            await _until(lambda: d.machines["M2"].accepted == 8, what="8 MCAP samples")
        finally:
            await d.shutdown()
        return d

    d1 = asyncio.run(first_run())
    ck = dcheckpoint.read_checkpoint(tmp_path / "state")
    assert ck["clean"] and ck["sources"][f"tail:{csv_path}"]["offset"] == csv_path.stat().st_size

    async def second_run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            with open(csv_path, "a") as f:
                f.write(row(4) + row(4, "Y"))
            await _until(lambda: d.machines["M1"].accepted == 2, what="2 new CSV samples")
            await asyncio.sleep(0.2)
        finally:
            await d.shutdown()
        return d

    d2 = asyncio.run(second_run())
    assert d2.machines["M2"].accepted == 0 and "already recorded" not in d2.rejected  # resumed at the offsets
    m1, _ = _recorded(tmp_path / "rec", "M1")
    assert [(s.t - t0, s.probe) for s in m1] == [(0, "X"), (0, "Y"), (1, "X"), (2, "X"), (3, "X"), (4, "X"), (4, "Y")]
    assert m1[3].phase_lag_deg == 45.0
    m2, reports = _recorded(tmp_path / "rec", "M2")
    assert [s.amplitude_um_pp for s in m2] == [5.0 + k for k in range(8)]
    assert all(not r.truncated for _f, r in reports)
    assert d1.machines["M2"].tracker.tracker.n == 8


def test_files_roll_by_size_and_all_are_readable(tmp_path):
    body = f"""
[[machine]]
name = "R"
probes = ["X"]
tracker_class = "{FAKE}"
[sources.tcp]
port = 0
[sinks.mcap]
dir = "rec"
roll_size_mb = 0.002
compression = "none"
"""
    cfg = _inproc_config(tmp_path, body)
    t0 = time.time() - 10000

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            for b in range(8):
                items = [{"machine": "R", "t": t0 + b * 50 + i, "probe": "X", "amplitude_um_pp": 1.0 + i,
                          "phase_lag_deg": float(i), "speed_rpm": 100.0} for i in range(50)]
                await d.submit(items, "test")
                await asyncio.sleep(0.08)
            await _until(lambda: d.machines["R"].accepted == 400)
        finally:
            await d.shutdown()
        return d

    d = asyncio.run(run())
    got, reports = _recorded(tmp_path / "rec", "R")
    assert len(reports) >= 3 and d.machines["R"].sink.files - len(reports) in (0, 1)  # an empty last file is removed
    assert len(got) == 400 and [s.t for s in got] == sorted(s.t for s in got)
    assert all(not r.truncated and not r.rejected for _f, r in reports)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_rerun_live_sink_to_headless_viewer(tmp_path, rerun_viewer):
    """One rerun recording per machine with the replay's views: polar plot, trends, speed,
    alarms, and for the real tracker its estimates (a plug-in tracker's are not drawn)."""
    try:
        body = f"""
[[machine]]
name = "V"
probes = ["X"]
tracker_class = "{FAKE}"
[machine.tracker]
threshold_deg = 20.0
[[machine]]
name = "S"
probes = ["A", "B"]
[machine.tracker]
noise_um = 0.2
[sources.tcp]
port = 0
[sinks.rerun]
url = "{rerun_viewer.url}"
interval_s = 0.05
"""
        cfg = _inproc_config(tmp_path, body)
        spiral = [json.loads(x) for x in _spiral_lines("S", ["A", "B"], time.time() - 86400, 120, dt=10.0)[0]]

        async def run():
            d = dm.Daemon(cfg)
            await d.start()
            try:
                items = [{"machine": "V", "t": 1.75e9 + i, "probe": "X", "amplitude_um_pp": 1.0 + i,
                          "phase_lag_deg": 5.0 * i, "speed_rpm": 100.0} for i in range(40)]
                await d.submit(items + spiral, "test")
                await _until(lambda: d.machines["V"].accepted == 40 and d.machines["S"].accepted == 240)
                await asyncio.sleep(0.2)
            finally:
                await d.shutdown()
            return d

        d = asyncio.run(run())
        assert d.rerun is not None and d.rerun.sent == 280 and d.machines["V"].alarms == 2
        assert d.sink_errors == 0, d.sink_error_counts  # the fake tracker's estimates are skipped, not an error
    finally:
        rerun_viewer.stop()
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rerun_viewer.rrd))
    stores = {e.recording_id: e for e in reader.recordings()}
    assert set(stores) == {"V", "S"}, stores
    paths = {m: {str(c.entity_path) for c in reader.stream(store=e)} for m, e in stores.items()}
    for want in ("/polar/X/samples", "/trend/amplitude/X", "/trend/phase_lag/X", "/speed/rpm", "/alarms"):
        assert want in paths["V"], (want, paths["V"])
    for want in ("/polar/A/samples", "/polar/B/samples", "/estimate/spiral_rate/omega", "/estimate/growth/alpha",
                 "/polar/A/centre"):
        assert want in paths["S"], (want, paths["S"])


# =========================================================================== end to end (subprocess)


def test_tcp_end_to_end_mcap_metrics_and_clean_stop(tmp_path):
    cfg = _toml(tmp_path, _base(machine_extra="[machine.tracker]\nnoise_um = 0.2"))
    d = DaemonProcess(cfg, tmp_path / "state", tmp_path / "daemon.log")
    t0 = time.time() - 3 * 86400
    lines, samples = _spiral_lines("TG1", ["DE X", "DE Y"], t0, 300, dt=10.0)
    bad = ['{"machine": "TG1", "t": 1.0e9', '{"machine": "NOPE", "t": 1.8e9, "probe": "DE X"}',
           lines[190], '{"machine": "TG1", "t": %r, "event": "brushes_in", "text": "new brushes"}' % (t0 + 3001)]
    _send(d.tcp, lines[:200])
    _send(d.tcp, bad + lines[200:])
    _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == len(samples), what="all samples")
    m = d.metrics()
    assert metric_value(m, "spiralwatch_samples_rejected_total", reason="invalid json") == 1
    assert metric_value(m, "spiralwatch_samples_rejected_total", reason="unknown machine") == 1
    assert metric_value(m, "spiralwatch_samples_rejected_total", reason="duplicate") == 1
    assert metric_value(m, "spiralwatch_events_accepted_total", machine="TG1") == 1
    assert metric_value(m, "spiralwatch_machine_state", machine="TG1", state="spiral confirmed") == 1
    assert metric_value(m, "spiralwatch_machine_state", machine="TG1", state="steady") == 0
    assert metric_value(m, "spiralwatch_files_written_total", machine="TG1") == 1
    assert metric_value(m, "spiralwatch_queue_depth") == 0
    assert metric_value(m, "spiralwatch_lag_seconds", quantile="0.5") > 86400  # samples are 3 days old
    assert metric_value(m, "process_resident_memory_bytes") > 1e6
    status, health = d.health()
    assert status == 200 and health["machines"]["TG1"]["state"] == "spiral confirmed"
    _wait(lambda: d.value("spiralwatch_samples_durable_total", machine="TG1") == len(samples), 5, "durable")
    assert d.stop() == 0
    got, reports = _recorded(tmp_path / "rec", "TG1")
    assert [_key(s) for s in got] == [_key(s) for s in samples]
    assert len(reports) == 1 and not reports[0][1].truncated and not reports[0][1].rejected
    assert (tmp_path / "rec" / "TG1").glob("*.mcap").__next__().read_bytes()[-8:] == MAGIC  # footer written
    rec = read_mcap(reports[0][0])
    assert rec.metadata.machine == "TG1" and rec.metadata.probe_names() == ("DE X", "DE Y")
    assert [e.kind for e in rec.events] == ["brushes_in"]
    alarms = [json.loads(x) for x in (tmp_path / "alarms.jsonl").read_text().splitlines()]
    assert [a["kind"] for a in alarms][:2] == ["suspected", "confirmed"] and alarms[0]["machine"] == "TG1"
    ck = dcheckpoint.read_checkpoint(tmp_path / "state")
    assert ck["clean"] and ck["machines"]["TG1"]["state"] == "spiral confirmed"
    assert not (tmp_path / "state" / dcheckpoint.RUNTIME_NAME).exists()
    _alarm_channel_is_replays(reports[0][0], tmp_path / "replay")


def _alarm_channels(path):
    """(topic, schema name, encoding, schema bytes) of the alarm channel and its messages."""
    from mcap.reader import make_reader

    from monitor.sinks.topics import TOPIC_ALARMS

    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        (ch,) = [c for c in summary.channels.values() if c.topic == TOPIC_ALARMS]
        sc = summary.schemas[ch.schema_id]
        msgs = [json.loads(m.data) for _s, _c, m in r.iter_messages(topics=[TOPIC_ALARMS])]
    return (ch.topic, ch.message_encoding, sc.name, sc.encoding, sc.data), msgs


def _alarm_channel_is_replays(daemon_file, out_dir):
    """Issue 13 item 6: the daemon's alarms are on replay's topic with replay's schema."""
    from monitor.apps.replay import replay
    from monitor.sinks.topics import SCHEMAS, TOPIC_ALARMS, VERSIONS

    from monitor.tracking.tracker import TrackerConfig

    conf = TrackerConfig.from_dict({"probes": ["DE X", "DE Y"], "noise_um": 0.2})  # the daemon's [machine.tracker]
    res = replay(daemon_file, out_dir=out_dir, rrd=False, diagnose=False, config=conf)
    ours, ours_msgs = _alarm_channels(daemon_file)
    theirs, theirs_msgs = _alarm_channels(res.outputs["mcap"])
    assert ours == theirs and ours[2] == SCHEMAS[TOPIC_ALARMS][0]
    assert ours_msgs and theirs_msgs
    props = set(json.loads(ours[4])["properties"])
    required = set(json.loads(ours[4])["required"])
    for m in ours_msgs + theirs_msgs:
        assert m["version"] == VERSIONS[TOPIC_ALARMS] and required <= set(m) and set(m) <= props, m
    assert all(m["machine"] == "TG1" for m in ours_msgs)
    assert [(m["kind"], m["t"]) for m in ours_msgs][:2] == [(m["kind"], m["t"]) for m in theirs_msgs][:2]


def _stateful_junk(valid_lines):
    """Rejects that depend on what was accepted (send right after ``valid_lines``)."""
    good = json.loads(valid_lines[-1])
    back = dict(good, t=good["t"] - 500.0)
    same_t = dict(good, amplitude_um_pp=good["amplitude_um_pp"] + 1)
    return [valid_lines[-1].encode(), json.dumps(same_t).encode(), json.dumps(back).encode()]


def _fuzz_lines(rng: random.Random, valid_lines):
    """Malformed lines of every kind; each counts exactly one reject."""
    now = time.time()
    good = json.loads(valid_lines[-1])
    out = []
    for _ in range(150):  # random bytes (no newline inside, not blank)
        b = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b"x")
        if b.strip():
            out.append(b)
    for v in rng.sample(valid_lines, 40):  # truncated JSON
        out.append(v[: rng.randrange(1, len(v) - 1)].encode())

    def variant(**kw):
        d = dict(good)
        d.update(kw)
        return json.dumps(d).encode()

    out += [variant(amplitude_um_pp="12"), variant(probe=3), variant(t=True), variant(machine=None),
            b'{"machine": "TG1", "t": %r, "probe": "DE X", "amplitude_um_pp": NaN, "phase_lag_deg": 1, "speed_rpm": 1}'
            % (now - 10), variant(amplitude_um_pp=1e300), variant(speed_rpm=1e12),
            b'{"machine": "TG1", "t": %r, "probe": "DE X", "amplitude_um_pp": 1e400, "phase_lag_deg": 1, '
            b'"speed_rpm": 1}' % (now - 10),
            b'{"machine": "TG1", "t": %r, "probe": "DE X", "amplitude_um_pp": %s, "phase_lag_deg": 1, '
            b'"speed_rpm": 1}' % (now - 10, b"9" * 400),
            variant(phase_lag_deg=400.0), variant(amplitude_um_pp=-3.0), variant(machine="TG7"),
            variant(probe="END X"), variant(t=now + 1e6), variant(t="not a time"),
            b"[" * 1500 + b"]" * 1500, b"a" * 10000, b"null", b"[1, 2, 3]", b'"just a string"',
            b'{"machine": "TG1", "t": %r, "event": "meteor"}' % (now - 5)]
    return out


def test_fuzzed_input_is_counted_and_the_daemon_keeps_running(tmp_path):
    cfg = _toml(tmp_path, _base(crate=200, cburst=2000) + """
[[machine]]
name = "FLOOD"
probes = ["X"]
tracker_class = "test_daemon:FakeTracker"
""")
    d = DaemonProcess(cfg, tmp_path / "state", tmp_path / "daemon.log")
    rng = random.Random(7)
    t0 = time.time() - 86400
    lines, samples = _spiral_lines("TG1", ["DE X", "DE Y"], t0, 150)
    stateful = _stateful_junk(lines[:100])  # duplicate, duplicate time, time backwards
    _send(d.tcp, lines[:100] + stateful)
    junk = _fuzz_lines(rng, lines[:100])
    # the junk scattered at random between the remaining valid lines (kept in order)
    mixed, valid, pending = [], [x.encode() for x in lines[100:]], list(junk)
    rng.shuffle(pending)
    while valid or pending:
        take_junk = pending and (not valid or rng.random() < len(pending) / (len(pending) + len(valid)))
        mixed.append(pending.pop() if take_junk else valid.pop(0))
    _send(d.tcp, mixed, chunk=37)
    junk = junk + stateful
    # a flood on another connection: rejected before parsing, connection kept
    flood_line = json.dumps({"machine": "FLOOD", "t": t0, "probe": "X", "amplitude_um_pp": 1.0,
                             "phase_lag_deg": 1.0, "speed_rpm": 1.0})
    _send(d.tcp, [flood_line] * 6000, chunk=6000)
    n_expected_rejects = len(junk) + 6000 - 1  # one flood line is accepted, the rest are flood or duplicate
    _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="FLOOD") == 1, what="the flood")
    _wait(lambda: sum(v for (n, _l), v in d.metrics().items() if n == "spiralwatch_samples_rejected_total")
          >= n_expected_rejects, what="all rejects counted")
    m = d.metrics()
    rej = {dict(lab)["reason"]: v for (n, lab), v in m.items() if n == "spiralwatch_samples_rejected_total"}
    assert sum(rej.values()) == n_expected_rejects, rej
    assert metric_value(m, "spiralwatch_samples_accepted_total", machine="TG1") == len(samples)
    assert metric_value(m, "spiralwatch_samples_accepted_total", machine="FLOOD") == 1
    assert rej["flood"] >= 3000 and rej["flood"] + rej["duplicate"] == 5999 + 1  # + the stateful duplicate
    for reason in ("invalid json", "wrong type", "nan", "amplitude too large", "speed too large",
                   "phase out of range", "negative amplitude", "unknown machine", "unknown probe", "time backwards",
                   "duplicate", "duplicate time", "future", "bad time", "line too long", "not an object",
                   "unknown event kind"):
        assert rej.get(reason, 0) >= 1, (reason, rej)
    assert rej["invalid json"] >= 150  # random bytes and truncated JSON
    status, health = d.health()
    assert status == 200 and health["status"] == "ok"
    _send(d.tcp, _spiral_lines("TG1", ["DE X"], t0, 1, start=10000)[0])  # still ingesting
    _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == len(samples) + 1)
    log_text = d.log_path.read_text()
    assert log_text.count("rejected input (flood)") <= 5  # rate-limited log lines
    assert d.stop(signal.SIGINT) == 0  # SIGINT stops as cleanly as SIGTERM
    got, reports = _recorded(tmp_path / "rec", "TG1")
    assert [_key(s) for s in got][:len(samples)] == [_key(s) for s in samples] and len(got) == len(samples) + 1


def test_sigkill_loses_at_most_the_last_flush_and_restart_resumes_the_tracker(tmp_path):
    from monitor.tracking.tracker import SpiralTracker

    cfg = _toml(tmp_path, _base(flush=0.2, ckpt=0.5, machine_extra="[machine.tracker]\nnoise_um = 0.2"))
    state = tmp_path / "state"
    d = DaemonProcess(cfg, state, tmp_path / "daemon.log")
    t0 = time.time() - 5 * 86400
    lines, samples = _spiral_lines("TG1", ["DE X", "DE Y"], t0, 20000, dt=2.0)
    stop = threading.Event()
    sent = [0]

    def sender():
        try:
            with socket.create_connection(d.tcp) as s:
                for i in range(0, len(lines), 20):
                    if stop.is_set():
                        return
                    s.sendall("".join(x + "\n" for x in lines[i:i + 20]).encode())
                    sent[0] = i + 20
                    time.sleep(0.004)
        except OSError:
            pass

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    durable = 0
    t_kill = time.monotonic() + 2.0
    while time.monotonic() < t_kill:
        durable = max(durable, d.value("spiralwatch_samples_durable_total", machine="TG1"))
        time.sleep(0.05)
    d.kill()  # SIGKILL mid-stream
    stop.set()
    th.join(5)
    assert durable > 500, "the stream did not get going"
    ck1 = dcheckpoint.read_checkpoint(state)
    assert ck1 is not None and not ck1["clean"]
    got, reports = _recorded(tmp_path / "rec", "TG1")  # read_mcap salvages the footerless file
    assert reports[-1][1].truncated and "without the summary" in reports[-1][1].lost
    assert all(not r.rejected for _f, r in reports)
    n = len(got)
    assert n >= durable, f"{n} samples in the files, {durable} were reported durable"
    assert [_key(s) for s in got] == [_key(s) for s in samples[:n]]  # a prefix: nothing lost before it
    assert n <= sent[0]
    footerless = reports[-1][0]

    # expected tracker: the checkpointed state + the recorded samples after it
    mck = ck1["machines"]["TG1"]
    cut = mck["last_t"]
    replay = [s for s in got if s.t > cut.get(s.probe, -math.inf)]
    tr = SpiralTracker.from_dict(mck["tracker"]["state"])
    for s in replay:
        tr.update(s)
        tr.pop_alarms()  # the daemon hands alarms over after every update

    d2 = DaemonProcess(cfg, state, tmp_path / "daemon2.log")
    assert d2.value("spiralwatch_replayed_samples") == len(replay)
    assert footerless.read_bytes()[-8:] == MAGIC  # rewritten in place at start (recover_on_start)
    new_lines, new_samples = _spiral_lines("TG1", ["DE X", "DE Y"], t0, 5, dt=2.0, start=(n + 1) // 2 + 1)
    assert new_samples[0].t > got[-1].t  # continues after the last recorded sample
    _send(d2.tcp, [lines[n - 2], lines[n - 1]] + new_lines)  # a resend of recorded samples, then new ones
    _wait(lambda: d2.value("spiralwatch_samples_accepted_total", machine="TG1") == len(new_samples))
    assert d2.value("spiralwatch_samples_rejected_total", reason="already recorded") == 2
    assert d2.stop() == 0
    for s in new_samples:
        tr.update(s)
        tr.pop_alarms()
    ck2 = dcheckpoint.read_checkpoint(state)
    assert ck2["clean"]
    restored = json.dumps(ck2["machines"]["TG1"]["tracker"]["state"], sort_keys=True)
    expected = json.dumps(json.loads(json.dumps(tr.to_dict())), sort_keys=True)
    assert restored == expected  # resumed exactly: no re-learning, nothing processed twice
    all_got, reports2 = _recorded(tmp_path / "rec", "TG1")
    assert [_key(s) for s in all_got] == [_key(s) for s in samples[:n] + new_samples]
    assert all(not r.truncated for _f, r in reports2)


# =========================================================================== OPC UA


class _UaServer:
    """An asyncua server on a thread of its own (the daemon runs in a subprocess)."""

    def __init__(self, probes, t_initial):
        from asyncua import Server, ua

        self.ua = ua
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.nodes = {}
        self.error = None
        self.probes = probes
        self.t_initial = t_initial
        self._Server = Server
        self.thread = threading.Thread(target=self._main, daemon=True)
        self.thread.start()
        if not self.ready.wait(30) or self.error:
            raise RuntimeError(f"OPC UA server did not start: {self.error}")

    def _main(self):
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self._start())
        self.loop.run_forever()

    async def _start(self):
        try:
            ua = self.ua
            srv = self.server = self._Server()
            await srv.init()
            srv.set_endpoint("opc.tcp://127.0.0.1:0/sw/")
            idx = self.idx = await srv.register_namespace("urn:spiralwatch:test")
            obj = await srv.nodes.objects.add_object(idx, "TG1")
            from datetime import datetime, timezone

            ts = datetime.fromtimestamp(self.t_initial, timezone.utc)
            for name, v in [("TG1.Speed", 3600.0)] + [(f"TG1.{p}.{r}", x) for p in self.probes
                                                      for r, x in (("Amplitude", 10.0), ("Phase", 20.0))]:
                node = await obj.add_variable(ua.NodeId(name, idx), name, 0.0)
                await node.write_value(ua.DataValue(ua.Variant(v, ua.VariantType.Double), SourceTimestamp=ts))
                self.nodes[name] = node
            await srv.start()
            self.port = srv.bserver._server.sockets[0].getsockname()[1]
        except Exception as err:  # noqa: BLE001
            self.error = err
        self.ready.set()

    def write(self, values, t, status=None):
        """Write {node name: value} with source timestamp t (s since epoch)."""
        from datetime import datetime, timezone

        ua = self.ua
        ts = datetime.fromtimestamp(t, timezone.utc)

        async def go():
            for name, v in values.items():
                kw = {} if status is None else {"StatusCode": ua.StatusCode(status)}
                await self.nodes[name].write_value(ua.DataValue(ua.Variant(float(v), ua.VariantType.Double),
                                                                SourceTimestamp=ts, **kw))

        asyncio.run_coroutine_threadsafe(go(), self.loop).result(10)

    def close(self):
        async def stop():
            await self.server.stop()
            rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in rest:
                t.cancel()
            await asyncio.gather(*rest, return_exceptions=True)

        try:
            asyncio.run_coroutine_threadsafe(stop(), self.loop).result(10)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(10)


def test_opcua_source_pairs_amplitude_and_phase_by_source_timestamp(tmp_path):
    pytest.importorskip("asyncua", reason="asyncua (OPC UA) is not installed: pip install asyncua")
    probes = ["DE_X", "DE_Y"]
    t0 = float(int(time.time()) - 7200)
    server = _UaServer(probes, t_initial=t0 - 100)
    try:
        nodes = "".join(f"""
[[sources.opcua.probe]]
machine = "TG1"
probe = "{p.replace('_', ' ')}"
amplitude = "ns={server.idx};s=TG1.{p}.Amplitude"
phase = "ns={server.idx};s=TG1.{p}.Phase"
speed = "ns={server.idx};s=TG1.Speed"
""" for p in probes)
        text = _base().replace("[sources.tcp]\nport = 0\n", f"""
[[sources.opcua]]
url = "opc.tcp://127.0.0.1:{server.port}/sw/"
publishing_interval_ms = 20
pair_timeout_s = 1.0
reconnect_s = 0.5
{nodes}
""")
        d = DaemonProcess(_toml(tmp_path, text), tmp_path / "state", tmp_path / "daemon.log")
        # the subscription first delivers the current values (one pair per probe at t0 - 100)
        _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == 2, what="initial values")
        assert d.value("spiralwatch_source_connected", source="opcua[0]") == 1
        expect = [(t0 - 100, "DE X", 10.0, 20.0, 3600.0, "good"), (t0 - 100, "DE Y", 10.0, 20.0, 3600.0, "good")]
        for k in range(20):
            t = t0 + 10 * k + 0.125
            vals = {"TG1.Speed": 3600.0}
            for j, p in enumerate(probes):
                vals[f"TG1.{p}.Amplitude"] = 30.0 + k + j
                vals[f"TG1.{p}.Phase"] = (15.0 * k + 90 * j) % 360
                expect.append((t, p.replace("_", " "), 30.0 + k + j, (15.0 * k + 90 * j) % 360, 3600.0, "good"))
            server.write(vals, t)
            time.sleep(0.01)
        t_odd = t0 + 500
        server.write({"TG1.DE_X.Amplitude": 1.0, "TG1.DE_X.Phase": 2.0}, t_odd, status=0x40000000)  # Uncertain
        expect.append((t_odd, "DE X", 1.0, 2.0, 3600.0, "suspect"))
        server.write({"TG1.DE_Y.Amplitude": 1.0}, t_odd, status=0x80000000)  # Bad: arrives without a value
        server.write({"TG1.DE_Y.Amplitude": 99.0}, t0 + 600)  # no phase: unpaired
        _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == len(expect),
              what="all OPC UA samples")
        _wait(lambda: d.value("spiralwatch_samples_rejected_total", reason="unpaired") == 1, 10, "unpaired")
        assert d.value("spiralwatch_samples_rejected_total", reason="bad status") == 1
        assert d.stop() == 0
    finally:
        server.close()
    got, reports = _recorded(tmp_path / "rec", "TG1")
    assert sorted(_key(s) for s in got) == sorted(expect)
    assert all(not r.truncated for _f, r in reports)
