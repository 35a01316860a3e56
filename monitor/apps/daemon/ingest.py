"""Validation and ingest of the daemon's inputs: one input dict (a TCP line, a paired
OPC UA update, a tailed row) becomes an accepted sample or event, or a counted reject
with its reason (docs/daemon.md, "Validation: reasons"); accepted samples go to the
machine's tracker and sinks, the tracker's alarms to every alarm sink.

:class:`Ingest` is a mixin of :class:`monitor.apps.daemon.core.Daemon` (it uses the
daemon's ``machines``, ``limits``, ``reject``, sinks and lag summary).
"""

from __future__ import annotations

import json
import logging
import math
import time
from datetime import datetime, timezone

from monitor.apps.daemon.machine import MachineRuntime
from monitor.apps.daemon.outputs import _finite
from monitor.extract.slowroll import compensate_sample
from monitor.io.records import EVENT_KINDS, Event, Sample

log = logging.getLogger("spiralwatch.daemon")

_MIN_T = 0.0
_MAX_T = 1.8e10  # MCAP log times: uint64 ns

#: every reason a daemon counts a reject under (docs/daemon.md explains each)
REJECT_REASONS = (
    "invalid json", "not an object", "line too long", "missing field", "wrong type", "unknown machine",
    "unknown probe", "bad time", "nan", "negative amplitude", "amplitude too large", "phase out of range",
    "negative speed", "speed too large", "unknown quality", "time out of range", "future",
    "time backwards", "duplicate", "duplicate time", "already recorded", "unknown event kind", "flood",
    "overload", "unpaired", "bad status", "too many connections", "evicted", "idle timeout", "line timeout",
    "http request", "unauthorized", "malformed row", "malformed message", "internal error",
)

#: rejects that say the sender's clock is wrong (they raise the data-quality alarm)
TIME_REJECTS = frozenset({"future", "time backwards", "time out of range"})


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


class Ingest:
    """Validation, tracking and alarms of the daemon (a mixin of Daemon)."""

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
        if mr.deferred is not None:  # its tracker is being checkpointed: processed right after, in order
            mr.deferred.append((d, origin, recv, self._batch_source))
            return None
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
            self._time_reject(mr, "time out of range", origin, f"machine {name!r}: t = {t!r} s")
            return False
        if t > time.time() + self.limits.max_future_s:
            self._time_reject(mr, "future", origin, f"machine {name!r}: t = {t!r} s is more than "
                              f"{self.limits.max_future_s:g} s ahead of the daemon's clock")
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
        if phi == 360.0:  # the same angle as 0 (plant systems report 0..360 inclusive)
            phi = 0.0
        why = mr.validator.value_reason(t, a, phi, speed, q)  # with the daemon's [limits]
        if why is None:
            rt = mr.resume_t.get(probe)
            why = "already recorded" if rt is not None and t <= rt else mr.validator.reason(t, probe, a, phi, speed, q)
        if why is not None:
            self._time_reject(mr, why, origin, f"{name}/{probe}: t={t!r} A={a!r} phi={phi!r} rpm={speed!r} q={q!r}")
            return False
        mr.validator.record(t, probe, a, phi, speed, q)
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
        why = None
        if (t, kind) in mr.recent_events:
            why = "duplicate"
        elif mr.resume_event_t is not None and t <= mr.resume_event_t:
            why = "already recorded"
        elif mr.last_event_t is not None and t < mr.last_event_t:
            why = "time backwards"
        if why is not None:
            self._time_reject(mr, why, origin, f"machine {mr.name!r}: event {kind} at {t!r} s "
                              f"(last event at {mr.last_event_t!r} s)")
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
        mr.note_event(e.t, e.kind)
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
        if self.rerun is not None and upd.estimate is not None:
            self.rerun.estimate(mr.name, upd.estimate)
        if self.results is not None:  # results onto NATS (docs/fleet.md)
            if upd.estimate is not None:
                self.results.result(mr.name, "estimate", upd.estimate, s.t)
            if upd.state is not None and upd.state != prev:
                self.results.result(mr.name, "state", {"t": s.t, "state": upd.state, "previous": prev or ""}, s.t)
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
            try:
                self.rerun.sample(mr.name, s)
            except Exception as err:  # noqa: BLE001 - the live view is optional
                self._sink_error("rerun", err)

    def _alarm(self, mr: MachineRuntime, a: dict, t: float) -> None:
        mr.alarms += 1
        rec = {"schema": "spiralwatch.alarm/1", "machine": mr.name, "t": a.get("t", t), "kind": a.get("kind"),
               "state": a.get("state"), "probes": a.get("probes"), "reason": a.get("reason"),
               "raised_at": time.time()}
        rec.update({k: v for k, v in a.items() if k not in rec})
        rec = _finite(rec)
        key = (rec["t"], rec["kind"])
        if key in mr.alarms_seen:  # raised before a kill -9 and raised again by the resend
            return
        mr.alarms_seen.add(key)
        log.warning("ALARM %s %s: %s (state %s)", mr.name, rec["kind"], rec["reason"], rec["state"])
        if self.alarm_file is not None:
            try:
                self.alarm_file.write(json.dumps(rec, allow_nan=False) + "\n")
                self.alarm_file.flush()
            except (OSError, ValueError) as err:
                self._sink_error("alarms", err)
        if mr.sink is not None:
            try:
                mr.sink.write_alarm({k: v for k, v in rec.items() if k != "schema"})  # the MCAP schema is versioned
            except Exception as err:  # noqa: BLE001
                self._sink_error("mcap", err)
        if self.results is not None:
            self.results.result(mr.name, "alarm", rec, rec["t"])
        if self.rerun is not None:
            try:
                self.rerun.alarm(mr.name, rec)
            except Exception as err:  # noqa: BLE001
                self._sink_error("rerun", err)

    def _time_reject(self, mr: MachineRuntime, reason: str, origin: str, detail: str) -> None:
        """Count a reject; a time reject ("future", "time backwards", "time out of range")
        also counts towards the machine's data-quality alarm: ``time_alarm_rejects`` of them
        within ``time_alarm_window_s`` raise one (at most one per window)."""
        self.reject(reason, origin, detail)
        if reason not in TIME_REJECTS:
            return
        lim = self.limits
        now = time.monotonic()
        w = mr.time_rejects
        w.append((now, reason))
        while w and now - w[0][0] > lim.time_alarm_window_s:
            w.popleft()
        if len(w) >= lim.time_alarm_rejects and (mr.time_alarm_mono is None
                                                  or now - mr.time_alarm_mono > lim.time_alarm_window_s):
            mr.time_alarm_mono = now
            counts = {}
            for _t, r in w:
                counts[r] = counts.get(r, 0) + 1
            what = ", ".join(f"{r}: {n}" for r, n in sorted(counts.items()))
            self._alarm(mr, {"t": time.time(), "kind": "data quality", "state": mr.state, "probes": [],
                             "reason": f"{len(w)} samples rejected for their time in {lim.time_alarm_window_s:g} s "
                             f"({what}); check the clock of the sender ({origin})"}, time.time())
