"""Health and Prometheus metrics of the live daemon over HTTP (aiohttp, prometheus_client).

:class:`HttpServer`
    An aiohttp server on the daemon's own event loop: ``GET /healthz`` (JSON; 200 when
    "ok" or "degraded", 503 when "unhealthy") and ``GET /metrics`` (the Prometheus text
    format of prometheus_client). Serving from the daemon's loop means a scrape always
    sees one consistent state, and a stalled loop shows as a failed scrape. With a token
    (``[sinks.http] token_file`` or ``token_env``) every request needs
    ``Authorization: Bearer <token>`` (else 401).

:class:`DaemonCollector`
    A prometheus_client collector that reads the daemon's counters at scrape time (no
    second copy of the state to keep in step); the metric names are listed in
    docs/daemon.md. :func:`health_report` is the /healthz document.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import time
from collections import deque

__all__ = ["HttpServer", "DaemonCollector", "WindowSummary", "health_report", "rss_bytes", "http_get",
           "parse_metrics", "metric_value"]

STATES = ("steady", "rotation suspected", "spiral confirmed")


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


class WindowSummary:
    """Quantiles of the last ``window`` observations (exported as a Prometheus summary)."""

    QUANTILES = (0.5, 0.9, 0.95, 0.99)

    def __init__(self, window: int = 10000):
        self.obs: deque = deque(maxlen=int(window))
        self.count = 0
        self.sum = 0.0

    def observe(self, v: float) -> None:
        self.obs.append(v)
        self.count += 1
        self.sum += v

    def quantiles(self) -> dict:
        s = sorted(self.obs)
        return {q: (math.nan if not s else s[min(len(s) - 1, max(0, int(math.ceil(q * len(s))) - 1))])
                for q in self.QUANTILES}


def health_report(d) -> tuple[str, dict]:
    """("ok" | "degraded" | "unhealthy", details) of a daemon: unhealthy when it is not
    running or its ingest loop stalled; degraded while a source is down."""
    now = time.monotonic()
    stalled = now - d.loop_beat > max(5.0, 5 * d.config.flush_interval_s)
    down = [s.name for s in d.sources if not s.connected]
    refused = sorted(m for s in d.sources for m in (s.status().get("ownership_conflicts") or {}))
    status = "unhealthy" if (not d.running or stalled) else "degraded" if down or refused else "ok"
    details = {
        "uptime_s": round(now - d.t0, 3),
        "queue_depth": d.queued,
        "machines": {n: {"state": m.state, "accepted": m.accepted, "last_t": max(m.last_t.values(), default=None),
                         "file": None if m.sink is None or m.sink.path is None else m.sink.path.name}
                     for n, m in d.machines.items()},
        "sources": {s.name: s.status() for s in d.sources},
        "checkpoint_age_s": None if d.last_checkpoint_mono is None else round(now - d.last_checkpoint_mono, 3),
        "checkpoint": dict(d.ck_stats),
        "rejected": dict(d.rejected),
        "sink_errors": d.sink_errors,
    }
    if stalled:
        details["problem"] = "the ingest loop has not run for %.1f s" % (now - d.loop_beat)
    elif down:
        details["problem"] = "source(s) down: " + ", ".join(down)
    elif refused:  # claims.py: the first claim holds
        details["problem"] = "machine(s) owned by another daemon, not tracked here: " + ", ".join(refused)
    return status, details


class DaemonCollector:
    """The daemon's metrics for a prometheus_client registry, read at scrape time."""

    def __init__(self, daemon):
        self.d = daemon

    def describe(self):
        return []  # collected at scrape time only (the registry need not call collect() at register)

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

        d = self.d
        fams = []

        def family(cls, name, doc, labels, rows):
            f = cls(name, doc, labels=labels)
            for lab, v in rows:
                f.add_metric(lab, v)
            fams.append(f)

        ms = list(d.machines.items())
        C, G = CounterMetricFamily, GaugeMetricFamily
        family(C, "spiralwatch_samples_accepted", "Samples accepted", ["machine"], [([n], m.accepted) for n, m in ms])
        family(C, "spiralwatch_samples_durable", "Accepted samples flushed to an MCAP file (survive kill -9)",
               ["machine"], [([n], m.sink.durable) for n, m in ms if m.sink is not None])
        family(C, "spiralwatch_events_accepted", "Machine events accepted", ["machine"], [([n], m.events) for n, m in ms])
        family(C, "spiralwatch_samples_rejected", "Inputs rejected, by reason", ["reason"],
               [([r], v) for r, v in sorted(d.rejected.items())])
        family(C, "spiralwatch_alarms", "Alarms raised", ["machine"], [([n], m.alarms) for n, m in ms])
        family(C, "spiralwatch_tracker_errors", "Tracker updates that raised", ["machine"],
               [([n], m.tracker_errors) for n, m in ms])
        family(G, "spiralwatch_machine_state", "1 for the current tracker state of the machine", ["machine", "state"],
               [([n, st], 1.0 if m.state == st else 0.0) for n, m in ms for st in STATES])
        family(G, "spiralwatch_machine_lag_seconds", "Now minus the time of the last sample, s", ["machine"],
               [([n], m.lag_s) for n, m in ms if m.last_sample_wall is not None])
        family(C, "spiralwatch_files_written", "MCAP files created", ["machine"],
               [([n], m.sink.files) for n, m in ms if m.sink is not None])
        srcs = d.sources
        family(G, "spiralwatch_source_connected", "1 when the source is connected/listening/open", ["source"],
               [([s.name], 1.0 if s.connected else 0.0) for s in srcs])
        family(C, "spiralwatch_source_rejects", "Inputs of the source rejected (any reason)", ["source"],
               [([s.name], s.rejects) for s in srcs])
        family(C, "spiralwatch_source_errors", "Failures of the source itself", ["source"],
               [([s.name], s.errors) for s in srcs])
        family(C, "spiralwatch_source_restarts", "Restarts of the source after a failure", ["source"],
               [([s.name], s.restarts) for s in srcs])
        family(G, "spiralwatch_source_last_sample_time_seconds", "Time of the newest sample of the source, "
               "s since the epoch", ["source"], [([s.name], s.last_sample_t) for s in srcs if s.last_sample_t])
        family(C, "spiralwatch_sink_errors", "Sink write/flush failures", ["sink"],
               [([k], v) for k, v in sorted(d.sink_error_counts.items())])
        now = time.monotonic()
        g = [("spiralwatch_queue_depth", "Inputs waiting in the ingest queue", d.queued),
             ("spiralwatch_replayed_samples", "Samples replayed from MCAP at start", d.replayed),
             ("spiralwatch_uptime_seconds", "Seconds since the daemon started", now - d.t0)]
        if d.last_checkpoint_mono is not None:
            g.append(("spiralwatch_checkpoint_age_seconds", "Time since the last checkpoint, s",
                      now - d.last_checkpoint_mono))
        for key, name, doc in (("loop_s", "spiralwatch_checkpoint_loop_seconds",
                                "Time the last checkpoint held the event loop, s (total of its steps)"),
                               ("max_step_s", "spiralwatch_checkpoint_max_step_seconds",
                                "Longest single step of the last checkpoint on the event loop, s"),
                               ("duration_s", "spiralwatch_checkpoint_duration_seconds",
                                "Wall time of the last checkpoint, s"),
                               ("loop_lag_max_s", "spiralwatch_checkpoint_loop_lag_max_seconds",
                                "Longest wait of the event loop (10 ms heartbeat overshoot) during the last checkpoint, s"),
                               ("restore_s", "spiralwatch_restore_seconds", "Time to restore the checkpoint at start, s")):
            if d.ck_stats.get(key) is not None:
                g.append((name, doc, d.ck_stats[key]))
        cur, peak = rss_bytes()
        if peak is not None:
            g.append(("process_peak_resident_memory_bytes", "Peak resident set size, bytes", peak))
        for name, doc, v in g:
            fams.append(GaugeMetricFamily(name, doc, value=v))
        fams.append(CounterMetricFamily("spiralwatch_checkpoints", "Checkpoints written", value=d.checkpoints))
        lag = Metric("spiralwatch_lag_seconds", "Wall-clock time minus sample time at the tracker update, s "
                     "(last 10000)", "summary")
        for q, v in d.lag.quantiles().items():
            lag.add_sample("spiralwatch_lag_seconds", {"quantile": str(q)}, v)
        lag.add_sample("spiralwatch_lag_seconds_count", {}, d.lag.count)
        lag.add_sample("spiralwatch_lag_seconds_sum", {}, d.lag.sum)
        fams.append(lag)
        return fams


def make_registry(daemon):
    """A prometheus_client registry with the daemon's metrics and the process metrics."""
    from prometheus_client import CollectorRegistry, ProcessCollector

    reg = CollectorRegistry(auto_describe=False)
    reg.register(DaemonCollector(daemon))
    ProcessCollector(registry=reg)
    return reg


class HttpServer:
    """``GET /healthz`` and ``GET /metrics`` on ``host:port`` with aiohttp (port 0:
    ephemeral; the bound port is :attr:`port` after :meth:`start`).

    ``health()`` returns ``(status, details)``; ``metrics()`` the text body."""

    def __init__(self, host: str, port: int, health, metrics, token: str | None = None):
        self.host = host
        self.port = int(port)
        self._health = health
        self._metrics = metrics
        self._token = token
        self._runner = None
        self.requests = 0

    async def start(self) -> None:
        from aiohttp import web

        @web.middleware
        async def auth(request, handler):
            self.requests += 1
            if self._token is not None:
                got = request.headers.get("Authorization", "")
                if not hmac.compare_digest(got.encode(), f"Bearer {self._token}".encode()):
                    return web.Response(status=401, text="a bearer token is required\n",
                                        headers={"WWW-Authenticate": 'Bearer realm="spiralwatch"'})
            return await handler(request)

        app = web.Application(middlewares=[auth], client_max_size=8192)
        app.router.add_get("/metrics", self._get_metrics)
        app.router.add_get("/healthz", self._get_health)
        app.router.add_get("/health", self._get_health)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as err:
            await self._runner.cleanup()
            why = os.strerror(err.errno) if err.errno else str(err)
            raise OSError(err.errno, f"cannot listen on {self.host}:{self.port}: {why}") from err
        self.port = self._runner.addresses[0][1]

    async def close(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def _get_metrics(self, request):
        from aiohttp import web
        from prometheus_client import CONTENT_TYPE_LATEST

        try:
            body = self._metrics()
        except Exception as err:  # noqa: BLE001 - a scrape must not kill the daemon
            return web.Response(status=500, text=f"{err}\n")
        return web.Response(body=body, headers={"Content-Type": CONTENT_TYPE_LATEST, "Cache-Control": "no-store"})

    async def _get_health(self, request):
        from aiohttp import web

        try:
            status, details = self._health()
        except Exception as err:  # noqa: BLE001
            status, details = "unhealthy", {"error": str(err)}
        return web.Response(status=503 if status == "unhealthy" else 200, content_type="application/json",
                            text=json.dumps({"status": status, **details}, default=str) + "\n",
                            headers={"Cache-Control": "no-store"})


def http_get(host: str, port: int, path: str, timeout: float = 5.0, token: str | None = None) -> tuple[int, str]:
    """(status, body) of a plain GET (blocking; for tests, the benchmark and ``--check``)."""
    import http.client

    conn = http.client.HTTPConnection(host, port, timeout=timeout)
    try:
        conn.request("GET", path, headers={} if token is None else {"Authorization": f"Bearer {token}"})
        r = conn.getresponse()
        return r.status, r.read().decode()
    finally:
        conn.close()


def parse_metrics(text: str) -> dict:
    """``{(sample name, frozenset(labels.items())): value}`` of Prometheus text (tests, benchmark)."""
    from prometheus_client.parser import text_string_to_metric_families

    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = float(s.value)
    return out


def metric_value(parsed: dict, name: str, **labels) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels`` (0 when none)."""
    want = set(labels.items())
    return float(sum(v for (n, lab), v in parsed.items() if n == name and want <= set(lab)))
