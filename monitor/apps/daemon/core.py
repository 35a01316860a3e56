"""The live daemon: ingest 1x samples from the plant, track them, record them, alarm.

One asyncio event loop runs everything (docs/daemon.md has the configuration and the
operating rules)::

    sources (TCP JSON lines, OPC UA, tailed CSV/MCAP, NATS JetStream)   sources.py, tcp.py, opcua.py, tail.py,
                                                                          nats.py
        -> submit(batch)  --bounded queue-->  consumer:
             validate (reasons counted)  -> per-machine tracker (TrackerAdapter)   ingest.py
                                         -> rolling MCAP per machine, rerun, alarms  outputs.py
    timers: flush every flush_interval_s; checkpoint every checkpoint_interval_s  checkpoint.py
    HTTP: /healthz, /metrics (aiohttp, prometheus_client)                          health.py

Durability (what ``kill -9`` may cost): accepted samples reach the operating system when
the MCAP sinks flush (every ``flush_interval_s``, closing the current chunk), so a kill
loses at most the samples accepted since the last flush; the file it leaves has no
footer but every chunk in it is complete (io_mcap's readers salvage it, the daemon
itself rewrites it with :func:`~monitor.io.mcapfile.recover_mcap` when it starts again).
A checkpoint is written atomically (temporary file, fsync, ``os.replace``, fsync of the
directory) after a flush of every sink, so the tracker state it holds never includes a
sample that is not in a file. On start the daemon loads the checkpoint and replays the
samples recorded after it from its own MCAP files, so the trackers continue exactly as
if the daemon had processed every recorded sample without stopping.

Single-threaded by design: no locks, a scrape of /metrics sees one consistent state, and
a stalled loop shows as a failed health check. The one exception is the periodic
checkpoint, which encodes a machine's tracker in a worker thread while that machine's
inputs wait (checkpoint.py).
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import logging
import os
import signal
import time

from monitor.apps.daemon.adapter import TrackerAdapter
from monitor.apps.daemon.checkpoint import (
    RUNTIME_NAME,
    Checkpointing,
    read_checkpoint,
    write_json_atomic,
)
from monitor.apps.daemon.config import DaemonConfig, load_config, parse_config
from monitor.apps.daemon.errors import DaemonConfigError, DaemonError
from monitor.apps.daemon.health import STATES, HttpServer, WindowSummary, health_report, make_registry
from monitor.apps.daemon.ingest import REJECT_REASONS, Ingest
from monitor.apps.daemon.machine import MachineRuntime
from monitor.apps.daemon.nats import NatsSource
from monitor.apps.daemon.opcua import OpcuaSource
from monitor.apps.daemon.outputs import RerunSink, RollingMcap
from monitor.apps.daemon.ratelimit import RejectLog
from monitor.apps.daemon.restart import alarms_seen, recover_files, replay_recorded
from monitor.apps.daemon.tail import CsvTail, McapTail
from monitor.apps.daemon.tcp import TcpSource

__all__ = ["Daemon", "DaemonConfig", "DaemonConfigError", "TrackerAdapter", "load_config", "parse_config",
           "write_json_atomic", "read_checkpoint", "REJECT_REASONS", "STATES"]

log = logging.getLogger("spiralwatch.daemon")

LOCK_NAME = "daemon.lock"


def build_sources(daemon) -> list:
    """The sources the configuration asks for (not started)."""
    cfg = daemon.config
    out = []
    if cfg.tcp is not None:
        out.append(TcpSource(daemon, cfg.tcp))
    for i, o in enumerate(cfg.opcua):
        out.append(OpcuaSource(daemon, o, i))
    for t in cfg.tail:
        out.append(McapTail(daemon, t) if t.format == "mcap" else CsvTail(daemon, t))
    if cfg.nats is not None:
        out.append(NatsSource(daemon, cfg.nats))
    return out


class Daemon(Ingest, Checkpointing):
    """A running daemon. ``await start()``, then ``await wait_stopped()`` (or run it
    with :meth:`run` / :func:`run_daemon`); ``request_stop()`` (signal handlers call it)
    ends it cleanly: sources stop, the queue drains, files close with their footers,
    the checkpoint is written.

    Sources hand over batches with :meth:`submit` (awaits when the queue is full: TCP
    back-pressure) or :meth:`submit_nowait` (returns False and counts "overload"), and
    report their own rejects with :meth:`reject`. Validation and tracking are
    :class:`~monitor.apps.daemon.ingest.Ingest`, checkpoints
    :class:`~monitor.apps.daemon.checkpoint.Checkpointing`.
    """

    def __init__(self, config: DaemonConfig):
        self.config = config
        self.limits = config.limits
        self.rejected: dict[str, int] = {}
        self.reject_log = RejectLog(log, self.limits.reject_log_interval_s, self.limits.reject_log_burst)
        self.machines: dict[str, MachineRuntime] = {}
        self.queue: asyncio.Queue | None = None
        self.queued = 0  # inputs waiting in the queue
        self.sources: list = []
        self.http: HttpServer | None = None
        self.rerun: RerunSink | None = None
        self.results = None  # publisher of estimates, states and alarms (NatsSource with publish_results)
        self.alarm_file = None
        self.lag = WindowSummary(10000)
        self.registry = make_registry(self)
        self._tasks: list[asyncio.Task] = []
        self._stop = None
        self._stopped = None
        self._lock_fd = None
        self._batch_source = None  # the source of the batch being processed (its rejects count on it)
        self.t0 = time.monotonic()
        self.started_wall = time.time()
        self.checkpoints = 0
        self.last_checkpoint_mono = None
        self.replayed = 0
        self.last_flush_mono = None
        self.sink_errors = 0
        self.sink_error_counts: dict[str, int] = {}
        self.loop_beat = time.monotonic()
        self.running = False
        self.source_state: dict[str, dict] = {}  # restored source positions (tail offsets)
        self._ck_busy = False
        self._ck_task = None
        self._ck_written: dict[str, tuple] = {}  # machine -> change key of its checkpoint file
        self._ck_refs: dict[str, dict] = {}  # machine -> {"file", "replay_from"} of checkpoint.json
        self.loop_lag_max = 0.0  # longest overshoot of a 10 ms sleep since the last reset, s
        self.ck_stats: dict = {}

    # ------------------------------------------------------------------ health and metrics

    def health(self):
        return health_report(self)

    def render_metrics(self) -> bytes:
        from prometheus_client import generate_latest

        return generate_latest(self.registry)

    # ------------------------------------------------------------------ rejects and submission

    def reject(self, reason: str, origin: str, detail: str = "", n: int = 1, source=None) -> None:
        """Count ``n`` rejects under ``reason`` (on ``source``, else on the source of the
        batch being processed) and log them, rate-limited."""
        self.rejected[reason] = self.rejected.get(reason, 0) + n
        src = source if source is not None else self._batch_source
        if src is not None:
            src.rejects += n
        self.reject_log(reason, origin, detail, time.monotonic())

    def machine_for(self, name) -> MachineRuntime | None:
        return self.machines.get(name) if isinstance(name, str) else None

    async def submit(self, items: list, origin: str, ack=None, source=None) -> None:
        """Queue a batch of inputs (dicts shaped like the TCP JSON lines); waits while the
        queue is full. ``ack()`` is called once the batch has been processed."""
        self.queued += len(items)
        await self.queue.put((items, origin, time.monotonic(), ack, source))

    def submit_nowait(self, items: list, origin: str, ack=None, source=None) -> bool:
        try:
            self.queue.put_nowait((items, origin, time.monotonic(), ack, source))
        except asyncio.QueueFull:
            self.reject("overload", origin, f"ingest queue full ({self.limits.queue_batches} batches); "
                        f"{len(items)} inputs dropped", n=len(items), source=source)
            return False
        self.queued += len(items)
        return True

    def _sink_error(self, sink: str, err: Exception) -> None:
        self.sink_errors += 1
        self.sink_error_counts[sink] = self.sink_error_counts.get(sink, 0) + 1
        self.reject_log(f"{sink} sink error", sink, f"{type(err).__name__}: {err}", time.monotonic())

    # ------------------------------------------------------------------ lifecycle

    def _lock(self) -> None:
        d = self.config.checkpoint_dir
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EACCES):
                raise DaemonError(f"{d}: another daemon is using this checkpoint directory") from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        for p in d.glob(".*.tmp"):  # a checkpoint being written when a daemon was killed
            try:
                p.unlink()
            except OSError:
                pass

    async def start(self) -> None:
        """Restore, replay, open the sinks, start HTTP and the sources."""
        cfg = self.config
        self._stop = asyncio.Event()
        self._stopped = asyncio.Event()
        self.queue = asyncio.Queue(maxsize=self.limits.queue_batches)
        self._lock()
        t_restore = time.perf_counter()
        ck = read_checkpoint(cfg.checkpoint_dir)
        self._restore(ck)
        self.ck_stats["restore_s"] = time.perf_counter() - t_restore
        for mr in self.machines.values():
            if cfg.mcap is not None:
                sink = RollingMcap(cfg.mcap, mr.cfg)
                if ck is not None:
                    n = replay_recorded(mr, sink, self._track, self._apply_event) if cfg.replay_on_start else 0
                    self.replayed += n
                    mr.restored_clean = mr.restored_clean and n == 0
                if cfg.mcap.recover_on_start:
                    recover_files(sink)
                sink.open()
                mr.sink = sink
            mr.resume_t = dict(mr.last_t)
            mr.resume_event_t = mr.last_event_t
        if cfg.alarms_path is not None:
            cfg.alarms_path.parent.mkdir(parents=True, exist_ok=True)
            alarms_seen(cfg.alarms_path, self.machines)
            self.alarm_file = open(cfg.alarms_path, "a", encoding="utf-8")
        if cfg.rerun is not None:
            try:
                self.rerun = RerunSink(cfg.rerun, {m.name: m for m in cfg.machines})
            except Exception as err:  # noqa: BLE001 - the live view is optional
                log.error("rerun sink disabled: %s", err)
        self.sources = build_sources(self)
        for s in self.sources:
            st = self.source_state.get(s.key)
            if st is not None:
                s.restore(st)
        (cfg.checkpoint_dir / "machines").mkdir(parents=True, exist_ok=True)
        self._adopt_checkpoint(ck)
        self._write_head(False, self._sources_snapshot())  # where to replay from, should we be killed now
        if cfg.http is not None:
            self.http = HttpServer(cfg.http.host, cfg.http.port, self.health, self.render_metrics, token=cfg.http.token)
            try:
                await self.http.start()
            except OSError as err:
                raise DaemonError(f"[sinks.http]: {err.strerror or err}") from err
        for s in self.sources:
            try:
                await s.start()
            except OSError as err:
                raise DaemonError(f"{s.name} {s.address() or ''}: {err.strerror or err}") from err
        self.running = True
        self._tasks = [asyncio.create_task(self._consume(), name="consume"),
                       asyncio.create_task(self._timer(), name="timer"),
                       asyncio.create_task(self._heartbeat(), name="heartbeat")]
        self._write_runtime()
        log.info("daemon started: %d machines, %s", len(self.machines), self.describe())

    def describe(self) -> str:
        parts = [f"{s.name}" for s in self.sources]
        if self.http is not None:
            parts.append(f"http {self.http.host}:{self.http.port}")
        return ", ".join(parts)

    def _write_runtime(self) -> None:
        info = {"pid": os.getpid(), "started_at": self.started_wall, "config": self.config.source,
                "http": None if self.http is None else {"host": self.http.host, "port": self.http.port},
                "sources": {s.name: s.address() for s in self.sources},
                "machines": list(self.machines)}
        tcp = next((s for s in self.sources if s.name == "tcp"), None)
        if tcp is not None:
            info["tcp"] = tcp.address()
        write_json_atomic(self.config.checkpoint_dir / RUNTIME_NAME, info)

    async def _consume(self) -> None:
        q = self.queue
        n_since_yield = 0
        while True:
            items, origin, recv, ack, src = await q.get()
            self.loop_beat = time.monotonic()
            self._batch_source = src
            try:
                for d in items:
                    try:
                        self.process(d, origin, recv)
                    except Exception as err:  # noqa: BLE001 - a bug on one input must not stop the daemon
                        log.exception("processing an input from %s failed", origin)
                        self.reject("internal error", origin, f"{type(err).__name__}: {err}")
            finally:
                self._batch_source = None
            self.queued -= len(items)
            if ack is not None:
                try:
                    ack()
                except Exception as err:  # noqa: BLE001
                    log.error("source acknowledgement failed: %s", err)
            q.task_done()
            n_since_yield += len(items)
            if n_since_yield >= 256 or q.empty():
                n_since_yield = 0
                await asyncio.sleep(0)  # let sources, timers and HTTP run

    async def _heartbeat(self) -> None:
        """Measure how long the loop is held: the overshoot of a 10 ms sleep."""
        while True:
            t = time.perf_counter()
            await asyncio.sleep(0.01)
            self.loop_lag_max = max(self.loop_lag_max, time.perf_counter() - t - 0.01)

    async def _timer(self) -> None:
        cfg = self.config
        tick = min(cfg.flush_interval_s, 0.25)
        next_flush = time.monotonic() + cfg.flush_interval_s
        next_ck = time.monotonic() + cfg.checkpoint_interval_s
        next_rr = time.monotonic() + (cfg.rerun.interval_s if cfg.rerun else 1e18)
        while True:
            await asyncio.sleep(tick)
            now = time.monotonic()
            if self.queued == 0:
                self.loop_beat = now
            if now >= next_flush:
                next_flush = now + cfg.flush_interval_s
                self.flush_sinks()
                for mr in self.machines.values():
                    if mr.sink is not None:
                        try:
                            mr.sink.maybe_roll()
                        except Exception as err:  # noqa: BLE001
                            self._sink_error("mcap", err)
                self.reject_log.tick(now)
            if now >= next_ck:
                next_ck = now + cfg.checkpoint_interval_s
                self._ck_task = asyncio.create_task(self._checkpoint_task())
            if self.rerun is not None and now >= next_rr:
                next_rr = now + cfg.rerun.interval_s
                try:
                    self.rerun.flush()
                except Exception as err:  # noqa: BLE001
                    self._sink_error("rerun", err)

    async def _checkpoint_task(self) -> None:
        try:
            await self.write_checkpoint_async()
        except Exception as err:  # noqa: BLE001 - keep running; the next one may succeed
            log.error("checkpoint failed: %s", err)

    def request_stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    async def wait_stopped(self) -> None:
        await self._stop.wait()
        await self.shutdown()

    async def shutdown(self) -> None:
        """Stop the sources, drain the queue, close the files, write the final checkpoint."""
        if not self.running:
            return
        self.running = False
        for s in self.sources:
            try:
                await s.stop()
            except Exception as err:  # noqa: BLE001
                log.error("stopping %s: %s", s.name, err)
        consume, timer, beat = self._tasks
        timer.cancel()
        beat.cancel()
        if self._ck_task is not None and not self._ck_task.done():
            try:
                await self._ck_task  # a checkpoint being written finishes first
            except Exception:  # noqa: BLE001
                pass
        deadline = time.monotonic() + 10.0
        while self.queued > 0 and time.monotonic() < deadline and not consume.done():
            await asyncio.sleep(0.01)
        consume.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):  # noqa: BLE001
                pass
        while not self.queue.empty():  # whatever is left (consumer stopped early)
            items, origin, recv, ack, src = self.queue.get_nowait()
            self._batch_source = src
            for d in items:
                self.process(d, origin, recv)
            self._batch_source = None
            self.queued -= len(items)
            if ack is not None:
                ack()
        for mr in self.machines.values():
            if mr.sink is not None:
                try:
                    mr.sink.close()
                except Exception as err:  # noqa: BLE001
                    self._sink_error("mcap", err)
        try:
            self.write_checkpoint(clean=True)
        except OSError as err:
            log.error("final checkpoint failed: %s", err)
        for s in self.sources:  # after the final flush: the last acknowledgements (NATS)
            try:
                await s.close()
            except Exception as err:  # noqa: BLE001
                log.error("closing %s: %s", s.name, err)
        if self.rerun is not None:
            self.rerun.close()
        if self.alarm_file is not None:
            self.alarm_file.close()
        if self.http is not None:
            await self.http.close()
        try:
            (self.config.checkpoint_dir / RUNTIME_NAME).unlink()
        except OSError:
            pass
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        total = sum(m.accepted for m in self.machines.values())
        log.info("daemon stopped: %d samples accepted, %d rejected, checkpoint written", total,
                 sum(self.rejected.values()))
        self._stopped.set()

    async def abort(self) -> None:
        """Undo a start that failed half-way: stop what started, close the files."""
        for s in self.sources:
            try:
                await s.stop()
                await s.close()
            except Exception:  # noqa: BLE001 - best effort
                pass
        for mr in self.machines.values():
            if mr.sink is not None:
                try:
                    mr.sink.close()
                except Exception:  # noqa: BLE001
                    pass
        if self.http is not None:
            await self.http.close()
        if self.alarm_file is not None:
            self.alarm_file.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    async def run(self, install_signals: bool = True) -> None:
        """Start, run until SIGTERM/SIGINT (or :meth:`request_stop`), shut down."""
        try:
            await self.start()
        except BaseException:
            await self.abort()
            raise
        if install_signals:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
        try:
            await self.wait_stopped()
        finally:
            if self.running:
                await self.shutdown()


def run_daemon(config: DaemonConfig) -> int:
    """Run a daemon in this thread until a signal stops it; returns the exit code."""
    asyncio.run(Daemon(config).run())
    return 0
