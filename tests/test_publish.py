"""spiralwatch publish against a real nats-server with JetStream on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest

from monitor.io.mcapfile import samples_frame
from monitor.io.records import Event, Metadata, Recording

from test_nats import _free_port, nats_server, nats_url  # noqa: F401 - fixtures: a real nats-server -js


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rows = [(1.7e9 + 10 * k, p, 20.0 + k * 0.01, (40.0 + k) % 360, 3600.0, "good") for k in range(50)
            for p in ("DE X", "DE Y")]
    path = tmp_path_factory.mktemp("rec") / "unit 7.mcap"
    from monitor.io.mcapfile import write_mcap

    rec = Recording(samples=samples_frame(rows), events=(Event(1.7e9 + 5, "brushes_in", None, "in"),),
                    metadata=Metadata(machine="TG 1.a"))
    write_mcap(path, rec.samples, events=rec.events, metadata=rec.metadata)
    return path, rows


def _cli(*argv):
    code = "import sys; from monitor.cli import main; raise SystemExit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)


async def _drain(url, subject, n):
    import nats

    nc = await nats.connect(url)
    js = nc.jetstream()
    sub = await js.pull_subscribe(subject, durable=None)
    out = []
    while len(out) < n:
        batch = await sub.fetch(min(100, n - len(out)), timeout=5)
        for m in batch:
            out.append((m.subject, json.loads(m.data), m.headers.get("Nats-Msg-Id")))
            await m.ack()
    info = await js.stream_info("SPIRALWATCH")
    await nc.close()
    return out, info.state.messages


def test_publish_then_resend_is_deduplicated(nats_url, recording):
    path, rows = recording
    res = _cli("publish", str(path), "--nats", nats_url, "--site", "plant-2", "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["schema"] == "spiralwatch.publish/1" and d["samples"] == 100 and d["events"] == 1
    assert d["subjects"] == ["spiralwatch.plant-2.TG_1_a.samples", "spiralwatch.plant-2.TG_1_a.events"]
    msgs, stored = asyncio.run(_drain(nats_url, "spiralwatch.plant-2.>", 101))
    assert stored == 101
    samples = [m for s, m, _ in msgs if s.endswith(".samples")]
    assert [(m["t"], m["probe"], m["amplitude_um_pp"], m["phase_lag_deg"]) for m in samples] == \
        [(r[0], r[1], r[2], r[3]) for r in rows]
    assert all(m["machine"] == "TG 1.a" and m["quality"] == "good" for m in samples)
    ev = [m for s, m, _ in msgs if s.endswith(".events")]
    assert ev == [{"machine": "TG 1.a", "t": 1.7e9 + 5, "event": "brushes_in", "value": None, "text": "in"}]
    assert len({h for _, _, h in msgs}) == 101  # one message id per message
    again = json.loads(_cli("publish", str(path), "--nats", nats_url, "--site", "plant-2", "--json").stdout)
    assert again["duplicates"] == 101 and again["samples"] == 0
    _, stored = asyncio.run(_drain(nats_url, "spiralwatch.plant-2.>", 0))
    assert stored == 101


def test_unreachable_broker_is_one_error_line(recording):
    path, _ = recording
    res = _cli("publish", str(path), "--nats", f"nats://127.0.0.1:{_free_port()}")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("spiralwatch: error: NATS broker") and "unreachable" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
