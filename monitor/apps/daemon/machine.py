"""One monitored machine inside the daemon: its tracker, rate limit, counters and recording."""

from __future__ import annotations

import math
import time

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
        self.validator = SampleValidator(self.counter, cfg.probes)
        self.tracker = tracker
        self.last_t: dict[str, float] = {}  # probe -> last accepted sample time
        self.resume_t: dict[str, float] = {}  # probe -> last time recorded before this run
        self.last_event_t: float | None = None
        self.state: str | None = None
        self.estimate = None  # the tracker's last estimate object
        self.bucket = TokenBucket(limits.machine_rate, limits.machine_burst, time.monotonic())
        self.sink: RollingMcap | None = None
        self.replay_from: str | None = None  # first file with samples newer than the checkpoint
        self.accepted = 0
        self.events = 0
        self.alarms = 0
        self.tracker_errors = 0
        self.tracked = 0
        self.lag_s = math.nan
        self.last_sample_wall = None
