"""The live daemon: ingest 1x samples from the plant, track them, record them, alarm.

One asyncio event loop runs everything (docs/daemon.md has the configuration and the
operating rules)::

    sources (TCP JSON lines, OPC UA, tailed CSV/MCAP)          monitor/apps/daemon/sources.py
        -> submit(batch)  --bounded queue-->  consumer:
             validate (reasons counted)  -> per-machine tracker (TrackerAdapter)
                                         -> rolling MCAP per machine, rerun, alarms
    timers: flush every flush_interval_s; checkpoint every checkpoint_interval_s
    HTTP: /healthz, /metrics                                     monitor/apps/daemon/health.py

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
a stalled loop shows as a failed health check.
"""

from __future__ import annotations

import asyncio
import errno
import fcntl
import json
import logging
import math
import os
import signal
import time
from datetime import datetime, timezone

from monitor.apps.daemon.adapter import TrackerAdapter
from monitor.apps.daemon.checkpoint import (
    CHECKPOINT_NAME,
    CHECKPOINT_SCHEMA,
    RUNTIME_NAME,
    read_checkpoint,
    write_bytes_atomic,
    write_json_atomic,
)
from monitor.apps.daemon.config import DaemonConfig, load_config, parse_config
from monitor.apps.daemon.errors import DaemonConfigError, DaemonError
from monitor.apps.daemon.health import HttpServer, Metrics, rss_bytes
from monitor.apps.daemon.machine import MachineRuntime
from monitor.apps.daemon.outputs import RerunSink, RollingMcap, _finite
from monitor.apps.daemon.ratelimit import RejectLog
from monitor.extract.slowroll import compensate_sample
from monitor.io.mcapfile import ReadCounter, iter_messages
from monitor.io.recover import recover_mcap
from monitor.io.records import EVENT_KINDS, QUALITY, TOPIC_EVENTS, TOPIC_VECTORS, Event, Sample
from spiralwatch_errors import SpiralwatchError

__all__ = ["Daemon", "DaemonConfig", "DaemonConfigError", "TrackerAdapter", "load_config", "parse_config",
           "write_json_atomic", "read_checkpoint", "REJECT_REASONS", "STATES"]

log = logging.getLogger("spiralwatch.daemon")

STATES = ("steady", "rotation suspected", "spiral confirmed")
LOCK_NAME = "daemon.lock"
_MIN_T = 0.0
_MAX_T = 1.8e10  # MCAP log times: uint64 ns

#: every reason a daemon counts a reject under (docs/daemon.md explains each)
REJECT_REASONS = (
    "invalid json", "not an object", "line too long", "missing field", "wrong type", "unknown machine",
    "unknown probe", "bad time", "nan", "negative amplitude", "amplitude too large", "phase out of range",
    "negative speed", "speed too large", "unknown quality", "time out of range", "time in future",
    "time backwards", "duplicate", "duplicate time", "already recorded", "unknown event kind", "flood",
    "overload", "unpaired", "bad status", "too many connections", "malformed row", "malformed message",
)


# =========================================================================== configuration


# =========================================================================== tracker adapter


# =========================================================================== small parts


def _parse_t(v):
    """Seconds since the epoch from a number or an ISO 8601 string (naive = UTC)."""
    if isinstance(v, bool):
        return None, "wrong type"
    if isinstance(v, (int, float)):
        try:
            return float(v), None
        except OverflowError:
            return None, "time out of range"
    if isinstance(v, str):
        s = v.strip()
        if not s or len(s) > 64:
            return None, "bad time"
        try:
            return float(s), None
        except ValueError:
            pass
        try:
            dt = datetime.fromisoformat(s)
        except ValueError:
            return None, "bad time"
        if dt.tzinfo is None:
            dt = dt.replace(tzinfo=timezone.utc)
        try:
            return dt.timestamp(), None
        except (OverflowError, OSError, ValueError):
            return None, "time out of range"
    return None, "wrong type"


def _num(d, key):
    """(float, None) or (None, reason) of a numeric field."""
    v = d.get(key)
    if v is None:
        return None, "missing field" if key not in d else "wrong type"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None, "wrong type"
    try:
        f = float(v)
    except OverflowError:
        return None, "nan"  # an integer beyond float range: not a finite number
    return f, None


# =========================================================================== sinks


# =========================================================================== machines


# =========================================================================== the daemon


class Daemon:
    """A running daemon. ``await start()``, then ``await wait_stopped()`` (or run it
    with :meth:`run` / :func:`run_daemon`); ``request_stop()`` (signal handlers call it)
    ends it cleanly: sources stop, the queue drains, files close with their footers,
    the checkpoint is written.

    Sources hand over batches with :meth:`submit` (awaits when the queue is full: TCP
    back-pressure) or :meth:`submit_nowait` (returns False and counts "overload"), and
    report their own rejects with :meth:`reject`.
    """

    def __init__(self, config: DaemonConfig):
        self.config = config
        self.limits = config.limits
        self.metrics = Metrics()
        self._define_metrics()
        self.rejected: dict[str, int] = {}
        self.reject_log = RejectLog(log, self.limits.reject_log_interval_s, self.limits.reject_log_burst)
        self.machines: dict[str, MachineRuntime] = {}
        self.queue: asyncio.Queue | None = None
        self.queued = 0  # inputs waiting in the queue
        self.sources: list = []
        self.http: HttpServer | None = None
        self.rerun: RerunSink | None = None
        self.alarm_file = None
        self.lag = self.metrics.summary("spiralwatch_lag_seconds",
                                        "Wall-clock time minus sample time at the tracker update, s (last 10000)")
        self._tasks: list[asyncio.Task] = []
        self._stop = None
        self._stopped = None
        self._lock_fd = None
        self.t0 = time.monotonic()
        self.started_wall = time.time()
        self.checkpoints = 0
        self.last_checkpoint_mono = None
        self.replayed = 0
        self.last_flush_mono = None
        self.sink_errors = 0
        self.loop_beat = time.monotonic()
        self.running = False
        self.source_state: dict[str, dict] = {}  # restored source positions (tail offsets)
        self._ck_busy = False
        self._ck_task = None
        self._ck_cache: dict[str, tuple] = {}  # machine -> (change key, encoded snapshot)

    # ------------------------------------------------------------------ metrics

    def _define_metrics(self):
        m = self.metrics
        self.m_accepted = m.counter("spiralwatch_samples_accepted_total", "Samples accepted", ("machine",))
        self.m_durable = m.counter("spiralwatch_samples_durable_total",
                                   "Accepted samples flushed to an MCAP file (survive kill -9)", ("machine",))
        self.m_events = m.counter("spiralwatch_events_accepted_total", "Machine events accepted", ("machine",))
        self.m_rejected = m.counter("spiralwatch_samples_rejected_total", "Inputs rejected, by reason", ("reason",))
        self.m_alarms = m.counter("spiralwatch_alarms_total", "Alarms raised", ("machine",))
        self.m_tracker_err = m.counter("spiralwatch_tracker_errors_total", "Tracker updates that raised", ("machine",))
        self.m_state = m.gauge("spiralwatch_machine_state", "1 for the current tracker state of the machine",
                               ("machine", "state"))
        self.m_lag = m.gauge("spiralwatch_machine_lag_seconds", "Now minus the time of the last sample, s",
                             ("machine",))
        self.m_queue = m.gauge("spiralwatch_queue_depth", "Inputs waiting in the ingest queue")
        self.m_files = m.counter("spiralwatch_files_written_total", "MCAP files created", ("machine",))
        self.m_ckpt = m.counter("spiralwatch_checkpoints_total", "Checkpoints written")
        self.m_ckpt_age = m.gauge("spiralwatch_checkpoint_age_seconds", "Time since the last checkpoint, s")
        self.m_replayed = m.gauge("spiralwatch_replayed_samples", "Samples replayed from MCAP at start")
        self.m_sink_err = m.counter("spiralwatch_sink_errors_total", "Sink write/flush failures", ("sink",))
        self.m_conn = m.gauge("spiralwatch_source_connected", "1 when the source is connected/open", ("source",))
        self.m_uptime = m.gauge("spiralwatch_uptime_seconds", "Seconds since the daemon started")
        self.m_rss = m.gauge("process_resident_memory_bytes", "Resident set size, bytes")
        self.m_rss_peak = m.gauge("process_peak_resident_memory_bytes", "Peak resident set size, bytes")
        m.collectors.append(self._collect)

    def _collect(self):
        for name, mr in self.machines.items():
            self.m_accepted.values[(name,)] = mr.accepted
            self.m_events.values[(name,)] = mr.events
            self.m_alarms.values[(name,)] = mr.alarms
            self.m_tracker_err.values[(name,)] = mr.tracker_errors
            if mr.sink is not None:
                self.m_durable.values[(name,)] = mr.sink.durable
                self.m_files.values[(name,)] = mr.sink.files
            for st in STATES:
                self.m_state.set((name, st), 1.0 if mr.state == st else 0.0)
            if mr.last_sample_wall is not None:
                self.m_lag.set((name,), mr.lag_s)
        for reason, n in self.rejected.items():
            self.m_rejected.values[(reason,)] = n
        self.m_queue.set((), self.queued)
        self.m_ckpt.values[()] = self.checkpoints
        if self.last_checkpoint_mono is not None:
            self.m_ckpt_age.set((), time.monotonic() - self.last_checkpoint_mono)
        self.m_replayed.set((), self.replayed)
        for src in self.sources:
            self.m_conn.set((src.name,), 1.0 if src.connected else 0.0)
        self.m_uptime.set((), time.monotonic() - self.t0)
        cur, peak = rss_bytes()
        if cur is not None:
            self.m_rss.set((), cur)
            self.m_rss_peak.set((), peak)

    def health(self):
        now = time.monotonic()
        stalled = now - self.loop_beat > max(5.0, 5 * self.config.flush_interval_s)
        ok = self.running and not stalled
        details = {
            "uptime_s": round(now - self.t0, 3),
            "queue_depth": self.queued,
            "machines": {n: {"state": m.state, "accepted": m.accepted, "last_t": max(m.last_t.values(), default=None),
                             "file": None if m.sink is None or m.sink.path is None else m.sink.path.name}
                         for n, m in self.machines.items()},
            "sources": {s.name: s.status() for s in self.sources},
            "checkpoint_age_s": None if self.last_checkpoint_mono is None else round(now - self.last_checkpoint_mono, 3),
            "rejected": dict(self.rejected),
            "sink_errors": self.sink_errors,
        }
        if stalled:
            details["problem"] = "the ingest loop has not run for %.1f s" % (now - self.loop_beat)
        return ok, details

    # ------------------------------------------------------------------ rejects and ingest

    def reject(self, reason: str, origin: str, detail: str = "", n: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + n
        self.reject_log(reason, origin, detail, time.monotonic())

    def machine_for(self, name) -> MachineRuntime | None:
        return self.machines.get(name) if isinstance(name, str) else None

    async def submit(self, items: list, origin: str, ack=None) -> None:
        """Queue a batch of inputs (dicts shaped like the TCP JSON lines); waits while the
        queue is full. ``ack()`` is called once the batch has been processed."""
        self.queued += len(items)
        await self.queue.put((items, origin, time.monotonic(), ack))

    def submit_nowait(self, items: list, origin: str, ack=None) -> bool:
        try:
            self.queue.put_nowait((items, origin, time.monotonic(), ack))
        except asyncio.QueueFull:
            self.reject("overload", origin, f"ingest queue full ({self.limits.queue_batches} batches); "
                        f"{len(items)} inputs dropped", n=len(items))
            return False
        self.queued += len(items)
        return True

    def process(self, d, origin: str, recv: float | None = None) -> bool:
        """Validate one input and, if it passes, track and record it. True when accepted."""
        if not isinstance(d, dict):
            self.reject("not an object", origin, f"a JSON {type(d).__name__}, not an object")
            return False
        name = d.get("machine")
        mr = self.machines.get(name) if isinstance(name, str) else None
        if mr is None:
            if "machine" not in d:
                self.reject("missing field", origin, "no 'machine'")
            elif not isinstance(name, str):
                self.reject("wrong type", origin, f"machine is {type(name).__name__}")
            else:
                self.reject("unknown machine", origin, f"machine {name[:80]!r} (known: {', '.join(self.machines)})")
            return False
        if not mr.bucket.take(recv if recv is not None else time.monotonic()):
            self.reject("flood", origin, f"machine {name!r} above {self.limits.machine_rate:g} inputs/s")
            return False
        if "t" not in d:
            self.reject("missing field", origin, f"machine {name!r}: no 't'")
            return False
        t, why = _parse_t(d["t"])
        if why is not None:
            self.reject(why, origin, f"machine {name!r}: t = {str(d['t'])[:64]!r}")
            return False
        if not math.isfinite(t):
            self.reject("nan", origin, f"machine {name!r}: t = {t!r}")
            return False
        if t < max(self.limits.min_time_s, _MIN_T) or t >= _MAX_T:
            self.reject("time out of range", origin, f"machine {name!r}: t = {t!r} s")
            return False
        if t > time.time() + self.limits.max_future_s:
            self.reject("time in future", origin, f"machine {name!r}: t = {t!r} s is more than "
                        f"{self.limits.max_future_s:g} s ahead of the clock")
            return False
        if "event" in d:
            return self._process_event(mr, d, t, origin)
        probe = d.get("probe")
        if probe is None:
            self.reject("missing field", origin, f"machine {name!r}: no 'probe'")
            return False
        if not isinstance(probe, str):
            self.reject("wrong type", origin, f"machine {name!r}: probe is {type(probe).__name__}")
            return False
        if probe not in mr.probes:
            self.reject("unknown probe", origin, f"machine {name!r}: probe {probe[:80]!r} "
                        f"(accepted: {', '.join(mr.cfg.probes)})")
            return False
        vals = []
        for key in ("amplitude_um_pp", "phase_lag_deg", "speed_rpm"):
            v, why = _num(d, key)
            if why is not None:
                self.reject(why, origin, f"{name}/{probe}: {key} = {str(d.get(key))[:40]!r}")
                return False
            vals.append(v)
        a, phi, speed = vals
        q = d.get("quality", "good")
        if q is None:
            q = "good"
        if not isinstance(q, str):
            self.reject("wrong type", origin, f"{name}/{probe}: quality is {type(q).__name__}")
            return False
        why = None
        if phi == 360.0:  # the same angle as 0 (plant systems report 0..360 inclusive)
            phi = 0.0
        if not (math.isfinite(a) and math.isfinite(phi) and math.isfinite(speed)):
            why = "nan"
        elif a < 0:
            why = "negative amplitude"
        elif a > self.limits.max_amplitude_um_pp:
            why = "amplitude too large"
        elif not 0.0 <= phi < 360.0:
            why = "phase out of range"
        elif speed < 0:
            why = "negative speed"
        elif speed > self.limits.max_speed_rpm:
            why = "speed too large"
        elif q not in QUALITY:
            why = "unknown quality"
        else:
            rt = mr.resume_t.get(probe)
            if rt is not None and t <= rt:
                why = "already recorded"
            else:
                why = mr.validator.reason(t, probe, a, phi, speed, q)
        if why is not None:
            self.reject(why, origin, f"{name}/{probe}: t={t!r} A={a!r} phi={phi!r} rpm={speed!r} q={q!r}")
            return False
        mr.validator.check(t, probe, a, phi, speed, q, "")
        self._accept(mr, Sample(t, probe, a, phi, speed, q))
        return True

    def _process_event(self, mr: MachineRuntime, d: dict, t: float, origin: str) -> bool:
        kind = d.get("event")
        if not isinstance(kind, str):
            self.reject("wrong type", origin, f"machine {mr.name!r}: event is {type(kind).__name__}")
            return False
        if kind not in EVENT_KINDS:
            self.reject("unknown event kind", origin, f"machine {mr.name!r}: event {kind[:40]!r} "
                        f"(known: {', '.join(EVENT_KINDS)})")
            return False
        v = d.get("value")
        if v is not None:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.reject("wrong type", origin, f"machine {mr.name!r}: event value {str(v)[:40]!r}")
                return False
            try:
                v = float(v)
            except OverflowError:
                v = math.inf
            if not math.isfinite(v):
                self.reject("nan", origin, f"machine {mr.name!r}: event value {v!r}")
                return False
        text = d.get("text", "")
        if text is None:
            text = ""
        if not isinstance(text, str):
            self.reject("wrong type", origin, f"machine {mr.name!r}: event text is {type(text).__name__}")
            return False
        if mr.last_event_t is not None and t < mr.last_event_t:
            self.reject("time backwards", origin, f"machine {mr.name!r}: event at {t!r} s before {mr.last_event_t!r} s")
            return False
        e = Event(t, kind, v, text[:1000])
        self._apply_event(mr, e)
        if mr.sink is not None:
            try:
                mr.sink.write_event(e)
            except Exception as err:  # noqa: BLE001 - a sink failure must not stop ingest
                self._sink_error("mcap", err)
        return True

    def _apply_event(self, mr: MachineRuntime, e: Event) -> None:
        mr.last_event_t = e.t
        mr.events += 1
        try:
            mr.tracker.event(e)
        except Exception as err:  # noqa: BLE001
            mr.tracker_errors += 1
            log.error("machine %s: tracker.event failed: %s", mr.name, err)

    def _track(self, mr: MachineRuntime, s: Sample, live: bool) -> None:
        """The tracker part of accepting a sample (shared by live ingest and replay)."""
        mr.last_t[s.probe] = s.t
        if s.quality != "good":  # kept, not tracked (records.QUALITY)
            return
        try:
            upd = mr.tracker.update(s)
        except Exception as err:  # noqa: BLE001 - a tracker bug must not stop the daemon
            mr.tracker_errors += 1
            if live:
                self.reject_log("tracker error", mr.name, f"{s.probe} t={s.t!r}: {type(err).__name__}: {err}",
                                time.monotonic())
            return
        mr.tracked += 1
        if upd.estimate is not None:
            mr.estimate = upd.estimate
        prev = mr.state
        if upd.state is not None:
            mr.state = upd.state
        if not live:
            return
        alarms = list(upd.alarms)
        if not mr.tracker.has_alarms and prev is not None and upd.state is not None and upd.state != prev:
            alarms = [{"t": s.t, "kind": "state", "state": upd.state, "reason": f"{prev} -> {upd.state}"}]
        for a in alarms:
            self._alarm(mr, a, s.t)

    def _accept(self, mr: MachineRuntime, s: Sample) -> None:
        if mr.cfg.slow_roll:  # subtracted before tracking and recording (docs/daemon.md)
            s = compensate_sample(s, mr.cfg.slow_roll)
        mr.accepted += 1
        self._track(mr, s, live=True)
        now = time.time()
        lag = now - s.t
        mr.lag_s = lag
        mr.last_sample_wall = now
        self.lag.observe(lag)
        if mr.sink is not None:
            try:
                mr.sink.write_sample(s)
            except Exception as err:  # noqa: BLE001
                self._sink_error("mcap", err)
        if self.rerun is not None:
            self.rerun.sample(mr.name, s)

    def _alarm(self, mr: MachineRuntime, a: dict, t: float) -> None:
        mr.alarms += 1
        rec = {"schema": "spiralwatch.alarm/1", "machine": mr.name, "t": a.get("t", t), "kind": a.get("kind"),
               "state": a.get("state"), "probes": a.get("probes"), "reason": a.get("reason"),
               "raised_at": time.time()}
        rec.update({k: v for k, v in a.items() if k not in rec})
        rec = _finite(rec)
        log.warning("ALARM %s %s: %s (state %s)", mr.name, rec["kind"], rec["reason"], rec["state"])
        if self.alarm_file is not None:
            try:
                self.alarm_file.write(json.dumps(rec, allow_nan=False) + "\n")
                self.alarm_file.flush()
            except (OSError, ValueError) as err:
                self._sink_error("alarms", err)
        if mr.sink is not None:
            try:
                mr.sink.write_alarm(rec)
            except Exception as err:  # noqa: BLE001
                self._sink_error("mcap", err)
        if self.rerun is not None:
            try:
                self.rerun.text(mr.name, float(rec["t"]), f"{rec['kind']}: {rec['reason']} (state {rec['state']})")
            except Exception as err:  # noqa: BLE001
                self._sink_error("rerun", err)

    def _sink_error(self, sink: str, err: Exception) -> None:
        self.sink_errors += 1
        self.m_sink_err.inc((sink,))
        self.reject_log(f"{sink} sink error", sink, f"{type(err).__name__}: {err}", time.monotonic())

    # ------------------------------------------------------------------ checkpoint, replay

    def _machine_snapshot(self, mr: MachineRuntime, clean: bool) -> dict:
        return {
            "tracker": mr.tracker.to_dict(), "tracker_options": mr.cfg.tracker,
            "last_t": dict(mr.last_t), "last_event_t": mr.last_event_t, "state": mr.state,
            "accepted": mr.accepted,
            "replay_from": None if (clean or mr.sink is None or mr.sink.path is None) else mr.sink.path.name,
        }

    def _sources_snapshot(self) -> dict:
        out = {}
        for s in self.sources:
            st = s.checkpoint()
            if st is not None:
                out[s.key] = st
        return out

    def _head(self, clean: bool) -> dict:
        return {"schema": CHECKPOINT_SCHEMA, "written_at": time.time(), "clean": bool(clean), "pid": os.getpid()}

    def checkpoint_dict(self, clean: bool = False) -> dict:
        """The checkpoint as a dict (call after :meth:`flush_sinks`)."""
        return {**self._head(clean), "machines": {n: self._machine_snapshot(m, clean) for n, m in self.machines.items()},
                "sources": self._sources_snapshot()}

    def write_checkpoint(self, clean: bool = False) -> None:
        """Flush every sink, then write the checkpoint atomically (never ahead of the files)."""
        self.flush_sinks()
        write_json_atomic(self.config.checkpoint_dir / CHECKPOINT_NAME, self.checkpoint_dict(clean))
        self.checkpoints += 1
        self.last_checkpoint_mono = time.monotonic()

    async def write_checkpoint_async(self) -> None:
        """As :meth:`write_checkpoint`, without stalling ingest: a tracker state is
        10-400 kB of JSON, so machines are snapshotted and encoded one at a time with the
        loop free in between, an unchanged machine reuses its last encoding, and the
        write and fsyncs run in a worker thread.

        Consistency: the source positions are taken first; then each machine's sink is
        flushed right before its snapshot. A machine's snapshot therefore never holds a
        sample that is not in its files, and a tail offset never passes a sample that
        is not in the files either (it was processed before the positions were taken).
        """
        if self._ck_busy:
            return
        self._ck_busy = True
        try:
            sources = self._sources_snapshot()
            parts = []
            for name, mr in list(self.machines.items()):
                key = (mr.accepted, mr.events, mr.tracker_errors, None if mr.sink is None else str(mr.sink.path))
                cached = self._ck_cache.get(name)
                if cached is not None and cached[0] == key:
                    enc = cached[1]
                else:
                    if mr.sink is not None:
                        try:
                            mr.sink.flush()
                        except Exception as err:  # noqa: BLE001
                            self._sink_error("mcap", err)
                    enc = json.dumps(self._machine_snapshot(mr, False), separators=(",", ":"))
                    self._ck_cache[name] = (key, enc)
                    await asyncio.sleep(0)  # let ingest run between machines
                parts.append(json.dumps(name) + ":" + enc)
            head = json.dumps({**self._head(False), "sources": sources}, separators=(",", ":"))
            data = (head[:-1] + ',"machines":{' + ",".join(parts) + "}}").encode()
            await asyncio.to_thread(write_bytes_atomic, self.config.checkpoint_dir / CHECKPOINT_NAME, data)
            self.checkpoints += 1
            self.last_checkpoint_mono = time.monotonic()
        finally:
            self._ck_busy = False

    def flush_sinks(self) -> None:
        for mr in self.machines.values():
            if mr.sink is not None:
                try:
                    mr.sink.flush()
                except Exception as err:  # noqa: BLE001
                    self._sink_error("mcap", err)
        self.last_flush_mono = time.monotonic()

    def _restore(self, ck: dict | None) -> None:
        for mc in self.config.machines:
            tracker = None
            restored = False
            st = (ck or {}).get("machines", {}).get(mc.name)
            if st is not None:
                same = st.get("tracker_options") == mc.tracker and st.get("tracker", {}).get("class") == mc.tracker_class
                if same:
                    try:
                        tracker = TrackerAdapter.from_dict(st["tracker"])
                        restored = True
                    except Exception as err:  # noqa: BLE001 - an unreadable state: start afresh, say so
                        log.error("machine %s: tracker state in the checkpoint cannot be restored (%s); "
                                  "starting the tracker afresh", mc.name, err)
                else:
                    log.warning("machine %s: tracker options changed since the checkpoint; starting the tracker "
                                "afresh (the recorded samples are kept)", mc.name)
            if tracker is None:
                tracker = TrackerAdapter.create(mc.tracker_class, mc.tracker, mc.probes)
            mr = MachineRuntime(mc, self.limits, tracker)
            if st is not None:
                mr.last_t = {p: float(t) for p, t in (st.get("last_t") or {}).items() if p in mr.probes}
                mr.last_event_t = st.get("last_event_t")
                if restored:
                    mr.state = st.get("state")
                mr.replay_from = st.get("replay_from")
            self.machines[mc.name] = mr
        for name in (ck or {}).get("machines", {}):
            if name not in self.machines:
                log.warning("machine %s is in the checkpoint but not in the configuration: its state is dropped", name)
        self.source_state = dict((ck or {}).get("sources") or {})

    def _replay(self, mr: MachineRuntime, sink: RollingMcap) -> int:
        """Feed the tracker the samples recorded after the checkpoint (from the MCAP file
        current at the checkpoint onwards, newer than the checkpoint per probe)."""
        if not self.config.replay_on_start or mr.replay_from is None:
            return 0
        m = RollingMcap.PATTERN.search(mr.replay_from)
        first = int(m.group(1)) if m else 0
        files = [p for p in sink.files_on_disk() if int(RollingMcap.PATTERN.search(p.name).group(1)) >= first]
        if files and files[0].name != mr.replay_from:
            log.warning("machine %s: %s (current at the checkpoint) is missing; replaying the files after it",
                        mr.name, mr.replay_from)
        n = 0
        cut = dict(mr.last_t)
        cut_ev = mr.last_event_t
        for p in files:
            counter = ReadCounter(str(p))
            try:
                for topic, _t, obj in iter_messages(p, probes=mr.cfg.probes, report=counter):
                    if topic == TOPIC_VECTORS:
                        if obj.t <= cut.get(obj.probe, -math.inf):
                            continue
                        self._track(mr, obj, live=False)
                        mr.validator.check(obj.t, obj.probe, obj.amplitude_um_pp, obj.phase_lag_deg,
                                           obj.speed_rpm, obj.quality, "")
                        n += 1
                    elif topic == TOPIC_EVENTS:
                        if cut_ev is not None and obj.t <= cut_ev:
                            continue
                        self._apply_event(mr, obj)
            except SpiralwatchError as err:
                log.error("machine %s: cannot replay %s: %s", mr.name, p.name, err)
        if n:
            log.info("machine %s: replayed %d samples recorded after the checkpoint", mr.name, n)
        return n

    def _recover_files(self, sink: RollingMcap) -> None:
        """Rewrite the machine's footerless files (a kill) into valid MCAP, in place."""
        for p in sink.files_on_disk():
            try:
                with open(p, "rb") as f:
                    f.seek(0, os.SEEK_END)
                    size = f.tell()
                    f.seek(max(0, size - 8))
                    tail = f.read(8)
            except OSError:
                continue
            if tail == b"\x89MCAP0\r\n" and size > 16:
                continue
            tmp = p.with_name(f".{p.name}.recovered.tmp")
            try:
                rep = recover_mcap(p, tmp)
                os.replace(tmp, p)
                log.info("recovered %s: %d messages kept (%s)", p.name, rep.accepted, rep.lost or "complete")
            except Exception as err:  # noqa: BLE001 - keep the original, it is still salvageable
                log.error("could not recover %s: %s (the file is kept as it is)", p.name, err)
                try:
                    tmp.unlink()
                except OSError:
                    pass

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
        ck = read_checkpoint(cfg.checkpoint_dir)
        self._restore(ck)
        for mr in self.machines.values():
            if cfg.mcap is not None:
                sink = RollingMcap(cfg.mcap, mr.cfg)
                if ck is not None:
                    self.replayed += self._replay(mr, sink)
                if cfg.mcap.recover_on_start:
                    self._recover_files(sink)
                sink.open()
                mr.sink = sink
            mr.resume_t = dict(mr.last_t)
        if cfg.alarms_path is not None:
            cfg.alarms_path.parent.mkdir(parents=True, exist_ok=True)
            self.alarm_file = open(cfg.alarms_path, "a", encoding="utf-8")
        if cfg.rerun is not None:
            try:
                self.rerun = RerunSink(cfg.rerun)
            except Exception as err:  # noqa: BLE001 - the live view is optional
                log.error("rerun sink disabled: %s", err)
        from monitor.apps.daemon import sources as _sources

        self.sources = _sources.build_sources(self)
        for s in self.sources:
            st = self.source_state.get(s.key)
            if st is not None:
                s.restore(st)
        self.write_checkpoint()
        if cfg.http is not None:
            self.http = HttpServer(cfg.http.host, cfg.http.port, self.health, self.metrics.render)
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
                       asyncio.create_task(self._timer(), name="timer")]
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
            items, origin, recv, ack = await q.get()
            self.loop_beat = time.monotonic()
            for d in items:
                self.process(d, origin, recv)
            self.queued -= len(items)
            if ack is not None:
                try:
                    ack()
                except Exception as err:  # noqa: BLE001
                    log.error("source acknowledgement failed: %s", err)
            q.task_done()
            n_since_yield += len(items)
            if n_since_yield >= 2000 or q.empty():
                n_since_yield = 0
                await asyncio.sleep(0)  # let sources, timers and HTTP run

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
        consume, timer = self._tasks
        timer.cancel()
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
            items, origin, recv, ack = self.queue.get_nowait()
            for d in items:
                self.process(d, origin, recv)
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
            write_json_atomic(self.config.checkpoint_dir / CHECKPOINT_NAME, self.checkpoint_dict(clean=True))
            self.checkpoints += 1
        except OSError as err:
            log.error("final checkpoint failed: %s", err)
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
