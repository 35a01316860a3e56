"""The daemon for unattended plant use (issue 13): supervised sources, the time rules,
idempotent events, a hardened TCP listener, checkpoints off the event loop.

Everything runs on real sockets on 127.0.0.1 with an in-process daemon (the fake tracker
of test_daemon) unless a test says otherwise; kill -9 and OPC UA security are in
test_daemon_plant.py.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import random
import ssl
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monitor.apps.daemon import checkpoint as dcheckpoint
from monitor.apps.daemon import config as dconfig
from monitor.apps.daemon import core as dm
from monitor.apps.daemon.sources import Backoff
from monitor.apps.daemon.tcp import HTTP_REQUEST_LINE
from test_daemon import FAKE, _inproc_config, _recorded, _until

HYP = settings(max_examples=60, deadline=None, derandomize=bool(os.environ.get("CI")))


def _sample(machine, t, probe="X", phase=0.0, amp=10.0):
    return {"machine": machine, "t": t, "probe": probe, "amplitude_um_pp": amp, "phase_lag_deg": phase,
            "speed_rpm": 3000.0}


def _line(d) -> bytes:
    return (json.dumps(d) + "\n").encode()


# =========================================================================== supervision


def test_backoff_doubles_with_jitter_up_to_the_cap():
    b = Backoff(0.5, 4.0, random.Random(3))
    delays = [b.next() for _ in range(8)]
    caps = [min(4.0, 0.5 * 2 ** k) for k in range(8)]
    assert all(c / 2 <= d <= c for d, c in zip(delays, caps)), delays
    assert len({round(d, 9) for d in delays}) == len(delays)  # jittered: no two alike
    b.reset()
    assert 0.25 <= b.next() <= 0.5


def test_csv_tail_survives_a_huge_field_and_an_unterminated_quote(tmp_path):
    """Issue 13 item 1: the rows are counted rejects, the tail carries on, and the
    checkpointed offset is past them, so a restart does not stop there again."""
    csv_path = tmp_path / "m.csv"
    cfg = _inproc_config(tmp_path, f"""
[[machine]]
name = "M"
probes = ["X"]
tracker_class = "{FAKE}"
[[sources.tail]]
path = "m.csv"
machine = "M"
poll_interval_s = 0.02
[sinks.mcap]
dir = "rec"
[sinks.http]
port = 0
""")
    t0 = 1.75e9

    def row(k):
        return f"{t0 + k:.1f},X,{10 + k},{k % 360},3000\n"

    huge = "a" * (140 << 10)
    body = ("time,probe,amplitude,phase,speed\n" + row(0) + row(1)
            + f'{t0 + 2},X,"{huge}",2,3000\n'  # one field above the csv module's 128 KiB limit
            + f'{t0 + 3},X,"{",".join(["b" * 60000] * 3)}",3,3000\n'  # > 128 KiB in quotes, commas inside
            + row(4) + f'{t0 + 5},X,"11,5,3000\n' + row(6))  # an unterminated quote

    async def run(expect):
        d = dm.Daemon(cfg)
        await d.start()
        try:
            if not csv_path.exists():
                csv_path.write_text(body)
            await _until(lambda: d.machines["M"].accepted == expect, what=f"{expect} samples")
            src = d.sources[0]
            await _until(lambda: src.acked == csv_path.stat().st_size, what="the offset past every row")
            status, health = d.health()
            return d, src, status, health
        finally:
            await d.shutdown()

    d, src, status, health = asyncio.run(run(4))
    assert d.rejected == {"malformed row": 3}
    assert src.rejects == 3 and src.errors == 0 and src.restarts == 0
    assert status == "ok" and health["sources"]["tail m.csv"]["rejects"] == 3
    assert health["sources"]["tail m.csv"]["last_sample_t"] == t0 + 6
    ck = dcheckpoint.read_checkpoint(tmp_path / "state")
    assert ck["sources"][f"tail:{csv_path}"]["offset"] == csv_path.stat().st_size
    with open(csv_path, "a") as f:
        f.write(row(7))
    d2, *_ = asyncio.run(run(1))  # resumes after the bad rows: only the new one
    assert d2.rejected == {}
    got, _ = _recorded(tmp_path / "rec", "M")
    assert [s.t - t0 for s in got] == [0, 1, 4, 6, 7]


def test_health_is_degraded_while_a_source_is_down_and_metrics_show_each_source(tmp_path):
    cfg = _inproc_config(tmp_path, f"""
[[machine]]
name = "M"
probes = ["X"]
tracker_class = "{FAKE}"
[sources.tcp]
port = 0
[[sources.tail]]
path = "later.csv"
machine = "M"
poll_interval_s = 0.02
""")

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            first = d.health()
            (tmp_path / "later.csv").write_text("time,probe,amplitude,phase,speed\n1750000000,X,1,2,3\n")
            await _until(lambda: d.machines["M"].accepted == 1)
            return first, d.health(), d.render_metrics().decode()
        finally:
            await d.shutdown()

    (s1, h1), (s2, h2), text = asyncio.run(run())
    assert s1 == "degraded" and "tail later.csv" in h1["problem"] and h1["sources"]["tcp"]["connected"]
    assert s2 == "ok" and h2["sources"]["tail later.csv"]["connected"]
    from monitor.apps.daemon.health import metric_value, parse_metrics

    m = parse_metrics(text)
    assert metric_value(m, "spiralwatch_source_connected", source="tail later.csv") == 1
    assert metric_value(m, "spiralwatch_source_last_sample_time_seconds", source="tail later.csv") == 1.75e9
    for name in ("rejects", "errors", "restarts"):
        assert ("spiralwatch_source_%s_total" % name, frozenset({("source", "tcp")})) in m


# =========================================================================== time and events


def _process_daemon(tmp_path, limits=""):
    tmp_path.mkdir(parents=True, exist_ok=True)
    cfg = _inproc_config(tmp_path, f"""{limits}
[[machine]]
name = "M"
probes = ["X", "Y"]
tracker_class = "{FAKE}"
[sources.tcp]
port = 0
""")
    d = dm.Daemon(cfg)
    d._restore(None)
    return d


def test_a_sample_ahead_of_the_clock_is_future_and_does_not_move_the_time_mark(tmp_path):
    d = _process_daemon(tmp_path)
    now = time.time()
    assert d.limits.max_future_s == 5.0  # the default tolerance
    assert not d.process(_sample("M", now + 60.0), "test")
    assert d.rejected == {"future": 1}
    assert d.process(_sample("M", now - 1.0), "test")  # a real sample after it is not "time backwards"
    assert d.process(_sample("M", now + 2.0, phase=1.0), "test")  # within the tolerance
    assert d.machines["M"].alarms == 0


def test_sustained_time_rejects_raise_one_data_quality_alarm(tmp_path):
    d = _process_daemon(tmp_path, "time_alarm_rejects = 5\ntime_alarm_window_s = 60.0")
    now = time.time()
    for k in range(4):
        d.process(_sample("M", now + 100 + k), "tcp 10.0.0.7:5000")
    assert d.machines["M"].alarms == 0  # 4 < 5
    d.process(_sample("M", now + 200), "tcp 10.0.0.7:5000")
    assert d.machines["M"].alarms == 1
    for k in range(10):  # more within the window: no second alarm
        d.process(_sample("M", now + 300 + k), "tcp 10.0.0.7:5000")
    assert d.machines["M"].alarms == 1 and d.rejected["future"] == 15
    assert [k[1] for k in d.machines["M"].alarms_seen] == ["data quality"]
    other = _process_daemon(tmp_path / "o", "time_alarm_rejects = 5")
    for k in range(20):  # other rejects do not count
        other.process(_sample("M", now - 10, amp=-1.0), "test")
    assert other.machines["M"].alarms == 0


def test_events_are_idempotent(tmp_path):
    d = _process_daemon(tmp_path)
    t = time.time() - 100.0
    ev = {"machine": "M", "t": t, "event": "brushes_in", "text": "new brushes"}
    assert d.process(ev, "test")
    assert not d.process(dict(ev), "test") and d.rejected == {"duplicate": 1}
    assert d.process({"machine": "M", "t": t, "event": "load", "value": 3.0}, "test")  # same time, other kind
    assert d.process({"machine": "M", "t": t + 5, "event": "load", "value": 4.0}, "test")
    assert not d.process(dict(ev), "test") and d.rejected["duplicate"] == 2  # a late resend: still duplicate
    assert not d.process({"machine": "M", "t": t + 1, "event": "operator"}, "test")
    assert d.rejected["time backwards"] == 1
    assert d.machines["M"].events == 3
    # the events survive a checkpoint round trip: after a restart a resend is still rejected
    d2 = _process_daemon(tmp_path / "r")
    d2._restore({"machines": {"M": {"events": d.machines["M"].events_state(), "last_event_t": t + 5}}})
    d2.machines["M"].resume_event_t = t + 5
    assert not d2.process({"machine": "M", "t": t + 5, "event": "load", "value": 4.0}, "test")
    assert not d2.process(dict(ev), "test")
    assert d2.rejected == {"duplicate": 2}
    assert d2.process({"machine": "M", "t": t + 6, "event": "load", "value": 4.0}, "test")


# =========================================================================== TCP


def _tcp_config(tmp_path, extra="", limits="", idle=0.6):
    return _inproc_config(tmp_path, f"""{limits}
[[machine]]
name = "M"
probes = ["X"]
tracker_class = "{FAKE}"
[sources.tcp]
port = 0
idle_timeout_s = {idle}
line_timeout_s = 0.4
{extra}
""")


async def _closed(reader, timeout=3.0) -> bool:
    """True when the server closes the connection within ``timeout`` s."""
    try:
        while True:
            data = await asyncio.wait_for(reader.read(1024), timeout)
            if not data:
                return True
    except asyncio.TimeoutError:  # (an OSError since Python 3.11: first)
        return False
    except (ConnectionError, OSError):
        return True


def test_tcp_idle_and_partial_line_timeouts_close_connections(tmp_path):
    async def run():
        d = dm.Daemon(_tcp_config(tmp_path))
        await d.start()
        port = d.sources[0].port
        try:
            r1, w1 = await asyncio.open_connection("127.0.0.1", port)  # silent
            r2, w2 = await asyncio.open_connection("127.0.0.1", port)  # trickles a line that never ends
            r3, w3 = await asyncio.open_connection("127.0.0.1", port)  # sends a sample every 0.2 s
            t0 = time.time() - 100

            async def trickle():
                for ch in b'{"machine": "M", "t": 1':
                    w2.write(bytes([ch]))
                    await asyncio.sleep(0.05)

            async def steady():
                for k in range(8):
                    w3.write(_line(_sample("M", t0 + k)))
                    await asyncio.sleep(0.2)

            task_t, task_s = asyncio.create_task(trickle()), asyncio.create_task(steady())
            closed1, closed2 = await asyncio.gather(_closed(r1), _closed(r2))
            await task_s
            task_t.cancel()
            alive = not w3.is_closing() and d.machines["M"].accepted == 8
            return closed1, closed2, alive, dict(d.rejected)
        finally:
            await d.shutdown()

    closed1, closed2, alive, rejected = asyncio.run(run())
    assert closed1 and closed2 and alive
    assert rejected == {"idle timeout": 1, "line timeout": 1}


def test_tcp_per_peer_cap_and_eviction_of_the_oldest_idle_connection(tmp_path):
    async def run(extra, limits):
        d = dm.Daemon(_tcp_config(tmp_path, extra, limits, idle=30))
        await d.start()
        port = d.sources[0].port
        try:
            conns = []
            for k in range(3):
                conns.append(await asyncio.open_connection("127.0.0.1", port))
                await asyncio.sleep(0.05)
            conns[0][1].write(_line(_sample("M", time.time() - 50)))  # the first is active: not the oldest idle
            await _until(lambda: d.machines["M"].accepted == 1)
            r4, w4 = await asyncio.open_connection("127.0.0.1", port)
            closed = [await _closed(r, 0.5) for r, _w in conns] + [await _closed(r4, 0.5)]
            if not closed[3]:
                w4.write(_line(_sample("M", time.time() - 40)))
                await _until(lambda: d.machines["M"].accepted == 2, what="the new connection's sample")
            return closed, dict(d.rejected)
        finally:
            await d.shutdown()

    closed, rejected = asyncio.run(run("max_connections_per_peer = 3", "max_connections = 10"))
    assert closed == [False, False, False, True] and rejected == {"too many connections": 1}
    closed, rejected = asyncio.run(run("max_connections_per_peer = 10", "max_connections = 3"))
    assert closed == [False, True, False, False] and rejected == {"evicted": 1}  # the 2nd idled longest


@pytest.mark.parametrize("line", [b"POST /api HTTP/1.1\r\n", b"GET / HTTP/1.0\n", b"OPTIONS * HTTP/1.1\r\n"])
def test_http_request_lines_are_recognised(line):
    assert HTTP_REQUEST_LINE.match(line.rstrip(b"\n"))


@given(st.binary(max_size=200))
@HYP
def test_json_lines_are_not_taken_for_http(data):
    line = json.dumps({"machine": data.decode("latin-1"), "t": 1.0}).encode()
    assert not HTTP_REQUEST_LINE.match(line)


def test_tcp_refuses_http_and_requires_the_hello_token_which_is_never_logged(tmp_path, monkeypatch, caplog):
    token = "plant-7f3a9c-secret"
    monkeypatch.setenv("SW_TEST_TOKEN", token)
    cfg = _tcp_config(tmp_path, 'token_env = "SW_TEST_TOKEN"', idle=5)
    assert cfg.tcp.token == token and token not in repr(cfg)
    t0 = time.time() - 100

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        port = d.sources[0].port
        try:
            out = []
            for first in (b"POST /x HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 90\r\n\r\n",
                          b"hello wrong-token\n", b"", f"hello {token}\n".encode()):
                r, w = await asyncio.open_connection("127.0.0.1", port)
                w.write(first + _line(_sample("M", t0 + len(out))))
                out.append(await _closed(r, 0.8))
                w.close()
            await _until(lambda: d.machines["M"].accepted == 1)
            return out, dict(d.rejected), d.machines["M"].accepted
        finally:
            await d.shutdown()

    with caplog.at_level(logging.DEBUG, logger="spiralwatch"):
        closed, rejected, accepted = asyncio.run(run())
    assert closed == [True, True, True, False] and accepted == 1
    assert rejected == {"http request": 1, "unauthorized": 2}
    assert token not in caplog.text and "wrong-token" not in caplog.text


def _self_signed(tmp_path, cn="127.0.0.1"):
    """A self-signed certificate and key (PEM) for 127.0.0.1."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import NameOID

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=2))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(cn))]), critical=False)
            .sign(key, hashes.SHA256()))
    cp, kp = tmp_path / "tls.crt", tmp_path / "tls.key"
    cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                     serialization.NoEncryption()))
    return cp, kp


def test_tcp_over_tls(tmp_path):
    cp, kp = _self_signed(tmp_path)
    cfg = _tcp_config(tmp_path, f'tls_cert = "{cp}"\ntls_key = "{kp}"')
    t0 = time.time() - 100

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        port = d.sources[0].port
        try:
            ctx = ssl.create_default_context(cafile=str(cp))
            r, w = await asyncio.open_connection("127.0.0.1", port, ssl=ctx)
            w.write(_line(_sample("M", t0)))
            await w.drain()
            await _until(lambda: d.machines["M"].accepted == 1, what="the sample over TLS")
            w.close()
            r2, w2 = await asyncio.open_connection("127.0.0.1", port)  # plain text to the TLS port
            w2.write(_line(_sample("M", t0 + 1)))
            plain_closed = await _closed(r2, 3.0)
            return plain_closed, d.machines["M"].accepted
        finally:
            await d.shutdown()

    plain_closed, accepted = asyncio.run(run())
    assert plain_closed and accepted == 1


# =========================================================================== checkpoints


@given(st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
                    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=3), c, max_size=4),
                    max_leaves=30))
@HYP
def test_chunked_json_is_byte_for_byte_json_dumps(obj):
    assert dcheckpoint.dumps_chunked(obj) == json.dumps(obj, separators=(",", ":"))
    big = {"a": [1.5, None, obj if not isinstance(obj, (list, dict)) else 0] * 1500, "b": [obj] * 3}
    assert dcheckpoint.dumps_chunked(big) == json.dumps(big, separators=(",", ":"))


def test_checkpoint_holds_a_machines_inputs_while_it_is_encoded_and_writes_only_changed_machines(tmp_path):
    cfg = dconfig.load_config(_write(tmp_path, f"""
[daemon]
checkpoint_dir = "state"
checkpoint_interval_s = 3600
[limits]
machine_rate = 0
[[machine]]
name = "A"
probes = ["X"]
tracker_class = "{FAKE}"
[[machine]]
name = "B"
probes = ["X"]
tracker_class = "{FAKE}"
[sources.tcp]
port = 0
[sinks.mcap]
dir = "rec"
"""))
    t0 = time.time() - 1000

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            for k in range(10):
                d.process(_sample("A", t0 + k, phase=10.0 * k), "test")
                d.process(_sample("B", t0 + k, phase=10.0 * k), "test")
            ck = asyncio.create_task(d.write_checkpoint_async())
            while d.machines["A"].deferred is None:  # the snapshot of A has begun
                await asyncio.sleep(0)
            d.process(_sample("A", t0 + 10, phase=100.0), "test")  # arrives while A is encoded
            held = len(d.machines["A"].deferred)
            assert d.machines["A"].accepted == 10
            await ck
            after = d.machines["A"].accepted
            file_b = dcheckpoint.machine_file(cfg.checkpoint_dir, "B")
            ino_b = file_b.stat().st_ino
            d.process(_sample("A", t0 + 11, phase=110.0), "test")
            await d.write_checkpoint_async()  # B is unchanged: not written again
            return held, after, ino_b == file_b.stat().st_ino, dict(d.ck_stats)
        finally:
            await d.shutdown()

    held, after, b_untouched, stats = asyncio.run(run())
    assert held == 1 and after == 11 and b_untouched and stats["machines_written"] == 1
    ck = dcheckpoint.read_checkpoint(cfg.checkpoint_dir)
    assert ck["clean"] and ck["machines"]["A"]["tracker"]["state"]["n"] == 12
    assert ck["machines"]["B"]["tracker"]["state"]["n"] == 10
    # the fleet resumes from the files
    d2 = dm.Daemon(cfg)
    d2._restore(ck)
    assert d2.machines["A"].tracker.tracker.n == 12 and d2.machines["A"].last_t == {"X": t0 + 11}


def _write(tmp_path, text):
    p = tmp_path / "ck.toml"
    p.write_text(text)
    return p
