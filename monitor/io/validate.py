"""Validation of input samples, shared by every reader and the daemon: what is rejected, and the counts by reason."""

from __future__ import annotations

import math
from collections import deque

from monitor.io.records import QUALITY, ReadReport

MAX_AMPLITUDE_UM_PP = 10000.0
"""Largest 1x amplitude accepted (um pp): 10 mm, beyond any bearing clearance."""

MAX_SPEED_RPM = 100000.0
"""Largest speed accepted (rpm)."""

MAX_ABS_TIME_S = 1e11
"""Largest |time| accepted (s since the epoch, or since the start of a relative
recording): about year 5100, well inside what datetime and MCAP's ns can hold."""


class ReadCounter:
    """Mutable tally of a read: accepted samples, rejects by reason with examples,
    messages per topic, truncation. :meth:`report` freezes it into a ReadReport."""

    MAX_EXAMPLES = 5

    def __init__(self, source: str = ""):
        self.source = str(source)
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self.examples: dict[str, list[str]] = {}
        self.truncated = False
        self.lost = ""
        self.topics: dict[str, int] = {}
        self.messages = 0

    def accept(self, n: int = 1) -> None:
        self.accepted += n

    def reject(self, reason: str, where: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        ex = self.examples.setdefault(reason, [])
        if len(ex) < self.MAX_EXAMPLES:
            ex.append(where)

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())

    def report(self) -> ReadReport:
        return ReadReport(source=self.source, accepted=self.accepted, rejected=dict(self.rejected),
                          examples={k: list(v) for k, v in self.examples.items()},
                          truncated=self.truncated, lost=self.lost)


class SampleValidator:
    """The validation rules of docs/data-contract.md, applied in file order.

    Reasons: "nan" (a non-finite time, amplitude, phase or speed), "time out of range"
    (|t| > MAX_ABS_TIME_S), "negative amplitude", "amplitude too large"
    (> ``max_amplitude_um_pp``), "phase out of range" (outside [0, 360)), "negative
    speed", "speed too large" (> ``max_speed_rpm``), "unknown quality",
    "unknown probe" (only when a probe list is known), "duplicate" (the same sample
    again), "time backwards" (earlier than the last accepted sample of that probe),
    "duplicate time" (same time as the last accepted sample of that probe, other values).
    """

    WINDOW = 64  # per probe: recent samples remembered to tell duplicates from backward steps

    def __init__(self, counter: ReadCounter, probes=None, *, max_amplitude_um_pp: float = MAX_AMPLITUDE_UM_PP,
                 max_speed_rpm: float = MAX_SPEED_RPM):
        self.counter = counter
        self.max_amplitude_um_pp = float(max_amplitude_um_pp)
        self.max_speed_rpm = float(max_speed_rpm)
        self.probes = None if probes is None else frozenset(probes)
        self._last: dict[str, float] = {}
        self._recent: dict[str, tuple[deque, set]] = {}

    def set_probes(self, probes) -> None:
        names = frozenset(probes)
        self.probes = names or None

    def value_reason(self, t, a, phi, speed, quality):
        """The reason a sample's values alone are invalid (no state), or None."""
        if not (math.isfinite(t) and math.isfinite(a) and math.isfinite(phi) and math.isfinite(speed)):
            return "nan"
        if abs(t) > MAX_ABS_TIME_S:
            return "time out of range"
        if a < 0:
            return "negative amplitude"
        if a > self.max_amplitude_um_pp:
            return "amplitude too large"
        if not 0.0 <= phi < 360.0:
            return "phase out of range"
        if speed < 0:
            return "negative speed"
        if speed > self.max_speed_rpm:
            return "speed too large"
        if quality not in QUALITY:
            return "unknown quality"
        return None

    def reason(self, t, probe, a, phi, speed, quality):
        """The reason the sample is rejected (module docstring's order), or None."""
        why = self.value_reason(t, a, phi, speed, quality)
        if why is not None:
            return why
        if self.probes is not None and probe not in self.probes:
            return "unknown probe"
        key = (t, a, phi, speed, quality)
        rec = self._recent.get(probe)
        if rec is not None and key in rec[1]:
            return "duplicate"
        last = self._last.get(probe)
        if last is not None:
            if t < last:
                return "time backwards"
            if t == last:
                return "duplicate time"
        return None

    def check(self, t, probe, a, phi, speed, quality, where: str) -> bool:
        """True (and counted accepted) when the sample passes; else counted rejected."""
        r = self.reason(t, probe, a, phi, speed, quality)
        if r is not None:
            self.counter.reject(r, where)
            return False
        self.record(t, probe, a, phi, speed, quality)
        return True

    def record(self, t, probe, a, phi, speed, quality) -> None:
        """Count a sample that passed :meth:`reason` as accepted and remember it."""
        self.counter.accept()
        self._last[probe] = t
        rec = self._recent.get(probe)
        if rec is None:
            rec = self._recent[probe] = (deque(), set())
        key = (t, a, phi, speed, quality)
        rec[0].append(key)
        rec[1].add(key)
        if len(rec[0]) > self.WINDOW:
            rec[1].discard(rec[0].popleft())
