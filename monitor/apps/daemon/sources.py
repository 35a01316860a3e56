"""Inputs of the live daemon: TCP JSON lines, an OPC UA subscription, tailed files.

Every source turns what it reads into plain dicts shaped like a TCP line (docs/daemon.md)::

    {"machine": "TG1", "t": 1765540000.0, "probe": "DE X", "amplitude_um_pp": 41.2,
     "phase_lag_deg": 118.0, "speed_rpm": 3600.0, "quality": "good"}
    {"machine": "TG1", "t": "2026-12-12T10:00:00Z", "event": "brushes_in", "text": "..."}

and hands them to the daemon in batches (:meth:`monitor.apps.daemon.core.Daemon.submit`); all the
validation happens there, in one place. A source only counts what it alone can see
("invalid json", "line too long", "flood" per connection, "unpaired" OPC UA halves,
"malformed row" of a CSV, "malformed message" of an MCAP file).

A source has ``name``, ``key`` (its checkpoint key), ``connected``, ``start()``,
``stop()``, ``status()``, ``address()``, ``checkpoint()`` and ``restore(state)``.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import math
import os
import struct
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from monitor.apps.daemon.errors import DaemonConfigError
from monitor.apps.daemon.ratelimit import TokenBucket

log = logging.getLogger("spiralwatch.daemon")

__all__ = ["TcpSource", "OpcuaSource", "CsvTail", "McapTail", "build_sources"]


def build_sources(daemon) -> list:
    cfg = daemon.config
    out = []
    if cfg.tcp is not None:
        out.append(TcpSource(daemon, cfg.tcp))
    for i, o in enumerate(cfg.opcua):
        out.append(OpcuaSource(daemon, o, i))
    for t in cfg.tail:
        out.append(McapTail(daemon, t) if t.format == "mcap" else CsvTail(daemon, t))
    return out


class _Source:
    name = "source"
    key = "source"
    connected = False

    def status(self) -> dict:
        return {"connected": self.connected}

    def address(self):
        return None

    def checkpoint(self):
        return None

    def restore(self, state) -> None:
        pass


# =========================================================================== TCP


class TcpSource(_Source):
    """Newline-delimited JSON over TCP (one object per line, UTF-8, at most
    ``limits.max_line_bytes`` bytes). The protocol is one-way: nothing is sent back.

    Per connection a token bucket (``limits.connection_rate`` lines/s, burst
    ``connection_burst``) rejects excess lines as "flood" without parsing them; the
    connection stays open. Connections beyond ``limits.max_connections`` are closed at
    once ("too many connections"). Reading pauses while the ingest queue is full, so a
    fast sender is slowed by TCP flow control instead of losing data.
    """

    name = "tcp"
    key = "tcp"
    READ = 1 << 16

    def __init__(self, daemon, cfg):
        self.daemon = daemon
        self.cfg = cfg
        self.server = None
        self.port = cfg.port
        self.conns: set = set()
        self.total_connections = 0
        self.lines = 0

    async def start(self) -> None:
        try:
            self.server = await asyncio.start_server(self._handle, self.cfg.host, self.cfg.port, limit=self.READ)
        except OSError as err:
            why = os.strerror(err.errno) if err.errno else str(err)
            raise DaemonConfigError(f"[sources.tcp]: cannot listen on {self.cfg.host}:{self.cfg.port}: {why}") from err
        self.port = self.server.sockets[0].getsockname()[1]
        self.connected = True

    def address(self):
        return {"host": self.cfg.host, "port": self.port}

    def status(self) -> dict:
        return {"listening": f"{self.cfg.host}:{self.port}", "connections": len(self.conns),
                "connections_total": self.total_connections, "lines": self.lines}

    async def stop(self) -> None:
        if self.server is not None:
            self.server.close()
        for w in list(self.conns):
            w.close()
        if self.server is not None:
            try:
                await asyncio.wait_for(self.server.wait_closed(), 2.0)
            except (asyncio.TimeoutError, Exception):  # noqa: BLE001 - shutting down anyway
                pass
        self.connected = False

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        d = self.daemon
        lim = d.limits
        peer = writer.get_extra_info("peername")
        origin = f"tcp {peer[0]}:{peer[1]}" if isinstance(peer, tuple) else "tcp"
        if len(self.conns) >= lim.max_connections:
            d.reject("too many connections", origin, f"limit {lim.max_connections}")
            writer.close()
            return
        self.conns.add(writer)
        self.total_connections += 1
        bucket = TokenBucket(lim.connection_rate, lim.connection_burst, time.monotonic())
        maxlen = lim.max_line_bytes
        buf = b""
        discarding = False  # inside a line that was too long
        loads = json.loads
        try:
            while True:
                try:
                    data = await reader.read(self.READ)
                except (ConnectionError, OSError):
                    break
                if not data:
                    break
                if discarding:
                    nl = data.find(b"\n")
                    if nl < 0:
                        continue
                    data = data[nl + 1:]
                    discarding = False
                buf += data
                *lines, buf = buf.split(b"\n")
                if len(buf) > maxlen:
                    d.reject("line too long", origin, f"more than {maxlen} bytes without a newline")
                    buf = b""
                    discarding = True
                now = time.monotonic()
                items = []
                for line in lines:
                    if not line or line.isspace():
                        continue
                    self.lines += 1
                    if len(line) > maxlen:
                        d.reject("line too long", origin, f"{len(line)} bytes > {maxlen}")
                        continue
                    if not bucket.take(now):
                        d.reject("flood", origin, f"connection above {lim.connection_rate:g} lines/s")
                        continue
                    try:
                        items.append(loads(line))
                    except (ValueError, RecursionError) as err:
                        d.reject("invalid json", origin, f"{str(err)[:80]}: {line[:60]!r}")
                if items:
                    await d.submit(items, origin)
            if buf.strip() and not discarding:  # last line without a newline
                try:
                    await d.submit([loads(buf)], origin)
                except (ValueError, RecursionError) as err:
                    d.reject("invalid json", origin, f"{str(err)[:80]}: {buf[:60]!r}")
        except asyncio.CancelledError:
            raise
        finally:
            self.conns.discard(writer)
            try:
                writer.close()
            except Exception:  # noqa: BLE001
                pass


# =========================================================================== OPC UA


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


class OpcuaSource(_Source):
    """An OPC UA client subscribed to the amplitude, phase and speed nodes of the probes
    (``[[sources.opcua]]``), reconnecting every ``reconnect_s`` when the server is down.
    Updates are paired into samples by :class:`_Pairer` (the pairing rule)."""

    def __init__(self, daemon, cfg, index=0):
        self.daemon = daemon
        self.cfg = cfg
        self.name = f"opcua[{index}]"
        self.key = f"opcua:{cfg.url}"
        self.task = None
        self.client = None
        self.notifications = 0
        self.samples = 0
        self.last_error = None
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
        return {"url": self.cfg.url, "connected": self.connected, "connects": self.connects,
                "notifications": self.notifications, "samples": self.samples, "last_error": self.last_error}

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
        self.task = asyncio.create_task(self._run(), name=self.name)

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            try:
                await self.task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass
        self.connected = False

    # -- notifications (asyncua calls datachange_notification on the loop)

    def datachange_notification(self, node, val, data) -> None:
        self.notifications += 1
        nid = node.nodeid.to_string()
        routes = self.routes.get(nid)
        if not routes:
            return
        dv = getattr(getattr(data, "monitored_item", None), "Value", None)
        ts = _epoch(getattr(dv, "SourceTimestamp", None)) or _epoch(getattr(dv, "ServerTimestamp", None)) or time.time()
        q = _status_quality(getattr(dv, "StatusCode", None))
        now = time.monotonic()
        if val is None:  # a Bad status usually comes without a value: nothing to pair
            self.daemon.reject("bad status", self.origin, f"node {nid}: no value (status "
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
            self.daemon.submit_nowait(out, self.origin)

    def status_change_notification(self, status) -> None:
        log.warning("%s: subscription status %s", self.name, status)

    def event_notification(self, event) -> None:
        pass

    def _expire(self, now) -> None:
        for pr in self.pairers.values():
            for t, role in pr.expire(now):
                self.daemon.reject("unpaired", self.origin, f"{pr.machine}/{pr.probe}: {role} at t={t!r} s "
                                   "without its partner")

    async def _run(self) -> None:
        from asyncua import Client

        cfg = self.cfg
        while True:
            try:
                client = Client(cfg.url, timeout=cfg.timeout_s)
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
            except asyncio.CancelledError:
                self.connected = False
                raise
            except Exception as err:  # noqa: BLE001 - any failure: log, wait, reconnect
                self.connected = False
                msg = f"{type(err).__name__}: {err}"
                if msg != self.last_error:
                    log.warning("%s: %s; reconnecting every %g s", self.name, msg, cfg.reconnect_s)
                self.last_error = msg
            finally:
                self.connected = False
                self.client = None
            await asyncio.sleep(cfg.reconnect_s)


# =========================================================================== file tails


class _Tail(_Source):
    """Poll a growing file every ``poll_interval_s``; follow replacement (new inode) and
    truncation (size below the offset) by starting again from the beginning."""

    def __init__(self, daemon, cfg):
        self.daemon = daemon
        self.cfg = cfg
        self.path = Path(cfg.path)
        self.key = f"tail:{self.path}"
        self.name = f"tail {self.path.name}"
        self.origin = f"tail {self.path}"
        self.task = None
        self.inode = None
        self.offset = 0  # next byte to read
        self.acked = 0  # offset whose inputs have been processed (checkpointed)
        self.samples = 0
        self.restarts = 0
        self._restored = None

    def status(self) -> dict:
        return {"path": str(self.path), "open": self.connected, "offset": self.offset, "samples": self.samples,
                "restarts": self.restarts}

    def address(self):
        return str(self.path)

    def checkpoint(self):
        if self.inode is None:
            return None
        return {"inode": self.inode, "offset": self.acked, **self._extra_state()}

    def _extra_state(self) -> dict:
        return {}

    def restore(self, state) -> None:
        self._restored = dict(state)

    async def start(self) -> None:
        self.task = asyncio.create_task(self._run(), name=self.name)

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            try:
                await self.task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass

    def _reset(self, inode) -> None:
        self.inode = inode
        self.offset = 0
        self.acked = 0
        self._reset_format()

    def _reset_format(self) -> None:
        pass

    async def _run(self) -> None:
        first = True
        while True:
            try:
                st = os.stat(self.path)
            except FileNotFoundError:
                self.connected = False
                await asyncio.sleep(self.cfg.poll_interval_s)
                continue
            except OSError as err:
                log.warning("%s: %s", self.name, err)
                await asyncio.sleep(self.cfg.poll_interval_s)
                continue
            self.connected = True
            if self.inode != st.st_ino or st.st_size < self.offset:
                if self.inode is not None:
                    self.restarts += 1
                    log.info("%s: file replaced or truncated; reading it from the start", self.name)
                self._reset(st.st_ino)
                r = self._restored
                self._restored = None
                if first and r is not None and r.get("inode") == st.st_ino and st.st_size >= r.get("offset", 0):
                    self._resume(r)
                elif first and self.cfg.start == "end" and r is None:
                    self._skip_to_end(st.st_size)
            first = False
            if st.st_size > self.offset:
                try:
                    items, new_offset = self._read(st.st_size)
                except OSError as err:
                    log.warning("%s: %s", self.name, err)
                    items, new_offset = [], self.offset
                if new_offset != self.offset or items:
                    self.offset = new_offset
                    if items:
                        self.samples += len(items)
                        await self.daemon.submit(items, self.origin, ack=lambda off=new_offset: self._ack(off))
                    else:
                        self.acked = new_offset
                    if new_offset < st.st_size:
                        await asyncio.sleep(0)  # more to read: do not wait a poll interval
                        continue
            await asyncio.sleep(self.cfg.poll_interval_s)

    def _ack(self, off) -> None:
        self.acked = max(self.acked, off)

    def _resume(self, r) -> None:
        self.offset = self.acked = int(r.get("offset", 0))

    def _skip_to_end(self, size) -> None:
        self.offset = self.acked = size


class CsvTail(_Tail):
    """Tail a CSV file in the long layout (docs/data-contract.md): the header is read
    once, then every complete new line (ending in a newline) is parsed with
    :func:`monitor.io.csvfile.read_csv`, so units, synonyms and time formats are those of
    ``spiralwatch convert``. A partial last line waits for the next poll."""

    def __init__(self, daemon, cfg):
        super().__init__(daemon, cfg)
        self.header: bytes | None = None
        self.tmpdir = None

    def _reset_format(self) -> None:
        self.header = None

    def _extra_state(self) -> dict:
        return {"header": None if self.header is None else self.header.decode("utf-8", "replace")}

    def _resume(self, r) -> None:
        super()._resume(r)
        self.header = r.get("header").encode() if r.get("header") else None
        if self.header is None:
            self.offset = self.acked = 0

    def _skip_to_end(self, size) -> None:
        with open(self.path, "rb") as f:
            data = f.read(min(size, 1 << 16))
        self._take_header(data)
        if self.header is not None:
            self.offset = self.acked = size

    def _take_header(self, data: bytes) -> int:
        """Find the header line in ``data`` (from offset 0); returns bytes consumed."""
        pos = 0
        while True:
            nl = data.find(b"\n", pos)
            if nl < 0:
                return 0
            line = data[pos:nl + 1]
            s = line.strip()
            if s and not s.startswith(b"#"):
                self.header = line if line.endswith(b"\n") else line + b"\n"
                return nl + 1
            pos = nl + 1

    def _read(self, size):
        from monitor.io.csvfile import read_csv
        from monitor.io.records import DataError

        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read(min(size - self.offset, self.cfg.max_read_bytes))
        base = self.offset
        if self.header is None:
            used = self._take_header(data)
            if self.header is None:
                return [], base
            data = data[used:]
            base += used
        end = data.rfind(b"\n")
        if end < 0:
            return [], base
        body = data[:end + 1]
        new_offset = base + end + 1
        if not body.strip():
            return [], new_offset
        mr = self.daemon.machines.get(self.cfg.machine)
        probes = mr.cfg.probes if mr is not None else None
        fd, tmp = tempfile.mkstemp(suffix=".csv", prefix="spiralwatch-tail-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.header)
                f.write(body)
            try:
                rec = read_csv(tmp, layout="long", probes=probes, speed_rpm=self.cfg.speed_rpm)
            except DataError as err:
                self.daemon.reject("malformed row", self.origin, f"{err}".replace(tmp, str(self.path))[:200],
                                   n=max(1, body.count(b"\n")))
                return [], new_offset
        finally:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        rep = rec.report
        for reason, n in rep.rejected.items():
            ex = ", ".join(rep.examples.get(reason, [])[:3])
            self.daemon.reject(reason, self.origin, f"{n} in lines after byte {base}: {ex}", n=n)
        df = rec.samples
        m = self.cfg.machine
        items = [{"machine": m, "t": t, "probe": p, "amplitude_um_pp": a, "phase_lag_deg": ph, "speed_rpm": sp,
                  "quality": q}
                 for t, p, a, ph, sp, q in zip(df["t_s"].tolist(), df["probe"].tolist(),
                                               df["amplitude_um_pp"].tolist(), df["phase_lag_deg"].tolist(),
                                               df["speed_rpm"].tolist(), df["quality"].tolist())]
        return items, new_offset


_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 1, 2, 3, 4, 5, 6, 0x0F


class McapTail(_Tail):
    """Tail a growing MCAP file written by another program.

    mcap has no tailing reader, and a chunked file shows its messages only when a chunk
    is closed. This tail keeps the offset of the last *complete top-level record* and,
    at every poll, parses the records from there: schemas and channels are remembered,
    messages (bare, or inside a complete chunk) decoded; an incomplete record at the end
    (a chunk still being written) is left for the next poll, read again from the same
    offset. The data-end record stops the tail (the file is finished). Topics read:
    ``/vibration/1x`` and ``/machine/events``; others are skipped.
    """

    def __init__(self, daemon, cfg):
        super().__init__(daemon, cfg)
        self.channels: dict[int, str] = {}
        self.finished = False
        self.skip_before = 0  # after a restart: records ending before this were processed

    def _reset_format(self) -> None:
        self.channels = {}
        self.finished = False

    def _resume(self, r) -> None:
        # channels are declared early in the file: read again from the start, but only
        # deliver messages of records that end after the checkpointed offset
        self.skip_before = int(r.get("offset", 0))

    def _skip_to_end(self, size) -> None:
        self.skip_before = size

    def _read(self, size):
        if self.finished:
            return [], self.offset
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk

        items = []
        m = self.cfg.machine
        with open(self.path, "rb") as f:
            pos = self.offset
            if pos == 0:
                magic = f.read(8)
                if len(magic) < 8:
                    return [], 0
                if magic != _MAGIC:
                    log.error("%s: not an MCAP file (no magic); not tailing it", self.name)
                    self.finished = True
                    return [], 0
                pos = 8
            f.seek(pos)
            budget = self.cfg.max_read_bytes
            while budget > 0:
                head = f.read(9)
                if len(head) < 9:
                    break
                op, ln = struct.unpack("<BQ", head)
                if op == 0 or 0x0F < op < 0x80:
                    log.error("%s: corrupt record (opcode 0x%02x) at byte %d; waiting for the file to be replaced",
                              self.name, op, pos)
                    self.finished = True
                    break
                if pos + 9 + ln > size:
                    break  # incomplete: read again from pos at the next poll
                body = f.read(ln)
                if len(body) < ln:
                    break
                end = pos + 9 + ln
                deliver = end > self.skip_before
                try:
                    if op == _OP_CHANNEL:
                        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                        self.channels[ch.id] = ch.topic
                    elif op == _OP_MESSAGE and deliver:
                        self._message(body, items, m)
                    elif op == _OP_CHUNK:
                        ch = Chunk.read(ReadDataStream(io.BytesIO(body)))
                        self._chunk(ch, items, m, deliver)
                    elif op in (_OP_DATA_END, _OP_FOOTER):
                        self.finished = True
                        pos = end
                        break
                except Exception as err:  # noqa: BLE001 - a bad record: count, skip it
                    self.daemon.reject("malformed message", self.origin, f"record at byte {pos}: {err}")
                pos = end
                budget -= 9 + ln
        return items, pos

    def _chunk(self, ch, items, m, deliver) -> None:
        data = ch.data
        if ch.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=ch.uncompressed_size)
        elif ch.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(data)
        elif ch.compression:
            raise ValueError(f"unknown chunk compression {ch.compression!r}")
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel

        p, n = 0, len(data)
        while p + 9 <= n:
            op, ln = struct.unpack_from("<BQ", data, p)
            body = data[p + 9:p + 9 + ln]
            p += 9 + ln
            if op == _OP_CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(bytes(body))))
                self.channels[c.id] = c.topic
            elif op == _OP_MESSAGE and deliver:
                self._message(body, items, m)

    def _message(self, body, items, m) -> None:
        cid, _seq, lt, _pt = struct.unpack_from("<HIQQ", body, 0)
        topic = self.channels.get(cid)
        if topic not in ("/vibration/1x", "/machine/events"):
            return
        try:
            d = json.loads(bytes(body[22:]))
        except ValueError:
            self.daemon.reject("malformed message", self.origin, f"{topic}: not JSON")
            return
        if not isinstance(d, dict):
            self.daemon.reject("malformed message", self.origin, f"{topic}: not an object")
            return
        t = d.get("t_s", lt / 1e9)
        if topic == "/vibration/1x":
            items.append({"machine": m, "t": t, "probe": d.get("probe"), "amplitude_um_pp": d.get("amplitude_um_pp"),
                          "phase_lag_deg": d.get("phase_lag_deg"), "speed_rpm": d.get("speed_rpm"),
                          "quality": d.get("quality", "good")})
        else:
            items.append({"machine": m, "t": t, "event": d.get("kind"), "value": d.get("value"),
                          "text": d.get("text", "")})
