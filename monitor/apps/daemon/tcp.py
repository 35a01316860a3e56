"""The TCP source of the daemon: newline-delimited JSON, hardened for a plant network.

One JSON object per line, UTF-8, at most ``limits.max_line_bytes`` bytes; the protocol
is one-way (nothing is sent back). Against lockout, injection and eavesdropping
(docs/daemon.md, "TCP"):

- a connection silent for ``idle_timeout_s``, or holding a partial line (no newline)
  for ``line_timeout_s``, is closed ("idle timeout", "line timeout");
- at most ``max_connections_per_peer`` connections per peer address ("too many
  connections"); when all ``limits.max_connections`` are taken, the connection idle the
  longest is closed ("evicted") to make room, so a sender that reconnects always gets in;
- a connection whose first line is an HTTP request line (what a web page can make a
  browser send) is closed ("http request");
- with a token (``token_file`` or ``token_env``), the first line must be
  ``hello <token>``, else the connection is closed ("unauthorized"); the token is never
  logged nor shown;
- with ``tls_cert`` and ``tls_key`` the listener speaks TLS (the ``ssl`` module);
- per connection a token bucket (``limits.connection_rate`` lines/s) rejects excess lines
  as "flood" without parsing them; reading pauses while the ingest queue is full, so a
  fast sender is slowed by TCP flow control instead of losing data.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import os
import re
import time

from monitor.apps.daemon.errors import DaemonConfigError
from monitor.apps.daemon.ratelimit import TokenBucket
from monitor.apps.daemon.sources import Source

__all__ = ["TcpSource", "HTTP_REQUEST_LINE", "server_ssl_context"]

#: the first line of an HTTP/1.x request ("POST /x HTTP/1.1")
HTTP_REQUEST_LINE = re.compile(rb"^\s*[A-Z]{3,10} +\S+ +HTTP/\d(\.\d)?\s*$")


def server_ssl_context(cert, key, where: str):
    """A server-side TLS context from PEM certificate and key files."""
    import ssl

    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as err:
        raise DaemonConfigError(f"{where}: cannot load tls_cert {str(cert)!r} / tls_key {str(key)!r}: {err}") from err
    return ctx


class _Conn:
    __slots__ = ("writer", "peer", "origin", "last_active", "partial_since", "opened", "waiting")

    def __init__(self, writer, peer, origin, now):
        self.writer = writer
        self.peer = peer
        self.origin = origin
        self.last_active = now
        self.partial_since = None
        self.opened = now
        self.waiting = False  # the daemon is not reading it (ingest queue full): no timeout runs

    def close(self) -> None:
        tr = self.writer.transport
        if tr is not None:
            tr.abort()


class TcpSource(Source):
    """The TCP JSON-lines listener (``[sources.tcp]``; module docstring for the rules)."""

    name = "tcp"
    key = "tcp"
    READ = 1 << 16

    def __init__(self, daemon, cfg):
        super().__init__(daemon)
        self.cfg = cfg
        self.server = None
        self.port = cfg.port
        self.conns: dict = {}  # writer -> _Conn
        self.total_connections = 0
        self.lines = 0
        self._sweeper = None

    async def start(self) -> None:
        ctx = None
        if self.cfg.tls_cert is not None:
            ctx = server_ssl_context(self.cfg.tls_cert, self.cfg.tls_key, "[sources.tcp]")
        try:
            self.server = await asyncio.start_server(
                self._handle, self.cfg.host, self.cfg.port, limit=self.READ, ssl=ctx,
                ssl_handshake_timeout=self.cfg.line_timeout_s if ctx is not None else None)
        except OSError as err:
            why = os.strerror(err.errno) if err.errno else str(err)
            raise DaemonConfigError(f"[sources.tcp]: cannot listen on {self.cfg.host}:{self.cfg.port}: {why}") from err
        self.port = self.server.sockets[0].getsockname()[1]
        self.connected = True
        self._sweeper = asyncio.create_task(self._sweep(), name="tcp sweeper")

    def address(self):
        return {"host": self.cfg.host, "port": self.port, "tls": self.cfg.tls_cert is not None,
                "auth": self.cfg.token is not None}

    def status(self) -> dict:
        return {**super().status(), "listening": f"{self.cfg.host}:{self.port}", "connections": len(self.conns),
                "connections_total": self.total_connections, "lines": self.lines}

    async def stop(self) -> None:
        if self._sweeper is not None:
            self._sweeper.cancel()
        if self.server is not None:
            self.server.close()
        for c in list(self.conns.values()):
            c.close()
        if self.server is not None:
            try:
                await asyncio.wait_for(self.server.wait_closed(), 2.0)
            except (asyncio.TimeoutError, Exception):  # noqa: BLE001 - shutting down anyway
                pass
        self.connected = False

    async def _sweep(self) -> None:
        """Close connections idle for idle_timeout_s or holding a partial line (or, with a
        token, no hello yet) for line_timeout_s."""
        cfg = self.cfg
        period = max(0.02, min(1.0, cfg.idle_timeout_s / 4, cfg.line_timeout_s / 4))
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            for c in list(self.conns.values()):
                if c.waiting:
                    continue
                if c.partial_since is not None and now - c.partial_since > cfg.line_timeout_s:
                    self.reject("line timeout", c.origin, f"a partial line for more than {cfg.line_timeout_s:g} s")
                    self._drop(c)
                elif now - c.last_active > cfg.idle_timeout_s:
                    self.reject("idle timeout", c.origin, f"nothing received for {cfg.idle_timeout_s:g} s")
                    self._drop(c)

    def _drop(self, c: _Conn) -> None:
        self.conns.pop(c.writer, None)
        c.close()

    def _admit(self, writer, peer, origin, now) -> _Conn | None:
        lim = self.daemon.limits
        host = peer[0] if isinstance(peer, tuple) else str(peer)
        same = sum(1 for c in self.conns.values() if c.peer == host)
        if same >= self.cfg.max_connections_per_peer:
            self.reject("too many connections", origin, f"{same} connections from {host} "
                        f"(max_connections_per_peer = {self.cfg.max_connections_per_peer})")
            return None
        if len(self.conns) >= lim.max_connections:
            oldest = min(self.conns.values(), key=lambda c: (c.waiting, c.last_active))
            self.reject("evicted", oldest.origin, f"idle {now - oldest.last_active:.1f} s, the longest of "
                        f"{len(self.conns)} connections (max_connections = {lim.max_connections})")
            self._drop(oldest)
        c = _Conn(writer, host, origin, now)
        if self.cfg.token is not None:
            c.partial_since = now  # the hello line is due within line_timeout_s
        self.conns[writer] = c
        self.total_connections += 1
        return c

    def _first_line(self, c: _Conn, line: bytes) -> bool:
        """Check the first line of a connection: True when the connection may go on."""
        if HTTP_REQUEST_LINE.match(line):
            self.reject("http request", c.origin, f"an HTTP request ({line[:40].decode('latin-1')!r}...)")
            return False
        token = self.cfg.token
        if token is not None:
            parts = line.strip().split(None, 1)
            ok = len(parts) == 2 and parts[0] == b"hello" and hmac.compare_digest(parts[1], token.encode())
            if not ok:
                self.reject("unauthorized", c.origin, "first line is not 'hello <token>' with the configured token")
                return False
        return True

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        d = self.daemon
        lim = d.limits
        peer = writer.get_extra_info("peername")
        origin = f"tcp {peer[0]}:{peer[1]}" if isinstance(peer, tuple) else "tcp"
        c = self._admit(writer, peer, origin, time.monotonic())
        if c is None:
            writer.transport.abort()
            return
        bucket = TokenBucket(lim.connection_rate, lim.connection_burst, time.monotonic())
        maxlen = lim.max_line_bytes
        buf = b""
        first = True
        discarding = False  # inside a line that was too long
        loads = json.loads
        try:
            while writer in self.conns:
                try:
                    data = await reader.read(self.READ)
                except (ConnectionError, OSError):
                    break
                if not data:
                    break
                now = time.monotonic()
                c.last_active = now
                if discarding:
                    nl = data.find(b"\n")
                    if nl < 0:
                        continue
                    data = data[nl + 1:]
                    discarding = False
                buf += data
                *lines, buf = buf.split(b"\n")
                if first and lines:
                    first = False
                    head = lines.pop(0)
                    if not self._first_line(c, head):
                        break
                    if head.startswith(b"hello ") or head.strip() == b"hello":
                        c.partial_since = None  # authenticated (or a harmless hello without a token)
                    else:
                        lines.insert(0, head)
                if len(buf) > maxlen:
                    self.reject("line too long", origin, f"more than {maxlen} bytes without a newline")
                    buf = b""
                    discarding = True
                if first:  # no complete first line yet
                    if c.partial_since is None:
                        c.partial_since = now
                    continue
                c.partial_since = now if buf else None
                items = []
                for line in lines:
                    if not line or line.isspace():
                        continue
                    self.lines += 1
                    if len(line) > maxlen:
                        self.reject("line too long", origin, f"{len(line)} bytes > {maxlen}")
                        continue
                    if not bucket.take(now):
                        self.reject("flood", origin, f"connection above {lim.connection_rate:g} lines/s")
                        continue
                    try:
                        items.append(loads(line))
                    except (ValueError, RecursionError) as err:
                        self.reject("invalid json", origin, f"{str(err)[:80]}: {line[:60]!r}")
                if items:
                    self.delivered(items)
                    c.waiting = True
                    try:
                        await d.submit(items, origin, source=self)
                    finally:
                        c.waiting = False
                    now = time.monotonic()  # the wait was the daemon's, not the sender's
                    c.last_active = now
                    if c.partial_since is not None:
                        c.partial_since = now
            if buf.strip() and not discarding and not first:  # last line without a newline
                try:
                    await d.submit([loads(buf)], origin, source=self)
                except (ValueError, RecursionError) as err:
                    self.reject("invalid json", origin, f"{str(err)[:80]}: {buf[:60]!r}")
        except asyncio.CancelledError:
            raise
        except Exception as err:  # noqa: BLE001 - one connection's failure is not the listener's
            self.failed(err, origin)
        finally:
            self.conns.pop(writer, None)
            try:
                writer.transport.abort()
            except Exception:  # noqa: BLE001
                pass
