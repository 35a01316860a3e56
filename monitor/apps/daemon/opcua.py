"""The OPC UA source of the daemon (asyncua): a subscription to the amplitude, phase and
speed nodes of the probes, paired into samples by source timestamp (:class:`_Pairer`).

Security (``[[sources.opcua]]``): ``security_policy`` (``None``, ``Basic256Sha256``,
``Aes128Sha256RsaOaep``, ``Aes256Sha256RsaPss``) and ``security_mode`` (``Sign`` or
``SignAndEncrypt``) with the client's ``certificate`` and ``private_key`` (PEM or DER;
the certificate's application URI is ``application_uri``) and optionally the
``server_certificate`` (else it is taken from the server's endpoint); ``username`` with
the password from ``password_file`` or ``password_env`` (never logged). A lost or
refused connection is retried with exponential back-off and jitter from
``reconnect_s`` up to ``reconnect_max_s``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from datetime import datetime, timezone

from monitor.apps.daemon.errors import DaemonConfigError
from monitor.apps.daemon.sources import Backoff, Source

log = logging.getLogger("spiralwatch.daemon")

__all__ = ["OpcuaSource"]



def _epoch(ts) -> float | None:
    if ts is None:
        return None
    if isinstance(ts, datetime):
        if ts.tzinfo is None:
            ts = ts.replace(tzinfo=timezone.utc)
        return ts.timestamp()
    return None


class _Pairer:
    """Pairs amplitude and phase updates of one probe into samples.

    Rule (docs/daemon.md): an amplitude and a phase update belong together when their
    *source* timestamps are equal, or differ by at most ``tolerance`` s (the closest
    one is taken); the sample time is the amplitude's source timestamp. The speed is
    the latest value of the probe's speed node (any timestamp; a sample waits until a
    speed is known). An update left unpaired for ``timeout`` s of wall-clock time, or
    overtaken by a newer pair, is dropped and counted "unpaired". Quality: good when
    every part has a Good status, "bad" when any is Bad, else "suspect".
    """

    def __init__(self, machine, probe, tolerance, timeout):
        self.machine = machine
        self.probe = probe
        self.tol = tolerance
        self.timeout = timeout
        self.pending: dict[float, dict] = {}  # source time -> {"amplitude": (v, q), "phase": (v, q), "recv": t}
        self.last_emitted = -math.inf

    def add(self, role, ts, value, quality, now, speed) -> list:
        key = ts
        if self.tol > 0:
            best = None
            for k, p in self.pending.items():
                if role not in p and abs(k - ts) <= self.tol and (best is None or abs(k - ts) < abs(best - ts)):
                    best = k
            if best is not None:
                key = best
        p = self.pending.get(key)
        if p is None:
            p = self.pending[key] = {"recv": now}
        p[role] = (value, quality, ts)
        return self.ready(speed)

    def ready(self, speed) -> list:
        """Complete pairs (with a speed) as sample dicts, in time order."""
        out = []
        if speed is None:
            return out
        for k in sorted(self.pending):
            p = self.pending[k]
            if "amplitude" in p and "phase" in p:
                del self.pending[k]
                (a, qa, ta), (ph, qp, _) = p["amplitude"], p["phase"]
                sv, qs = speed
                qs_all = (qa, qp, qs)
                q = "bad" if "bad" in qs_all else "suspect" if "suspect" in qs_all else "good"
                out.append({"machine": self.machine, "t": ta, "probe": self.probe, "amplitude_um_pp": a,
                            "phase_lag_deg": ph, "speed_rpm": sv, "quality": q})
                self.last_emitted = max(self.last_emitted, ta)
        return out

    def expire(self, now) -> list:
        """Halves that timed out or were overtaken: (time, role) list, removed."""
        gone = []
        for k in list(self.pending):
            p = self.pending[k]
            if now - p["recv"] > self.timeout or (k < self.last_emitted and not ("amplitude" in p and "phase" in p)):
                del self.pending[k]
                gone.append((k, "amplitude" if "amplitude" in p else "phase"))
        return gone


def _status_quality(status) -> str:
    try:
        if status is None or status.is_good():
            return "good"
        if status.is_bad():
            return "bad"
    except AttributeError:
        return "good"
    return "suspect"


class OpcuaSource(Source):
    """An OPC UA client subscribed to the amplitude, phase and speed nodes of the probes
    (``[[sources.opcua]]``), reconnecting every ``reconnect_s`` when the server is down.
    Updates are paired into samples by :class:`_Pairer` (the pairing rule)."""

    def __init__(self, daemon, cfg, index=0):
        super().__init__(daemon)
        self.cfg = cfg
        self.name = f"opcua[{index}]"
        self.key = f"opcua:{cfg.url}"
        self.client = None
        self.notifications = 0
        self.samples = 0
        self.connects = 0
        self.origin = f"opcua {cfg.url}"
        self.config_where = f"[[sources.opcua]] #{index + 1} ({cfg.url})"
        # node id -> list of (role, pairer or speed key)
        self.routes: dict[str, list] = {}
        self.pairers = {}
        self.speeds: dict[str, tuple] = {}  # speed key -> (value, quality)
        self.speed_users: dict[str, list] = {}
        for p in cfg.probes:
            pr = _Pairer(p.machine, p.probe, cfg.pair_tolerance_s, cfg.pair_timeout_s)
            self.pairers[(p.machine, p.probe)] = pr
            self.routes.setdefault(p.amplitude, []).append(("amplitude", pr))
            self.routes.setdefault(p.phase, []).append(("phase", pr))
            skey = p.speed if p.speed is not None else f"fixed:{p.speed_rpm!r}"
            pr.speed_key = skey
            if p.speed is not None:
                self.routes.setdefault(p.speed, []).append(("speed", skey))
            else:
                self.speeds[skey] = (float(p.speed_rpm), "good")
            self.speed_users.setdefault(skey, []).append(pr)

    def status(self) -> dict:
        return {**super().status(), "url": self.cfg.url, "security": f"{self.cfg.security_policy} "
                f"{self.cfg.security_mode}", "connects": self.connects, "notifications": self.notifications,
                "samples": self.samples}

    def address(self):
        return self.cfg.url

    async def start(self) -> None:
        from asyncua import ua  # fails here, clearly, when asyncua is not installed

        norm = {}
        for nid, routes in self.routes.items():  # the server reports node ids in canonical form
            try:
                key = ua.NodeId.from_string(nid).to_string()
            except Exception as err:  # noqa: BLE001
                raise DaemonConfigError(f"{self.config_where}: node id {nid!r} is not valid ({err})") from None
            norm.setdefault(key, []).extend(routes)
        self.routes = norm
        await super().start()

    # -- notifications (asyncua calls datachange_notification on the loop)

    def datachange_notification(self, node, val, data) -> None:
        self.notifications += 1
        try:
            self._notification(node, val, data)
        except Exception as err:  # noqa: BLE001 - one bad notification is a reject, not the end of the source
            self.reject("malformed message", self.origin, f"{type(err).__name__}: {err}"[:200])

    def _notification(self, node, val, data) -> None:
        nid = node.nodeid.to_string()
        routes = self.routes.get(nid)
        if not routes:
            return
        dv = getattr(getattr(data, "monitored_item", None), "Value", None)
        ts = _epoch(getattr(dv, "SourceTimestamp", None)) or _epoch(getattr(dv, "ServerTimestamp", None)) or time.time()
        q = _status_quality(getattr(dv, "StatusCode", None))
        now = time.monotonic()
        if val is None:  # a Bad status usually comes without a value: nothing to pair
            self.reject("bad status", self.origin, f"node {nid}: no value (status "
                        f"{getattr(getattr(dv, 'StatusCode', None), 'name', '?')}) at t={ts!r} s")
            return
        out = []
        for role, target in routes:
            if role == "speed":
                self.speeds[target] = (val, q)
                for pr in self.speed_users.get(target, ()):
                    out.extend(pr.ready(self.speeds[target]))
            else:
                out.extend(target.add(role, ts, val, q, now, self.speeds.get(target.speed_key)))
        self._expire(now)
        if out:
            self.samples += len(out)
            self.delivered(out)
            self.daemon.submit_nowait(out, self.origin, source=self)

    def status_change_notification(self, status) -> None:
        log.warning("%s: subscription status %s", self.name, status)

    def event_notification(self, event) -> None:
        pass

    def _expire(self, now) -> None:
        for pr in self.pairers.values():
            for t, role in pr.expire(now):
                self.reject("unpaired", self.origin, f"{pr.machine}/{pr.probe}: {role} at t={t!r} s "
                                   "without its partner")

    def make_backoff(self) -> Backoff:
        return Backoff(self.cfg.reconnect_s, self.cfg.reconnect_max_s)

    async def _client(self):
        """An asyncua Client with the configured security and user."""
        from asyncua import Client, ua
        from asyncua.crypto import security_policies

        cfg = self.cfg
        client = Client(cfg.url, timeout=cfg.timeout_s)
        client.application_uri = cfg.application_uri
        if cfg.security_policy != "None":
            policy = getattr(security_policies, f"SecurityPolicy{cfg.security_policy}")
            await client.set_security(policy, certificate=str(cfg.certificate), private_key=str(cfg.private_key),
                                      server_certificate=None if cfg.server_certificate is None
                                      else str(cfg.server_certificate),
                                      mode=getattr(ua.MessageSecurityMode, cfg.security_mode))
        if cfg.username is not None:
            client.set_user(cfg.username)
            client.set_password(cfg.password or "")
        return client

    async def body(self) -> None:
        cfg = self.cfg
        client = await self._client()
        try:
            async with client:
                self.client = client
                sub = await client.create_subscription(cfg.publishing_interval_ms, self)
                nodes = [client.get_node(nid) for nid in self.routes]
                res = await sub.subscribe_data_change(nodes, queuesize=cfg.queue_size, sampling_interval=0.0)
                for nid, r in zip(self.routes, res if isinstance(res, list) else [res]):
                    if not isinstance(r, int):
                        log.error("%s: cannot subscribe to %s: %s", self.name, nid, r)
                self.connected = True
                self.connects += 1
                self.last_error = None
                log.info("%s: subscribed to %d nodes", self.name, len(nodes))
                while True:
                    await asyncio.sleep(1.0)
                    self._expire(time.monotonic())
                    # a read of the server state both proves the link and notices its loss
                    await asyncio.wait_for(client.nodes.server_state.read_value(), cfg.timeout_s)
        finally:
            self.connected = False
            self.client = None
