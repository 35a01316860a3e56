"""One monitored machine inside the daemon: its tracker, rate limit, counters and recording."""

from __future__ import annotations

import math
import time
from collections import deque

from monitor.apps.daemon.adapter import TrackerAdapter
from monitor.apps.daemon.config import Limits, MachineConfig
from monitor.apps.daemon.outputs import RollingMcap
from monitor.apps.daemon.ratelimit import TokenBucket
from monitor.io.mcapfile import ReadCounter, SampleValidator


class MachineRuntime:
    """State of one machine in a running daemon."""

    def __init__(self, cfg: MachineConfig, limits: Limits, tracker: TrackerAdapter):
        self.cfg = cfg
        self.name = cfg.name
        self.probes = frozenset(cfg.probes)
        self.counter = ReadCounter(cfg.name)
        self.validator = SampleValidator(self.counter, cfg.probes, max_amplitude_um_pp=limits.max_amplitude_um_pp,
                                         max_speed_rpm=limits.max_speed_rpm)
        self.tracker = tracker
        self.last_t: dict[str, float] = {}  # probe -> last accepted sample time
        self.resume_t: dict[str, float] = {}  # probe -> last time recorded before this run
        self.last_event_t: float | None = None
        self.resume_event_t: float | None = None  # last event time recorded before this run
        self._event_order: deque = deque()
        self.recent_events: set = set()  # (t, kind) of the last RECENT_EVENTS events: a resend is "duplicate"
        self.state: str | None = None
        self.estimate = None  # the tracker's last estimate object
        self.bucket = TokenBucket(limits.machine_rate, limits.machine_burst, time.monotonic())
        self.sink: RollingMcap | None = None
        self.restored_clean = False  # tracker restored from its checkpoint file, nothing replayed since
        self.replay_from: str | None = None  # first file with samples newer than the checkpoint
        self.accepted = 0
        self.events = 0
        self.alarms = 0
        self.tracker_errors = 0
        self.tracked = 0
        self.lag_s = math.nan
        self.last_sample_wall = None
        self.deferred: list | None = None  # inputs held while the tracker is being checkpointed
        self.time_rejects: deque = deque()  # (monotonic time, reason) of recent time rejects
        self.time_alarm_mono: float | None = None
        self.alarms_seen: set = set()  # (t, kind) of the alarms raised (and of the alarm file at start)

    RECENT_EVENTS = 256

    def note_event(self, t: float, kind: str) -> None:
        """Remember an accepted (or replayed) event: its time is the machine's event time mark."""
        self.last_event_t = t if self.last_event_t is None else max(self.last_event_t, t)
        key = (t, kind)
        if key not in self.recent_events:
            self.recent_events.add(key)
            self._event_order.append(key)
            if len(self._event_order) > self.RECENT_EVENTS:
                self.recent_events.discard(self._event_order.popleft())

    def events_state(self) -> list:
        return [list(k) for k in self._event_order]
