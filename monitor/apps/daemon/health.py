"""Health and Prometheus metrics of the live daemon over HTTP (localhost).

Two pieces, both free of the daemon's internals so they are tested alone:

:class:`Metrics`
    A tiny registry of counters, gauges and one sliding-window summary, rendered in the
    Prometheus text exposition format 0.0.4 (``# HELP``, ``# TYPE``, one sample per
    line, label values escaped). Updated from the daemon's event loop only, so it needs
    no lock.

:class:`HttpServer`
    An asyncio HTTP/1.0 server on the daemon's loop with two routes: ``GET /healthz``
    (JSON; 200 when healthy, 503 when not) and ``GET /metrics`` (text/plain; version
    0.0.4). Anything else is 404 (405 for methods other than GET/HEAD). Requests larger
    than 8 KiB or slower than 5 s are dropped. Serving from the daemon's own loop means a
    scrape always sees a consistent snapshot, and a stalled loop shows as a failed scrape.

The metric names are listed in docs/daemon.md.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import time
from collections import deque

__all__ = ["Metrics", "HttpServer", "rss_bytes"]

CONTENT_TYPE_METRICS = "text/plain; version=0.0.4; charset=utf-8"


def _escape(v: str) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _fmt(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def rss_bytes() -> tuple[int | None, int | None]:
    """(current, peak) resident set size of this process in bytes (Linux /proc), or None."""
    try:
        with open(f"/proc/{os.getpid()}/status") as f:
            text = f.read()
    except OSError:
        return None, None
    cur = peak = None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            cur = int(line.split()[1]) * 1024
        elif line.startswith("VmHWM:"):
            peak = int(line.split()[1]) * 1024
    return cur, peak


class _Family:
    def __init__(self, kind: str, name: str, help: str, labels: tuple):
        self.kind = kind
        self.name = name
        self.help = help
        self.labels = tuple(labels)
        self.values: dict[tuple, float] = {}

    def _key(self, labels) -> tuple:
        if isinstance(labels, str):
            labels = (labels,)
        labels = tuple(labels)
        if len(labels) != len(self.labels):
            raise ValueError(f"metric {self.name}: {len(labels)} label values for labels {self.labels}")
        return labels

    def lines(self):
        yield f"# HELP {self.name} {self.help}"
        yield f"# TYPE {self.name} {self.kind}"
        for key, v in sorted(self.values.items()):
            if self.labels:
                lab = ",".join(f'{n}="{_escape(x)}"' for n, x in zip(self.labels, key))
                yield f"{self.name}{{{lab}}} {_fmt(v)}"
            else:
                yield f"{self.name} {_fmt(v)}"


class Counter(_Family):
    """Monotonic count (``*_total``)."""

    def __init__(self, name, help, labels=()):
        super().__init__("counter", name, help, labels)

    def inc(self, labels=(), n: float = 1.0) -> None:
        k = self._key(labels)
        self.values[k] = self.values.get(k, 0.0) + n

    def get(self, labels=()) -> float:
        return self.values.get(self._key(labels), 0.0)

    def total(self) -> float:
        return float(sum(self.values.values()))


class Gauge(_Family):
    """A value that goes up and down."""

    def __init__(self, name, help, labels=()):
        super().__init__("gauge", name, help, labels)

    def set(self, labels=(), v: float = 0.0) -> None:
        self.values[self._key(labels)] = float(v)

    def get(self, labels=()) -> float | None:
        return self.values.get(self._key(labels))


class WindowSummary:
    """Quantiles of the last ``window`` observations (a Prometheus summary)."""

    QUANTILES = (0.5, 0.9, 0.95, 0.99)

    def __init__(self, name, help, window: int = 10000):
        self.kind = "summary"
        self.name = name
        self.help = help
        self.obs: deque = deque(maxlen=int(window))
        self.count = 0
        self.sum = 0.0

    def observe(self, v: float) -> None:
        self.obs.append(v)
        self.count += 1
        self.sum += v

    def quantile(self, q: float) -> float:
        if not self.obs:
            return math.nan
        s = sorted(self.obs)
        i = min(len(s) - 1, max(0, int(math.ceil(q * len(s))) - 1))
        return s[i]

    def lines(self):
        yield f"# HELP {self.name} {self.help}"
        yield f"# TYPE {self.name} summary"
        s = sorted(self.obs)
        for q in self.QUANTILES:
            v = math.nan if not s else s[min(len(s) - 1, max(0, int(math.ceil(q * len(s))) - 1))]
            yield f'{self.name}{{quantile="{q}"}} {_fmt(v)}'
        yield f"{self.name}_sum {_fmt(self.sum)}"
        yield f"{self.name}_count {_fmt(self.count)}"


class Metrics:
    """Registry: ``counter``/``gauge``/``summary`` create (once) and return a family;
    :meth:`render` is the Prometheus text. ``collectors`` are called before rendering
    (to refresh gauges such as queue depth or RSS)."""

    def __init__(self):
        self.families: dict[str, object] = {}
        self.collectors: list = []

    def _get(self, cls, name, help, *args):
        fam = self.families.get(name)
        if fam is None:
            fam = self.families[name] = cls(name, help, *args)
        elif not isinstance(fam, cls):
            raise ValueError(f"metric {name} already registered as {fam.kind}")
        return fam

    def counter(self, name, help, labels=()) -> Counter:
        return self._get(Counter, name, help, labels)

    def gauge(self, name, help, labels=()) -> Gauge:
        return self._get(Gauge, name, help, labels)

    def summary(self, name, help, window=10000) -> WindowSummary:
        return self._get(WindowSummary, name, help, window)

    def render(self) -> str:
        for c in self.collectors:
            c()
        out = []
        for fam in self.families.values():
            out.extend(fam.lines())
        return "\n".join(out) + "\n"


def parse_metrics(text: str) -> dict:
    """``{(name, frozenset(labels.items())): value}`` from Prometheus text (for tests and
    the benchmark; handles the subset :class:`Metrics` writes)."""
    out = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        head, _, val = line.rpartition(" ")
        labels = {}
        if "{" in head:
            name, _, rest = head.partition("{")
            rest = rest[:-1]
            i = 0
            while i < len(rest):
                eq = rest.index("=", i)
                key = rest[i:eq]
                j = eq + 2
                buf = []
                while rest[j] != '"':
                    if rest[j] == "\\":
                        nxt = rest[j + 1]
                        buf.append({"n": "\n", "\\": "\\", '"': '"'}.get(nxt, nxt))
                        j += 2
                    else:
                        buf.append(rest[j])
                        j += 1
                labels[key] = "".join(buf)
                i = j + 2 if j + 1 < len(rest) and rest[j + 1] == "," else j + 1
        else:
            name = head
        out[(name, frozenset(labels.items()))] = float(val.replace("+Inf", "inf").replace("-Inf", "-inf"))
    return out


def metric_value(parsed: dict, name: str, **labels) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels`` (0 when none)."""
    want = set(labels.items())
    return float(sum(v for (n, lab), v in parsed.items() if n == name and want <= set(lab)))


class HttpServer:
    """``GET /healthz`` and ``GET /metrics`` on ``host:port`` (port 0: ephemeral; the
    bound port is :attr:`port` after :meth:`start`).

    ``health()`` returns ``(ok: bool, details: dict)``; ``metrics()`` the text body.
    """

    MAX_REQUEST = 8192
    TIMEOUT_S = 5.0

    def __init__(self, host: str, port: int, health, metrics):
        self.host = host
        self.port = int(port)
        self._health = health
        self._metrics = metrics
        self._server: asyncio.AbstractServer | None = None
        self.requests = 0

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(self._handle, self.host, self.port, limit=self.MAX_REQUEST)
        except OSError as err:
            why = os.strerror(err.errno) if err.errno else str(err)
            raise OSError(err.errno, f"cannot listen on {self.host}:{self.port}: {why}") from err
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            try:
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            except (asyncio.TimeoutError, Exception):  # noqa: BLE001 - shutting down anyway
                pass

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.TIMEOUT_S)
        except (asyncio.TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError,
                ValueError):
            writer.close()
            return
        self.requests += 1
        line = head.split(b"\r\n", 1)[0].decode("latin-1", "replace")
        parts = line.split()
        method, target = (parts[0], parts[1]) if len(parts) >= 2 else ("", "")
        path = target.split("?", 1)[0]
        if method not in ("GET", "HEAD"):
            status, ctype, body = "405 Method Not Allowed", "text/plain", b"only GET and HEAD\n"
        elif path == "/metrics":
            try:
                status, ctype, body = "200 OK", CONTENT_TYPE_METRICS, self._metrics().encode()
            except Exception as err:  # noqa: BLE001 - a scrape must not kill the daemon
                status, ctype, body = "500 Internal Server Error", "text/plain", f"{err}\n".encode()
        elif path in ("/healthz", "/health"):
            try:
                ok, details = self._health()
            except Exception as err:  # noqa: BLE001
                ok, details = False, {"error": str(err)}
            status = "200 OK" if ok else "503 Service Unavailable"
            ctype = "application/json"
            body = (json.dumps({"status": "ok" if ok else "unhealthy", **details}, default=str) + "\n").encode()
        else:
            status, ctype, body = "404 Not Found", "text/plain", b"try /healthz or /metrics\n"
        hdr = (f"HTTP/1.0 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
               f"Cache-Control: no-store\r\nConnection: close\r\n\r\n").encode()
        try:
            writer.write(hdr if method == "HEAD" else hdr + body)
            await asyncio.wait_for(writer.drain(), self.TIMEOUT_S)
        except (asyncio.TimeoutError, ConnectionError):
            pass
        finally:
            writer.close()


def http_get(host: str, port: int, path: str, timeout: float = 5.0) -> tuple[int, str]:
    """(status, body) of a plain GET (blocking; for tests, the benchmark and ``--check``)."""
    import http.client

    conn = http.client.HTTPConnection(host, port, timeout=timeout)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.read().decode()
    finally:
        conn.close()


def uptime_collector(gauge: Gauge, t0: float):
    def collect():
        gauge.set((), time.monotonic() - t0)

    return collect
