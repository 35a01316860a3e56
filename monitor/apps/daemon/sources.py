"""Inputs of the live daemon: the common base of every source, its supervision, and the
list of sources a configuration asks for
(:func:`monitor.apps.daemon.core.build_sources`).

Every source turns what it reads into plain dicts shaped like a TCP line (docs/daemon.md)::

    {"machine": "TG1", "t": 1765540000.0, "probe": "DE X", "amplitude_um_pp": 41.2,
     "phase_lag_deg": 118.0, "speed_rpm": 3600.0, "quality": "good"}
    {"machine": "TG1", "t": "2026-12-12T10:00:00Z", "event": "brushes_in", "text": "..."}

and hands them to the daemon in batches (:meth:`monitor.apps.daemon.core.Daemon.submit`,
with ``source=self``); all the validation happens there, in one place, and the rejects
of a batch are counted on the source that sent it. A source only counts what it alone
can see ("invalid json", "line too long", "flood" per connection, "unpaired" OPC UA
halves, "malformed row" of a CSV, "malformed message" of an MCAP file).

Supervision (:meth:`Source.supervise`): the body of a source runs in a loop; whatever it
raises is logged, counted in ``errors`` and followed by a restart after an exponential
back-off with jitter (:class:`Backoff`), so no source dies silently. The sources are
:mod:`~monitor.apps.daemon.tcp`, :mod:`~monitor.apps.daemon.opcua` and
:mod:`~monitor.apps.daemon.tail`.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time

log = logging.getLogger("spiralwatch.daemon")

__all__ = ["Source", "Backoff"]


class Backoff:
    """Exponential back-off with jitter: the n-th delay is uniform in
    [d/2, d] with d = min(cap, base * 2**n) ("equal jitter"), so sources that failed
    together do not retry together. :meth:`reset` after a success."""

    def __init__(self, base_s: float, cap_s: float, rng: random.Random | None = None):
        self.base = float(base_s)
        self.cap = max(float(cap_s), self.base)
        self.n = 0
        self.rng = rng or random.Random()

    def next(self) -> float:
        d = min(self.cap, self.base * (2.0 ** min(self.n, 60)))
        self.n += 1
        return self.rng.uniform(d / 2.0, d)

    def reset(self) -> None:
        self.n = 0


class Source:
    """Base of the daemon's sources: name, checkpoint key, state shown by /healthz and
    /metrics, and supervision.

    State: ``connected`` (listening, subscribed, file open), ``last_sample_t`` (time of
    the newest sample it delivered, s since the epoch) and ``last_sample_wall`` (when),
    ``rejects`` (inputs of this source rejected, any reason), ``errors`` (failures of
    the source itself), ``restarts`` (times its body was started again).
    """

    name = "source"
    key = "source"

    def __init__(self, daemon):
        self.daemon = daemon
        self.connected = False
        self.last_sample_t = None
        self.last_sample_wall = None
        self.rejects = 0
        self.errors = 0
        self.restarts = 0
        self.last_error = None
        self.task = None

    # -- what the daemon calls

    def status(self) -> dict:
        return {"connected": self.connected, "last_sample_t": self.last_sample_t, "rejects": self.rejects,
                "errors": self.errors, "restarts": self.restarts, "last_error": self.last_error}

    def address(self):
        return None

    def checkpoint(self):
        return None

    def restore(self, state) -> None:
        pass

    async def start(self) -> None:
        self.task = asyncio.create_task(self.supervise(), name=self.name)

    def on_flush(self) -> None:
        """The sinks were just flushed: what was processed before is durable (NATS acks it)."""

    async def close(self) -> None:
        """After the final flush and checkpoint of a stop (NATS: the last acknowledgements)."""

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            try:
                await self.task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - stopping anyway
                pass
        self.connected = False

    # -- for the subclasses

    def reject(self, reason: str, origin: str, detail: str = "", n: int = 1) -> None:
        self.daemon.reject(reason, origin, detail, n=n, source=self)

    def delivered(self, items: list) -> None:
        """Note the newest sample time of a batch handed to the daemon."""
        ts = [d["t"] for d in items if isinstance(d, dict) and isinstance(d.get("t"), (int, float))
              and not isinstance(d["t"], bool) and "event" not in d]
        if ts:
            t = max(ts)
            if self.last_sample_t is None or t > self.last_sample_t:
                self.last_sample_t = float(t)
            self.last_sample_wall = time.time()

    def failed(self, err: BaseException, what: str = "") -> None:
        """Count and log a failure of the source (the log line once per distinct message)."""
        self.errors += 1
        msg = f"{type(err).__name__}: {err}"
        if msg != self.last_error:
            log.error("%s: %s%s", self.name, f"{what}: " if what else "", msg)
        self.last_error = msg

    async def body(self) -> None:  # pragma: no cover - every source defines it
        raise NotImplementedError

    async def supervise(self) -> None:
        """Run :meth:`body` forever: after it raises (or returns), count, log, back off, restart."""
        backoff = self.make_backoff()
        first = True
        while True:
            if not first:
                self.restarts += 1
            first = False
            t_start = time.monotonic()
            try:
                await self.body()
                log.warning("%s: stopped by itself; restarting", self.name)
            except asyncio.CancelledError:
                self.connected = False
                raise
            except Exception as err:  # noqa: BLE001 - any failure: count, log, back off, restart
                self.failed(err)
            self.connected = False
            if time.monotonic() - t_start > 60.0:  # it ran for a while: start the back-off afresh
                backoff.reset()
            await asyncio.sleep(backoff.next())

    def make_backoff(self) -> Backoff:
        lim = self.daemon.limits
        return Backoff(lim.restart_backoff_s, lim.restart_backoff_max_s)
