"""Two daemons configured to own one machine (monitor/apps/daemon/claims.py), on a real
``nats-server -js`` (the fixture of test_nats.py): the first claim holds, the second daemon
refuses the machine and says so in /healthz; a claim left by a dead process of this host is
taken over; a machine listed twice in one config is a config error."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import time

import pytest

from monitor.apps.daemon.core import Daemon
from monitor.apps.daemon.errors import DaemonConfigError
from test_daemon import _toml, _until
from test_nats import _inproc, _machine_stream, _publish, _sample_msg, nats_server, nats_url  # noqa: F401

SITE = "claims"


def _cfg(tmp_path, url, name, machines):
    d = tmp_path / name
    d.mkdir()
    return _inproc(d, url, SITE, machines=machines)


async def _claims_after_start(cfg) -> dict:
    """The nats source's /healthz part of a daemon started on ``cfg`` (then stopped)."""
    d = Daemon(cfg)
    await d.start()
    try:
        return d.health()[1]["sources"]["nats"]
    finally:
        await d.shutdown()


def test_the_first_claim_holds_and_the_second_daemon_refuses(tmp_path, nats_url):
    a_cfg = _cfg(tmp_path, nats_url, "a", ("TG1", "TG2"))
    b_cfg = _cfg(tmp_path, nats_url, "b", ("TG2", "TG3"))  # TG2 in both: a misconfigured split
    t0 = time.time() - 86400
    per = {m: _machine_stream(k, 20, t0) for k, m in enumerate(("TG1", "TG2", "TG3"))}
    items = [(f"spiralwatch.{SITE}.{m}.samples", _sample_msg(m, s), f"{m}|{s.probe}|{s.t!r}")
             for m, ss in per.items() for s in ss]

    async def run():
        a = Daemon(a_cfg)
        await a.start()
        b = Daemon(b_cfg)
        await b.start()
        try:
            await _until(lambda: a.sources[0].connected and b.sources[0].connected, 10.0, "both sources reading")
            status_a, ha = a.health()
            status_b, hb = b.health()
            na, nb = ha["sources"]["nats"], hb["sources"]["nats"]
            assert status_a == "ok" and na["claims_held"] == 2 and na["ownership_conflicts"] == {}
            assert status_b == "degraded" and nb["claims_held"] == 1 and "TG2" in hb["problem"]
            assert nb["ownership_conflicts"] == {"TG2": {"host": socket.gethostname(), "pid": os.getpid(),
                                                         "config": str(a_cfg.source)}}
            assert b.sources[0].address()["consumers"] == [f"{SITE}_TG3"]
            await _publish(nats_url, items)
            n = len(per["TG1"])
            await _until(lambda: all(a.machines[m].accepted == n for m in ("TG1", "TG2"))
                         and b.machines["TG3"].accepted == n, 20.0, "every owned machine to be read")
            await asyncio.sleep(0.5)
            assert b.machines["TG2"].accepted == 0  # never tracked twice
        finally:
            await b.shutdown()
            await a.shutdown()
        # a clean stop releases the claims: a new daemon gets TG2 at once
        hc = await _claims_after_start(b_cfg)
        assert hc["claims_held"] == 2 and hc["ownership_conflicts"] == {}

    asyncio.run(run())


def test_a_claim_of_a_dead_process_is_taken_over(tmp_path, nats_url):
    import nats

    dead = subprocess.Popen(["true"])
    dead.wait()  # reaped: its pid runs no more
    cfg = _cfg(tmp_path, nats_url, "d", ("TG7",))

    async def run():
        nc = await nats.connect(nats_url)
        js = nc.jetstream()
        from nats.js.errors import BucketNotFoundError

        try:
            kv = await js.key_value("spiralwatch_claims")
        except BucketNotFoundError:
            kv = await js.create_key_value(bucket="spiralwatch_claims", ttl=15.0, history=1)
        stale = {"host": socket.gethostname(), "pid": dead.pid, "config": "killed.toml", "instance": "x"}
        await kv.put(f"SPIRALWATCH.{SITE}_TG7", json.dumps(stale).encode())
        await nc.close()
        h = await _claims_after_start(cfg)
        assert h["claims_held"] == 1 and h["ownership_conflicts"] == {}

    asyncio.run(run())


def test_a_machine_owned_twice_in_one_config_is_an_error(tmp_path):
    from monitor.apps.daemon import config as dconfig

    text = ('[daemon]\nowns = ["TG1", "TG2", "TG1"]\n[[machine]]\nname = "TG1"\nprobes = ["X"]\n'
            '[[machine]]\nname = "TG2"\nprobes = ["X"]\n[sources.tcp]\nport = 0\n')
    with pytest.raises(DaemonConfigError, match=r"owns: 'TG1' listed twice"):
        dconfig.load_config(_toml(tmp_path, text))
