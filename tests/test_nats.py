"""The daemon's NATS JetStream source, partitioning and results, against a real
``nats-server -js`` on 127.0.0.1 (Debian's package; .ci/run installs it).

The fleet test runs real daemon processes: two partitions of 20 machines on one stream,
one killed with SIGKILL mid-stream and started again, against one daemon reading the
same stream alone.
"""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from monitor.apps.daemon import config as dconfig
from monitor.apps.daemon.core import Daemon
from monitor.apps.daemon.errors import DaemonConfigError
from monitor.io.records import Sample
from test_daemon import (DaemonProcess, _key, _no_daemon_left_behind, _recorded, _toml, _until,  # noqa: F401
                         _wait)

NATS = shutil.which("nats-server") or "/usr/sbin/nats-server"
ROOT = Path(__file__).resolve().parents[1]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class NatsServer:
    """``nats-server -js`` on 127.0.0.1; :meth:`stop` and :meth:`start` keep port and store."""

    def __init__(self, store: Path):
        if not shutil.which(NATS):
            pytest.fail("nats-server is not installed (.ci/run installs Debian's nats-server package)")
        self.port = _free_port()
        self.store = store
        self.url = f"nats://127.0.0.1:{self.port}"
        self.proc = None
        self.start()

    def start(self):
        self.proc = subprocess.Popen([NATS, "-js", "-a", "127.0.0.1", "-p", str(self.port), "--store_dir",
                                      str(self.store)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.05)
        self.proc.kill()
        pytest.fail("nats-server did not start")

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def nats_server(tmp_path_factory):
    srv = NatsServer(tmp_path_factory.mktemp("js"))
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def nats_url(nats_server):
    return nats_server.url


def _sample_msg(machine, s: Sample) -> dict:
    return {"machine": machine, "t": s.t, "probe": s.probe, "amplitude_um_pp": s.amplitude_um_pp,
            "phase_lag_deg": s.phase_lag_deg, "speed_rpm": s.speed_rpm, "quality": s.quality}


def _machine_stream(k_machine: int, n: int, t0: float, probes=("X", "Y"), dt=10.0):
    """Samples of one machine: a growing spiral (even machines, period 1000-1500 s, from
    t0 + 600 s) or a steady vector (odd), with seeded noise of 0.2 um."""
    rng = np.random.default_rng(k_machine)
    period = 1000.0 + 25.0 * k_machine
    out = []
    for k in range(n):
        t = t0 + k * dt
        for j, p in enumerate(probes):
            spiral = k_machine % 2 == 0 and k * dt > 600
            rot = 8 * np.exp(2j * np.pi * k * dt / period) * (1 + 1e-4 * k) if spiral else 0
            z = (30 + rot) * np.exp(-0.5j * np.pi * j + 0.2j * k_machine) + 0.1 * (rng.normal() + 1j * rng.normal())
            s = Sample.from_phasor(t, p, z, 3600.0)
            out.append(Sample(s.t, p, s.amplitude_um_pp, 0.0 if s.phase_lag_deg >= 360.0 else s.phase_lag_deg, 3600.0))
    return out


async def _publish(url, items, pace_s=0.0, chunk=200):
    """Core-NATS publishes (JetStream captures them) of (subject, payload dict, msg id)."""
    import nats
    from nats.js.errors import NotFoundError

    nc = await nats.connect(url)
    js = nc.jetstream()
    try:  # the stream must exist before core publishes, or they go nowhere
        await js.stream_info("SPIRALWATCH")
    except NotFoundError:
        await js.add_stream(name="SPIRALWATCH", subjects=["spiralwatch.>"])
    for i, (subj, payload, mid) in enumerate(items):
        await nc.publish(subj, json.dumps(payload).encode() if isinstance(payload, dict) else payload,
                         headers={"Nats-Msg-Id": mid})
        if (i + 1) % chunk == 0:
            await nc.flush()
            if pace_s:
                await asyncio.sleep(pace_s)
    await nc.flush()
    await nc.close()


async def _consumers(url, stream="SPIRALWATCH"):
    import nats

    nc = await nats.connect(url)
    js = nc.jetstream()
    out = {c.name: c for c in await js.consumers_info(stream)}
    await nc.close()
    return out


# =========================================================================== configuration


def test_partition_is_a_stable_hash_and_every_machine_has_one_owner(tmp_path, capsys):
    names = [f"unit {k}" for k in range(200)]
    code = ("import json, sys; from monitor.apps.daemon.config import partition_of; "
            "print(json.dumps([partition_of(n, 3) for n in json.loads(sys.argv[1])]))")
    other = json.loads(subprocess.run([sys.executable, "-c", code, json.dumps(names)], capture_output=True,
                                      text=True, cwd=ROOT, check=True).stdout)
    here = [dconfig.partition_of(n, 3) for n in names]
    assert here == other  # the same in another process (Python's hash() is salted per process)
    assert all(40 <= here.count(i) <= 93 for i in range(3)), [here.count(i) for i in range(3)]  # +-4 sd of 66.7

    machines = "".join(f'[[machine]]\nname = "M{k:02d}"\nprobes = ["X"]\n' for k in range(20))
    text = ('[daemon]\ncheckpoint_dir = "state{partition}"\npartition = "0 of 2"\n' + machines
            + '[sources.nats]\nurl = "nats://127.0.0.1:4222"\n[sinks.mcap]\ndir = "rec{partition}"\n')
    shares = []
    for i in range(2):
        cfg = dconfig.load_config(_toml(tmp_path, text), partition=f"{i} of 2")
        assert cfg.partition == (i, 2) and cfg.fleet_machines == 20
        assert cfg.checkpoint_dir == tmp_path / f"state{i}" and cfg.mcap.dir == tmp_path / f"rec{i}"
        shares.append({m.name for m in cfg.machines})
    assert shares[0].isdisjoint(shares[1]) and shares[0] | shares[1] == {f"M{k:02d}" for k in range(20)}
    import monitor.cli.daemon  # noqa: F401 - registers the command
    from monitor.cli import main

    assert main(["daemon", "--config", str(tmp_path / "daemon.toml"), "--partition", "1/2", "--check", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["partition"] == [1, 2] and out["fleet_machines"] == 20
    assert out["sources"]["nats"]["stream"] == "SPIRALWATCH"
    assert {m["name"] for m in out["machines"]} == shares[1]
    owns = dconfig.load_config(_toml(tmp_path, text.replace('partition = "0 of 2"', 'owns = ["M03", "M07"]')))
    assert [m.name for m in owns.machines] == ["M03", "M07"]
    for bad, match in ((('"0 of 2"', '"2 of 2"'), r"partition = '2 of 2': need 0 <= i < N"),
                       (('"0 of 2"', '"half"'), r"must be \"i of N\""),
                       (('partition = "0 of 2"', 'owns = ["M99"]'), r"owns: 'M99' is not a \[\[machine\]\]"),
                       (('url = "nats://', 'url = "http://'), r"\[sources.nats\]: url = 'http://127.0.0.1:4222'"),
                       (('[sources.nats]\n', '[sources.nats]\nbatch = 0\n'), r"batch = 0 must be > 0")):
        with pytest.raises(DaemonConfigError, match=match):
            dconfig.load_config(_toml(tmp_path, text.replace(*bad)))


def test_docs_example_shows_every_nats_key():
    import tomllib

    text = (ROOT / "docs" / "daemon.md").read_text()
    import re

    block = max(re.findall(r"```toml\n(.*?)```", text, re.S), key=len)
    data = tomllib.loads(block)
    assert set(data["sources"]["nats"]) == set(dconfig.NatsConfig.__dataclass_fields__)
    assert '# partition = "0 of 2"' in block and "# owns = [" in block


def test_unreachable_broker_is_one_error_at_start(tmp_path):
    cfg = _toml(tmp_path, f'[[machine]]\nname = "TG1"\nprobes = ["X"]\n[sources.nats]\n'
                          f'url = "nats://127.0.0.1:{_free_port()}"\nconnect_timeout_s = 0.5\n')
    code = "import sys; from monitor.cli import main; raise SystemExit(main(sys.argv[1:]))"
    res = subprocess.run([sys.executable, "-c", code, "daemon", "--config", str(cfg)], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    errors = [x for x in res.stderr.splitlines() if x.startswith("spiralwatch: error:")]
    assert len(errors) == 1 and "NATS broker" in errors[0] and "unreachable" in errors[0], res.stderr


# =========================================================================== in-process source


def _inproc(tmp_path, url, site, extra="", machines=("TG1",)):
    ms = "".join(f'[[machine]]\nname = "{m}"\nprobes = ["X", "Y"]\n' for m in machines)
    text = (f'[daemon]\ncheckpoint_dir = "state"\nflush_interval_s = 0.1\n[limits]\nmachine_rate = 0\n'
            f'restart_backoff_s = 0.2\nrestart_backoff_max_s = 0.5\n{ms}'
            f'[sources.nats]\nurl = "{url}"\nsite = "{site}"\nconsumer_prefix = "{site}"\nfetch_timeout_s = 0.3\n'
            f'connect_timeout_s = 0.5\n{extra}[sinks.mcap]\ndir = "rec"\n[sinks.alarms]\npath = "alarms.jsonl"\n')
    return dconfig.load_config(_toml(tmp_path, text))


def test_acked_once_durable_duplicates_and_malformed_are_counted_results_published(tmp_path, nats_url):
    import nats

    site = "unit"
    cfg = _inproc(tmp_path, nats_url, site, extra="publish_results = true\nresults_interval_s = 50.0\n"
                                                "batch = 16\nmax_in_flight = 7\n")  # small: the bound is exercised
    t0 = time.time() - 86400
    samples = _machine_stream(0, 150, t0)
    subj = f"spiralwatch.{site}.TG1.samples"
    items = [(subj, _sample_msg("TG1", s), f"TG1|{s.probe}|{s.t!r}") for s in samples]
    resent = [(subj, _sample_msg("TG1", s), f"again {s.probe} {s.t!r}") for s in samples[100:104]]  # new ids
    junk = [(subj, b"{not json", "junk 1"), (subj, b"[1, 2]", "junk 2"),
            (subj, json.dumps(_sample_msg("TG9", samples[0])).encode(), "junk 3"),  # another machine's payload
            (f"spiralwatch.{site}.TG1.events", json.dumps({"machine": "TG1", "t": t0 + 5, "event": "load",
                                                           "value": 400.0}).encode(), "event 1")]

    async def run():
        results = []
        nc = await nats.connect(nats_url)

        async def on_result(m):
            results.append((m.subject, json.loads(m.data)))

        await nc.subscribe(f"spiralwatch.{site}.*.results.>", cb=on_result)
        d = Daemon(cfg)
        await d.start()
        src = d.sources[0]
        await _publish(nats_url, junk[3:] + items[:120] + junk[:3] + resent + items[120:])
        mr = d.machines["TG1"]
        await _until(lambda: mr.accepted == len(samples) and src.acked == src.received == len(items) + 8, 20.0,
                     "everything processed and acknowledged")
        assert mr.sink.durable == len(samples)
        st = d.health()[1]["sources"]["nats"]
        assert st["rejects"] == 7 and st["waiting_ack"] == 0 and st["in_flight"] == 0 and 0 < st["in_flight_max"] <= 7
        assert d.rejected == {"invalid json": 1, "not an object": 1, "malformed message": 1, "duplicate": 4}
        info = (await _consumers(nats_url))[f"{site}_TG1"]
        assert info.num_ack_pending == 0 and info.num_pending == 0  # the rejects were acknowledged too
        await asyncio.sleep(0.3)
        await d.shutdown()
        await nc.close()
        return results

    results = asyncio.run(run())
    got, _reports = _recorded(tmp_path / "rec", "TG1")
    assert [_key(s) for s in got] == [_key(s) for s in samples]  # once each, in order
    kinds = {s.rsplit(".", 1)[1] for s, _ in results}
    assert kinds == {"estimate", "state", "alarm"}, kinds
    assert all(s.startswith(f"spiralwatch.{site}.TG1.results.") and m["machine"] == "TG1" for s, m in results)
    from monitor.sinks.topics import TOPIC_ALARMS, TOPIC_ESTIMATE, TOPIC_STATE, VERSIONS

    topic = {"estimate": TOPIC_ESTIMATE, "state": TOPIC_STATE, "alarm": TOPIC_ALARMS}
    assert all(m["version"] == VERSIONS[topic[s.rsplit(".", 1)[1]]] for s, m in results)
    alarms = [json.loads(x) for x in (tmp_path / "alarms.jsonl").read_text().splitlines()]
    pub = [m for s, m in results if s.endswith(".alarm")]
    assert [(a["t"], a["kind"]) for a in pub] == [(a["t"], a["kind"]) for a in alarms] and alarms
    est = [m for s, m in results if s.endswith(".estimate")]
    assert len(est) <= math.ceil(150 * 10.0 / 50.0) + 1  # one per results_interval_s of sample time


def test_broker_down_while_running_is_counted_and_retried_nothing_lost(tmp_path, tmp_path_factory):
    srv = NatsServer(tmp_path_factory.mktemp("js_down"))
    try:
        site = "down"
        cfg = _inproc(tmp_path, srv.url, site)
        t0 = time.time() - 86400
        samples = _machine_stream(1, 100, t0)
        subj = f"spiralwatch.{site}.TG1.samples"
        items = [(subj, _sample_msg("TG1", s), f"{s.probe}|{s.t!r}") for s in samples]

        async def run():
            d = Daemon(cfg)
            await d.start()
            src = d.sources[0]
            mr = d.machines["TG1"]
            await _publish(srv.url, items[:100])
            await _until(timeout=20.0, fn=lambda: mr.accepted == 100, what="the first 100")
            srv.stop()
            await _until(timeout=20.0, fn=lambda: not src.connected and src.errors >= 1, what="the loss to be seen")
            status, body = d.health()
            assert status == "degraded" and "nats" in body["problem"]
            await asyncio.sleep(1.5)  # retries against a closed port, backed off
            errors_down = src.errors
            assert errors_down >= 2 and src.restarts >= 2
            srv.start()
            await _until(timeout=20.0, fn=lambda: src.connected, what="the reconnection")
            await _publish(srv.url, items[100:])
            await _until(timeout=20.0, fn=lambda: mr.accepted == len(samples), what="the rest")
            assert d.health()[0] == "ok" and d.health()[1]["sources"]["nats"]["errors"] == errors_down
            await d.shutdown()

        asyncio.run(run())
        got, _ = _recorded(tmp_path / "rec", "TG1")
        assert [_key(s) for s in got] == [_key(s) for s in samples]
    finally:
        srv.stop()


# =========================================================================== the fleet: 2 daemons, kill -9


FLEET_TOML = """
[daemon]
checkpoint_dir = "{name}/state"
flush_interval_s = 0.2
checkpoint_interval_s = 1.0
{partition}
[limits]
machine_rate = 0
{machines}
[sources.nats]
url = "{url}"
site = "fleet"
consumer_prefix = "{name}"
batch = 128
[sinks.mcap]
dir = "{name}/rec"
[sinks.alarms]
path = "{name}/alarms.jsonl"
[sinks.http]
port = 0
"""


def _alarm_rows(path: Path):
    rows = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    return [{k: v for k, v in a.items() if k != "raised_at"} for a in rows]


def test_two_partitioned_daemons_kill9_restart_store_every_sample_once_alarms_as_one_daemon(tmp_path, nats_url):
    names = [f"M{k:02d}" for k in range(20)]
    shares = [[n for n in names if dconfig.partition_of(n, 2) == i] for i in range(2)]
    assert all(len(s) >= 5 for s in shares)
    machines = "".join(f'[[machine]]\nname = "{n}"\nprobes = ["X", "Y"]\n[machine.tracker]\nnoise_um = 0.2\n'
                       for n in names)

    def cfg(name, partition):
        return _toml(tmp_path, FLEET_TOML.format(name=name, url=nats_url, machines=machines,
                                                 partition=f'partition = "{partition}"' if partition else ""),
                     name=f"{name}.toml")

    t0 = time.time() - 30 * 86400
    n_scans = 180
    per = {n: _machine_stream(k, n_scans, t0) for k, n in enumerate(names)}
    items = []
    for i in range(n_scans * 2):  # time order across the fleet, as plant gateways publish
        for n in names:
            s = per[n][i]
            items.append((f"spiralwatch.fleet.{n}.samples", _sample_msg(n, s), f"{n}|{s.probe}|{s.t!r}"))
            if i == 100:
                items.append((f"spiralwatch.fleet.{n}.events", {"machine": n, "t": s.t, "event": "load",
                                                                "value": 400.0}, f"{n}|load|{s.t!r}"))
            if i in (150, 151):  # a gateway resending with new ids: in the stream twice, stored once
                items.append((f"spiralwatch.fleet.{n}.samples", _sample_msg(n, s), f"again {n}|{s.probe}|{s.t!r}"))
    n_first = len(items) // 4
    asyncio.run(_publish(nats_url, items[:n_first]))

    solo = DaemonProcess(cfg("solo", None), tmp_path / "solo" / "state", tmp_path / "solo.log")
    d0 = DaemonProcess(cfg("p0", "0 of 2"), tmp_path / "p0" / "state", tmp_path / "p0.log")
    d1 = DaemonProcess(cfg("p1", "1 of 2"), tmp_path / "p1" / "state", tmp_path / "p1.log")
    pub = threading.Thread(target=lambda: asyncio.run(_publish(nats_url, items[n_first:], pace_s=0.02)), daemon=True)
    pub.start()
    share0 = len(shares[0]) * n_scans * 2

    def durable0():
        return sum(d0.value("spiralwatch_samples_durable_total", machine=n) or 0 for n in shares[0])

    _wait(lambda: durable0() > share0 // 4, timeout=60, what="partition 0 to get going", interval=0.1)
    d0.kill()  # SIGKILL mid-stream
    pub.join(60)
    assert not pub.is_alive()
    killed_at = [len(_recorded(tmp_path / "p0" / "rec", n)[0]) for n in shares[0]]
    assert sum(killed_at) < share0, "the kill came after the end of the stream"
    d0 = DaemonProcess(cfg("p0", "0 of 2"), tmp_path / "p0" / "state", tmp_path / "p0b.log")
    last_t = {n: per[n][-1].t for n in names}

    def done(d, share):
        _status, h = d.health()
        return all(h["machines"][n]["last_t"] == last_t[n] for n in share)

    _wait(lambda: done(solo, names) and done(d0, shares[0]) and done(d1, shares[1]), timeout=120,
          what="every daemon to reach the end of the stream", interval=0.2)
    for d in (solo, d0, d1):
        assert d.stop() == 0
    info = asyncio.run(_consumers(nats_url))
    for prefix in ("solo", "p0", "p1"):
        mine = {k: v for k, v in info.items() if k.startswith(prefix + "_")}
        assert len(mine) == (20 if prefix == "solo" else len(shares[int(prefix[1])]))
        assert all(c.num_ack_pending == 0 and c.num_pending == 0 for c in mine.values())  # everything acknowledged

    for i, share in enumerate(shares):
        for n in names:
            got, reports = _recorded(tmp_path / f"p{i}" / "rec", n)
            if n not in share:
                assert got == []  # a machine lives in one daemon only
                continue
            assert [_key(s) for s in got] == [_key(s) for s in per[n]], n  # every sample once, in order
            assert all(not r.rejected for _f, r in reports)
    for n in names:
        assert [_key(s) for s in _recorded(tmp_path / "solo" / "rec", n)[0]] == [_key(s) for s in per[n]]

    alone = _alarm_rows(tmp_path / "solo" / "alarms.jsonl")
    split = _alarm_rows(tmp_path / "p0" / "alarms.jsonl") + _alarm_rows(tmp_path / "p1" / "alarms.jsonl")
    assert any(a["kind"] == "confirmed" for a in alone)  # the spirals were seen
    key = lambda a: (a["machine"], a["t"], a["kind"])  # noqa: E731
    assert sorted(split, key=key) == sorted(alone, key=key)
