"""The tracker behind the daemon: any class with the SpiralTracker API, loaded by its 'module:Class' path, wrapped in a small adapter."""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass

from monitor.apps.daemon.errors import DaemonConfigError
from monitor.io.records import Event, Sample

DEFAULT_TRACKER = "monitor.tracking.tracker:SpiralTracker"


def _import_object(spec: str):
    mod, _, attr = spec.partition(":")
    if not mod or not attr:
        raise DaemonConfigError(f"tracker_class {spec!r}: use 'package.module:ClassName'")
    try:
        module = importlib.import_module(mod)
    except ImportError as err:
        raise DaemonConfigError(f"tracker_class {spec!r}: cannot import {mod!r} ({err})") from err
    try:
        return module, getattr(module, attr)
    except AttributeError:
        raise DaemonConfigError(f"tracker_class {spec!r}: module {mod!r} has no {attr!r}") from None


@dataclass(frozen=True)
class TrackerUpdate:
    """What one tracker update tells the daemon: the state after it (None before the
    tracker has an estimate), the estimate object as the tracker returned it (converted
    with ``to_dict()`` only when needed: it costs more than the update) and the new
    alarms (dicts)."""

    state: str | None
    estimate: object
    alarms: tuple


def _as_dict(obj) -> dict:
    if isinstance(obj, dict):
        return dict(obj)
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    return {"kind": "alarm", "reason": str(obj)}


class TrackerAdapter:
    """The daemon's view of a tracker, so that any tracker with the contract below works
    (the real :class:`monitor.tracking.tracker.SpiralTracker` or a test double).

    Contract: ``update(sample)`` returns an estimate (with ``.state`` and ``to_dict()``)
    or None, or a pair ``(estimate, alarms)``; new alarms come from ``pop_alarms()``
    when the tracker has it, else from the growth of its ``alarms`` sequence;
    ``to_dict()`` / ``cls.from_dict(d)`` are an exact, JSON-serialisable round trip;
    ``event(e)`` (optional) takes a :class:`~monitor.io.records.Event`.

    Construction: when the tracker's module defines ``TrackerConfig`` (with
    ``from_dict``), the tracker is ``cls(TrackerConfig.from_dict({"probes": probes,
    **options}))``; otherwise ``cls(**options)``.
    """

    def __init__(self, tracker, cls_path: str = DEFAULT_TRACKER):
        self.tracker = tracker
        self.cls_path = cls_path
        self._pop = getattr(tracker, "pop_alarms", None)
        self.has_alarms = self._pop is not None or hasattr(tracker, "alarms")
        self._n_alarms = 0
        self._event = getattr(tracker, "event", None)

    @classmethod
    def _resolve(cls, cls_path: str):
        module, klass = _import_object(cls_path)
        return module, klass

    @classmethod
    def create(cls, cls_path: str, options: dict, probes=()) -> "TrackerAdapter":
        module, klass = cls._resolve(cls_path)
        conf_cls = getattr(module, "TrackerConfig", None)
        if conf_cls is not None and hasattr(conf_cls, "from_dict"):
            opts = dict(options)
            opts.setdefault("probes", list(probes))
            tracker = klass(conf_cls.from_dict(opts))
        else:
            tracker = klass(**options)
        return cls(tracker, cls_path)

    @classmethod
    def from_dict(cls, d: dict) -> "TrackerAdapter":
        _module, klass = cls._resolve(d["class"])
        ad = cls(klass.from_dict(d["state"]), d["class"])
        ad._n_alarms = int(d.get("n_alarms", 0))
        return ad

    def to_dict(self) -> dict:
        return {"class": self.cls_path, "state": self.tracker.to_dict(), "n_alarms": self._n_alarms}

    def _alarms(self):
        if self._pop is not None:
            return self._pop()
        seq = getattr(self.tracker, "alarms", None)
        if seq is None:
            return ()
        seq = list(seq)
        new = seq[self._n_alarms:] if len(seq) >= self._n_alarms else seq
        self._n_alarms = len(seq)
        return new

    def update(self, sample: Sample) -> TrackerUpdate:
        ret = self.tracker.update(sample)
        alarms = None
        if isinstance(ret, tuple) and len(ret) == 2:
            ret, alarms = ret
        new = list(alarms) if alarms is not None else list(self._alarms())
        state = None
        if ret is not None:
            state = ret.get("state") if isinstance(ret, dict) else getattr(ret, "state", None)
        return TrackerUpdate(state, ret, tuple(_as_dict(a) for a in new) if new else ())

    def event(self, e: Event) -> None:
        if self._event is not None:
            self._event(e)
