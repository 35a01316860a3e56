"""The daemon as a plant runs it: a full resend after kill -9 (a subprocess daemon killed
with SIGKILL) and a secured OPC UA server (asyncua on loopback, Basic256Sha256
SignAndEncrypt, user name and password, client certificate), with the reconnection
back-off and the health while the server is down.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import pytest

from monitor.apps.daemon import checkpoint as dcheckpoint
from test_daemon import DaemonProcess, _base, _send, _spiral_lines, _toml, _wait


def _events(t0):
    return [json.dumps({"machine": "TG1", "t": t0 + dt, "event": kind, "text": kind})
            for dt, kind in ((1005.5, "brushes_in"), (2005.5, "load"), (2505.5, "brushes_out"))]


def _stream(t0):
    """Samples of a spiral (two probes) with events between them, in time order."""
    lines, _samples = _spiral_lines("TG1", ["DE X", "DE Y"], t0, 300, dt=10.0)
    out = []
    ev = _events(t0)
    for line in lines:
        while ev and json.loads(ev[0])["t"] < json.loads(line)["t"]:
            out.append(ev.pop(0))
        out.append(line)
    return out + ev


def _alarms(path):
    return [{k: a[k] for k in ("machine", "t", "kind", "state", "reason")}
            for a in map(json.loads, path.read_text().splitlines())]


def _tracker_state(state_dir):
    ck = dcheckpoint.read_checkpoint(state_dir)
    return json.dumps(ck["machines"]["TG1"]["tracker"]["state"], sort_keys=True)


def _run_all(d, stream):
    """Send ``stream`` and wait until every line has been accepted or rejected."""
    _send(d.tcp, stream, chunk=50)
    n = len(stream)

    def done():
        m = d.metrics()
        acc = sum(v for (k, _l), v in m.items() if k in ("spiralwatch_samples_accepted_total",
                                                         "spiralwatch_events_accepted_total"))
        rej = sum(v for (k, _l), v in m.items() if k == "spiralwatch_samples_rejected_total")
        return acc + rej >= n and (acc, rej)

    return _wait(done, 60.0, "the whole stream")


def test_a_full_resend_after_kill_9_gives_the_uninterrupted_state_and_alarms(tmp_path):
    t0 = time.time() - 3 * 86400
    stream = _stream(t0)
    text = _base(flush=0.3, ckpt=0.4, machine_extra="[machine.tracker]\nnoise_um = 0.2")
    # the uninterrupted run
    a = tmp_path / "a"
    a.mkdir()
    da = DaemonProcess(_toml(a, text), a / "state", a / "daemon.log")
    assert _run_all(da, stream) == (len(stream), 0)
    assert da.stop() == 0
    alarms_a = _alarms(a / "alarms.jsonl")
    assert [x["kind"] for x in alarms_a][:2] == ["suspected", "confirmed"]
    # killed with SIGKILL once everything was processed (what was not flushed is lost)
    b = tmp_path / "b"
    b.mkdir()
    cfg_b = _toml(b, text)
    db = DaemonProcess(cfg_b, b / "state", b / "daemon.log")
    _run_all(db, stream)
    db.kill()
    assert not dcheckpoint.read_checkpoint(b / "state")["clean"]
    # restarted, the sender resends everything from the beginning
    db2 = DaemonProcess(cfg_b, b / "state", b / "daemon2.log")
    acc, rej = _run_all(db2, stream)
    m = db2.metrics()
    reasons = {dict(lab)["reason"]: v for (k, lab), v in m.items() if k == "spiralwatch_samples_rejected_total"}
    assert set(reasons) <= {"already recorded", "duplicate"} and reasons.get("duplicate", 0) >= 1, reasons
    assert db2.stop() == 0
    assert _tracker_state(b / "state") == _tracker_state(a / "state")
    assert _alarms(b / "alarms.jsonl") == alarms_a  # each alarm once, as in the uninterrupted run


# =========================================================================== OPC UA with security


class _SecureServer:
    """An asyncua server on its own thread: Basic256Sha256 SignAndEncrypt only, a user
    name and password required, started on ``port`` when :meth:`start` is called."""

    def __init__(self, tmp_path, port, user, password):
        self.tmp_path = tmp_path
        self.port = port
        self.user, self.password = user, password
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.nodes = {}
        self.idx = 2
        self.t_initial = float(int(time.time()) - 7200)

    def call(self, coro, timeout=30):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    async def _start(self):
        from asyncua import Server, ua
        from asyncua.crypto.cert_gen import setup_self_signed_certificate
        from asyncua.crypto.permission_rules import User, UserRole
        from asyncua.server.user_managers import UserManager
        from cryptography.x509.oid import ExtendedKeyUsageOID

        outer = self

        class Users(UserManager):
            def get_user(self, iserver, username=None, password=None, certificate=None):
                if username == outer.user and password == outer.password:
                    return User(role=UserRole.User)
                return None

        key, cert = self.tmp_path / "server.pem", self.tmp_path / "server.der"
        await setup_self_signed_certificate(key, cert, "urn:spiralwatch:test-server", "127.0.0.1",
                                            [ExtendedKeyUsageOID.SERVER_AUTH], {})
        srv = self.server = Server(user_manager=Users())
        await srv.init()
        srv.set_endpoint(f"opc.tcp://127.0.0.1:{self.port}/sw/")
        srv.set_server_name("spiralwatch test")
        await srv.set_application_uri("urn:spiralwatch:test-server")
        srv.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        srv.set_security_IDs(["Username"])
        await srv.load_certificate(str(cert))
        await srv.load_private_key(str(key))
        self.idx = await srv.register_namespace("urn:spiralwatch:test")
        obj = await srv.nodes.objects.add_object(self.idx, "TG1")
        from datetime import datetime, timezone

        ts = datetime.fromtimestamp(self.t_initial, timezone.utc)
        for name, v in (("TG1.Speed", 3600.0), ("TG1.DE_X.Amplitude", 10.0), ("TG1.DE_X.Phase", 20.0)):
            node = self.nodes[name] = await obj.add_variable(ua.NodeId(name, self.idx), name, 0.0)
            await node.write_value(ua.DataValue(ua.Variant(v, ua.VariantType.Double), SourceTimestamp=ts))
        await srv.start()

    def start(self):
        self.call(self._start())

    def write(self, values, t):
        from datetime import datetime, timezone

        from asyncua import ua

        async def go():
            ts = datetime.fromtimestamp(t, timezone.utc)
            for name, v in values.items():
                await self.nodes[name].write_value(ua.DataValue(ua.Variant(float(v), ua.VariantType.Double),
                                                                SourceTimestamp=ts))

        self.call(go())

    def close(self):
        async def stop():
            if getattr(self, "server", None) is not None:
                await self.server.stop()

        try:
            self.call(stop())
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(10)


def _client_cert(tmp_path):
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key, cert = tmp_path / "daemon.pem", tmp_path / "daemon.der"
    asyncio.run(setup_self_signed_certificate(key, cert, "urn:spiralwatch:daemon", "127.0.0.1",
                                              [ExtendedKeyUsageOID.CLIENT_AUTH], {}))
    return cert, key


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_opcua_source_with_basic256sha256_sign_and_encrypt_user_and_certificate(tmp_path):
    pytest.importorskip("asyncua")
    cert, key = _client_cert(tmp_path)
    (tmp_path / "opcua.password").write_text("pa55-word\n")
    port = _free_port()
    server = _SecureServer(tmp_path, port, "spiralwatch", "pa55-word")
    try:
        text = _base().replace("[sources.tcp]\nport = 0\n", f"""
[[sources.opcua]]
url = "opc.tcp://127.0.0.1:{port}/sw/"
publishing_interval_ms = 20
reconnect_s = 0.2
reconnect_max_s = 0.5
security_policy = "Basic256Sha256"
security_mode = "SignAndEncrypt"
certificate = "{cert}"
private_key = "{key}"
username = "spiralwatch"
password_file = "opcua.password"
[[sources.opcua.probe]]
machine = "TG1"
probe = "DE X"
amplitude = "ns=2;s=TG1.DE_X.Amplitude"
phase = "ns=2;s=TG1.DE_X.Phase"
speed = "ns=2;s=TG1.Speed"
""")
        d = DaemonProcess(_toml(tmp_path, text), tmp_path / "state", tmp_path / "daemon.log")
        # the server is not up yet: the source is down, the daemon degraded, and it retries
        _wait(lambda: d.value("spiralwatch_source_restarts_total", source="opcua[0]") >= 2, 20, "retries")
        status, health = d.health()
        assert status == 200 and health["status"] == "degraded" and not health["sources"]["opcua[0]"]["connected"]
        assert d.value("spiralwatch_source_errors_total", source="opcua[0]") >= 2
        server.start()
        _wait(lambda: d.value("spiralwatch_source_connected", source="opcua[0]") == 1, 30, "the secure session")
        assert d.health()[1]["status"] == "ok"
        _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == 1, 20, "the initial values")
        t0 = float(int(time.time()) - 3600)
        for k in range(5):
            server.write({"TG1.DE_X.Amplitude": 20.0 + k, "TG1.DE_X.Phase": 10.0 * k}, t0 + k)
            time.sleep(0.02)
        _wait(lambda: d.value("spiralwatch_samples_accepted_total", machine="TG1") == 6, 20, "secured samples")
        assert d.stop() == 0
        assert "pa55-word" not in (tmp_path / "daemon.log").read_text()
    finally:
        server.close()
