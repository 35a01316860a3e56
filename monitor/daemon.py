"""The live daemon: ingest 1x samples from the plant, track them, record them, alarm.

One asyncio event loop runs everything (docs/daemon.md has the configuration and the
operating rules)::

    sources (TCP JSON lines, OPC UA, tailed CSV/MCAP)          monitor/sources.py
        -> submit(batch)  --bounded queue-->  consumer:
             validate (reasons counted)  -> per-machine tracker (TrackerAdapter)
                                         -> rolling MCAP per machine, rerun, alarms
    timers: flush every flush_interval_s; checkpoint every checkpoint_interval_s
    HTTP: /healthz, /metrics                                     monitor/health.py

Durability (what ``kill -9`` may cost): accepted samples reach the operating system when
the MCAP sinks flush (every ``flush_interval_s``, closing the current chunk), so a kill
loses at most the samples accepted since the last flush; the file it leaves has no
footer but every chunk in it is complete (io_mcap's readers salvage it, the daemon
itself rewrites it with :func:`~monitor.io_mcap.recover_mcap` when it starts again).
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
import dataclasses
import errno
import fcntl
import importlib
import json
import logging
import math
import os
import re
import signal
import time
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from model.errors import SpiralwatchError
from monitor.health import HttpServer, Metrics, rss_bytes
from monitor.io_mcap import McapSink, ReadCounter, SampleValidator, iter_messages, recover_mcap
from monitor.records import EVENT_KINDS, QUALITY, TOPIC_EVENTS, TOPIC_VECTORS, Event, Metadata, ProbeInfo, Sample

__all__ = ["Daemon", "DaemonConfig", "DaemonConfigError", "TrackerAdapter", "load_config", "parse_config",
           "write_json_atomic", "read_checkpoint", "REJECT_REASONS", "STATES"]

log = logging.getLogger("spiralwatch.daemon")

STATES = ("steady", "rotation suspected", "spiral confirmed")
CHECKPOINT_SCHEMA = "spiralwatch.daemon.checkpoint/1"
CHECKPOINT_NAME = "checkpoint.json"
RUNTIME_NAME = "daemon.json"
LOCK_NAME = "daemon.lock"
TOPIC_ALARMS = "/spiral/alarms"
ALARM_SCHEMA = {
    "title": "spiralwatch.Alarm",
    "description": "A tracker alarm (state change, step, limit) as the daemon raised it; see docs/daemon.md.",
    "type": "object",
    "properties": {"t": {"type": "number"}, "machine": {"type": "string"}, "kind": {"type": "string"},
                   "state": {"type": ["string", "null"]}},
    "required": ["t", "machine", "kind"],
}
DEFAULT_TRACKER = "monitor.tracker:SpiralTracker"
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


class DaemonConfigError(SpiralwatchError, ValueError):
    """The daemon configuration (DAEMON.toml) is invalid; the message names file, table and key."""


class DaemonError(SpiralwatchError, RuntimeError):
    """The daemon cannot run (checkpoint dir locked by another daemon, unreadable checkpoint)."""


# =========================================================================== configuration

_REQUIRED = object()


@dataclass(frozen=True)
class Limits:
    """Input validation bounds and rate limits (``[limits]``)."""

    max_amplitude_um_pp: float = 10000.0
    max_speed_rpm: float = 100000.0
    max_future_s: float = 300.0
    min_time_s: float = 946684800.0  # 2000-01-01: older sample times are "time out of range"
    max_line_bytes: int = 4096
    max_connections: int = 64
    connection_rate: float = 5000.0  # lines/s per TCP connection (0: unlimited)
    connection_burst: float = 20000.0
    machine_rate: float = 1000.0  # samples+events/s per machine (0: unlimited)
    machine_burst: float = 5000.0
    queue_batches: int = 1024
    reject_log_interval_s: float = 10.0
    reject_log_burst: int = 5


@dataclass(frozen=True)
class MachineConfig:
    """One ``[[machine]]``: name, machine file, the probes accepted, tracker options."""

    name: str
    machine_file: str | None
    probes: tuple
    probe_info: tuple  # ProbeInfo of the probes (machine-file geometry when known)
    tracker: dict
    tracker_class: str = DEFAULT_TRACKER


@dataclass(frozen=True)
class TcpConfig:
    host: str = "127.0.0.1"
    port: int = 7878


@dataclass(frozen=True)
class OpcuaProbe:
    machine: str
    probe: str
    amplitude: str
    phase: str
    speed: str | None = None
    speed_rpm: float | None = None  # fixed speed when there is no speed node


@dataclass(frozen=True)
class OpcuaConfig:
    url: str
    probes: tuple  # of OpcuaProbe
    publishing_interval_ms: float = 100.0
    pair_tolerance_s: float = 0.0
    pair_timeout_s: float = 10.0
    reconnect_s: float = 5.0
    timeout_s: float = 4.0
    queue_size: int = 100  # monitored-item queue: updates kept between two publishes


@dataclass(frozen=True)
class TailConfig:
    path: Path
    machine: str
    format: str = "auto"  # "csv" or "mcap" (auto: by extension)
    poll_interval_s: float = 0.5
    start: str = "beginning"  # or "end"
    speed_rpm: float | None = None  # CSV without a speed column
    max_read_bytes: int = 4 << 20


@dataclass(frozen=True)
class McapConfig:
    dir: Path
    compression: str = "zstd"
    chunk_size: int = 256 << 10
    roll_size_mb: float = 64.0
    roll_interval_s: float = 3600.0
    fsync: bool = False
    recover_on_start: bool = True


@dataclass(frozen=True)
class RerunConfig:
    url: str
    application_id: str = "spiralwatch"
    interval_s: float = 0.5


@dataclass(frozen=True)
class HttpConfig:
    host: str = "127.0.0.1"
    port: int = 9108


@dataclass(frozen=True)
class DaemonConfig:
    """The whole daemon configuration (:func:`load_config`)."""

    source: str
    machines: tuple
    checkpoint_dir: Path
    checkpoint_interval_s: float = 30.0
    flush_interval_s: float = 1.0
    replay_on_start: bool = True
    log_level: str = "info"
    limits: Limits = field(default_factory=Limits)
    tcp: TcpConfig | None = None
    opcua: tuple = ()
    tail: tuple = ()
    mcap: McapConfig | None = None
    rerun: RerunConfig | None = None
    alarms_path: Path | None = None
    http: HttpConfig | None = None

    def machine(self, name: str) -> MachineConfig:
        for m in self.machines:
            if m.name == name:
                return m
        raise KeyError(name)


def _fail(where: str, msg: str):
    raise DaemonConfigError(f"{where}: {msg}")


def _check_keys(d, where: str, known):
    if not isinstance(d, dict):
        _fail(where, f"must be a table, not {type(d).__name__}")
    unknown = sorted(set(d) - set(known))
    if unknown:
        _fail(where, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")


def _get(d, key, where, kind, default=_REQUIRED, *, lo=None, gt=None, choices=None):
    if key not in d:
        if default is _REQUIRED:
            _fail(where, f"missing required key {key!r}")
        return default
    v = d[key]
    what = f"{key} = {v!r}"
    if kind == "str":
        if not isinstance(v, str) or not v.strip():
            _fail(where, f"{what} must be a non-empty string")
        if choices is not None and v not in choices:
            _fail(where, f"{what} must be one of {', '.join(repr(c) for c in choices)}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            _fail(where, f"{what} must be true or false")
        return v
    if kind in ("float", "int"):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind == "int" and not isinstance(v, int)):
            _fail(where, f"{what} must be {'a whole number' if kind == 'int' else 'a number'}")
        if not math.isfinite(v):
            _fail(where, f"{what} must be finite")
        if lo is not None and v < lo:
            _fail(where, f"{what} must be >= {lo:g}")
        if gt is not None and not v > gt:
            _fail(where, f"{what} must be > {gt:g}")
        return float(v) if kind == "float" else int(v)
    if kind == "strlist":
        if not isinstance(v, list) or not v or any(not isinstance(s, str) or not s.strip() for s in v):
            _fail(where, f"{what} must be a non-empty list of non-empty strings")
        dup = sorted({s for s in v if v.count(s) > 1})
        if dup:
            _fail(where, f"{key}: {dup[0]!r} listed twice")
        return tuple(v)
    if kind == "table":
        if not isinstance(v, dict):
            _fail(where, f"{key} must be a table")
        return v
    if kind == "tables":
        if isinstance(v, dict):
            v = [v]
        if not isinstance(v, list) or any(not isinstance(x, dict) for x in v):
            _fail(where, f"{key} must be an array of tables ([[{key}]])")
        return v
    raise AssertionError(kind)  # pragma: no cover - programming error


def _path(base: Path, text: str) -> Path:
    p = Path(os.path.expanduser(text))
    return p if p.is_absolute() else (base / p)


def _port(d, where, default):
    p = _get(d, "port", where, "int", default, lo=0)
    if p > 65535:
        _fail(where, f"port = {p} must be <= 65535 (0: any free port)")
    return p


def _host(d, where):
    h = _get(d, "host", where, "str", "127.0.0.1")
    return h


def _machine_probes(spec: str, base: Path, where: str):
    """(name, ProbeInfo tuple) of a machine file (shipped name or path)."""
    import model

    cand = _path(base, spec)
    target = str(cand) if cand.exists() else spec
    try:
        system = model.load_machine(target)
    except SpiralwatchError as err:
        _fail(where, f"machine_file = {spec!r}: {err}")
    except OSError as err:
        _fail(where, f"machine_file = {spec!r}: {err}")
    infos = tuple(ProbeInfo(p.name, z_m=float(p.z), angle_deg=float(p.angle_deg), kind=str(p.kind))
                  for p in system.probes)
    return system.name, infos


def _tracker_check(cls_path: str, options: dict, probes: tuple, where: str):
    try:
        TrackerAdapter.create(cls_path, options, probes)
    except DaemonConfigError:
        raise
    except (SpiralwatchError, TypeError, ValueError) as err:
        _fail(where, f"tracker options rejected by {cls_path}: {err}")


def _parse_machine(d, i, base: Path, src: str):
    where = f"{src}, [[machine]] #{i + 1}"
    _check_keys(d, where, {"name", "machine_file", "probes", "tracker", "tracker_class"})
    name = _get(d, "name", where, "str")
    where = f"{src}, [[machine]] #{i + 1} {name!r}"
    mfile = _get(d, "machine_file", where, "str", None)
    probes = _get(d, "probes", where, "strlist", None)
    infos = ()
    if mfile is not None:
        _mname, infos = _machine_probes(mfile, base, where)
        known = [p.name for p in infos]
        if probes is None:
            if not known:
                _fail(where, f"machine_file {mfile!r} declares no probes; list them in probes = [...]")
            probes = tuple(known)
        else:
            bad = [p for p in probes if p not in known]
            if bad:
                _fail(where, f"probe {bad[0]!r} is not a probe of {mfile!r} (its probes: {', '.join(known) or 'none'})")
            infos = tuple(p for p in infos if p.name in probes)
    elif probes is None:
        _fail(where, "give machine_file (shipped name or path) or probes = [...]")
    if not infos:
        infos = tuple(ProbeInfo(p) for p in probes)
    tracker = dict(_get(d, "tracker", where, "table", {}))
    cls_path = _get(d, "tracker_class", where, "str", DEFAULT_TRACKER)
    _tracker_check(cls_path, tracker, probes, where + ", [machine.tracker]")
    return MachineConfig(name=name, machine_file=mfile, probes=tuple(probes), probe_info=infos, tracker=tracker,
                         tracker_class=cls_path)


def parse_config(data: dict, *, base: Path | str = ".", source: str = "<config>") -> DaemonConfig:
    """A :class:`DaemonConfig` from the parsed TOML ``data``; relative paths are resolved
    against ``base`` (the directory of the config file). Raises DaemonConfigError."""
    base = Path(base)
    src = source
    _check_keys(data, src, {"daemon", "limits", "machine", "sources", "sinks"})
    dm = _get(data, "daemon", src, "table", {})
    w = f"{src}, [daemon]"
    _check_keys(dm, w, {"checkpoint_dir", "checkpoint_interval_s", "flush_interval_s", "replay_on_start",
                        "log_level"})
    ck_dir = _path(base, _get(dm, "checkpoint_dir", w, "str", "state"))
    ck_int = _get(dm, "checkpoint_interval_s", w, "float", 30.0, gt=0)
    fl_int = _get(dm, "flush_interval_s", w, "float", 1.0, gt=0)
    replay = _get(dm, "replay_on_start", w, "bool", True)
    level = _get(dm, "log_level", w, "str", "info", choices=("debug", "info", "warning", "error"))

    lm = _get(data, "limits", src, "table", {})
    w = f"{src}, [limits]"
    lfields = {f.name: f for f in dataclasses.fields(Limits)}
    _check_keys(lm, w, lfields)
    lim = {}
    for k, f in lfields.items():
        kind = "int" if f.type in ("int", int) else "float"
        lim[k] = _get(lm, k, w, kind, f.default, lo=0)
    for k in ("max_line_bytes", "max_connections", "queue_batches"):
        if lim[k] < 1:
            _fail(w, f"{k} = {lim[k]} must be >= 1")
    limits = Limits(**lim)

    machines = [_parse_machine(m, i, base, src) for i, m in enumerate(_get(data, "machine", src, "tables", []))]
    if not machines:
        _fail(src, "no [[machine]]: a daemon watches at least one machine")
    names = [m.name for m in machines]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        _fail(src, f"machine {dup[0]!r} is declared twice ([[machine]] names must be unique)")
    safe = {}
    for n in names:
        other = safe.setdefault(safe_name(n), n)
        if other != n:
            _fail(src, f"machines {other!r} and {n!r} would share the recording directory {safe_name(n)!r}; "
                  "rename one (letters, digits, '_', '.', '-')")

    srcs = _get(data, "sources", src, "table", {})
    _check_keys(srcs, f"{src}, [sources]", {"tcp", "opcua", "tail"})
    tcp = None
    if "tcp" in srcs:
        w = f"{src}, [sources.tcp]"
        t = _get(srcs, "tcp", f"{src}, [sources]", "table")
        _check_keys(t, w, {"host", "port"})
        tcp = TcpConfig(host=_host(t, w), port=_port(t, w, 7878))
    opcua = []
    for i, o in enumerate(_get(srcs, "opcua", f"{src}, [sources]", "tables", [])):
        w = f"{src}, [[sources.opcua]] #{i + 1}"
        _check_keys(o, w, {"url", "publishing_interval_ms", "pair_tolerance_s", "pair_timeout_s", "reconnect_s",
                           "timeout_s", "queue_size", "probe"})
        url = _get(o, "url", w, "str")
        if not url.startswith("opc.tcp://"):
            _fail(w, f"url = {url!r} must start with opc.tcp://")
        plist = []
        for j, p in enumerate(_get(o, "probe", w, "tables")):
            wp = f"{w}, [[sources.opcua.probe]] #{j + 1}"
            _check_keys(p, wp, {"machine", "probe", "amplitude", "phase", "speed", "speed_rpm"})
            mname = _get(p, "machine", wp, "str")
            if mname not in names:
                _fail(wp, f"machine = {mname!r} is not a [[machine]] (known: {', '.join(names)})")
            pname = _get(p, "probe", wp, "str")
            mc = machines[names.index(mname)]
            if pname not in mc.probes:
                _fail(wp, f"probe = {pname!r} is not a probe of machine {mname!r} ({', '.join(mc.probes)})")
            speed = _get(p, "speed", wp, "str", None)
            srpm = _get(p, "speed_rpm", wp, "float", None, lo=0)
            if speed is None and srpm is None:
                _fail(wp, "give the speed node id (speed = \"ns=...\") or a fixed speed_rpm")
            plist.append(OpcuaProbe(mname, pname, _get(p, "amplitude", wp, "str"), _get(p, "phase", wp, "str"),
                                    speed, srpm))
        if not plist:
            _fail(w, "no [[sources.opcua.probe]]")
        opcua.append(OpcuaConfig(
            url=url, probes=tuple(plist),
            publishing_interval_ms=_get(o, "publishing_interval_ms", w, "float", 100.0, gt=0),
            pair_tolerance_s=_get(o, "pair_tolerance_s", w, "float", 0.0, lo=0),
            pair_timeout_s=_get(o, "pair_timeout_s", w, "float", 10.0, gt=0),
            reconnect_s=_get(o, "reconnect_s", w, "float", 5.0, gt=0),
            timeout_s=_get(o, "timeout_s", w, "float", 4.0, gt=0),
            queue_size=_get(o, "queue_size", w, "int", 100, lo=1)))
    tails = []
    for i, t in enumerate(_get(srcs, "tail", f"{src}, [sources]", "tables", [])):
        w = f"{src}, [[sources.tail]] #{i + 1}"
        _check_keys(t, w, {"path", "machine", "format", "poll_interval_s", "start", "speed_rpm", "max_read_bytes"})
        mname = _get(t, "machine", w, "str")
        if mname not in names:
            _fail(w, f"machine = {mname!r} is not a [[machine]] (known: {', '.join(names)})")
        path = _path(base, _get(t, "path", w, "str"))
        fmt = _get(t, "format", w, "str", "auto", choices=("auto", "csv", "mcap"))
        if fmt == "auto":
            suf = path.suffix.lower()
            fmt = "mcap" if suf == ".mcap" else "csv" if suf in (".csv", ".txt", ".tsv") else None
            if fmt is None:
                _fail(w, f"path {str(path)!r}: cannot tell the format from {suf or 'no extension'!r}; "
                      "set format = \"csv\" or \"mcap\"")
        tails.append(TailConfig(path=path, machine=mname, format=fmt,
                                poll_interval_s=_get(t, "poll_interval_s", w, "float", 0.5, gt=0),
                                start=_get(t, "start", w, "str", "beginning", choices=("beginning", "end")),
                                speed_rpm=_get(t, "speed_rpm", w, "float", None, lo=0),
                                max_read_bytes=_get(t, "max_read_bytes", w, "int", 4 << 20, lo=4096)))
    if tcp is None and not opcua and not tails:
        _fail(src, "no source: configure [sources.tcp], [[sources.opcua]] or [[sources.tail]]")

    sinks = _get(data, "sinks", src, "table", {})
    _check_keys(sinks, f"{src}, [sinks]", {"mcap", "rerun", "alarms", "http"})
    mcap = None
    if "mcap" in sinks:
        w = f"{src}, [sinks.mcap]"
        s = _get(sinks, "mcap", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"dir", "compression", "chunk_size", "roll_size_mb", "roll_interval_s", "fsync",
                           "recover_on_start"})
        mcap = McapConfig(dir=_path(base, _get(s, "dir", w, "str", "recordings")),
                          compression=_get(s, "compression", w, "str", "zstd", choices=("zstd", "lz4", "none")),
                          chunk_size=_get(s, "chunk_size", w, "int", 256 << 10, lo=1024),
                          roll_size_mb=_get(s, "roll_size_mb", w, "float", 64.0, gt=0),
                          roll_interval_s=_get(s, "roll_interval_s", w, "float", 3600.0, gt=0),
                          fsync=_get(s, "fsync", w, "bool", False),
                          recover_on_start=_get(s, "recover_on_start", w, "bool", True))
    rerun = None
    if "rerun" in sinks:
        w = f"{src}, [sinks.rerun]"
        s = _get(sinks, "rerun", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"url", "application_id", "interval_s"})
        url = _get(s, "url", w, "str")
        if not url.startswith(("rerun+http://", "rerun+https://", "rerun://")):
            _fail(w, f"url = {url!r}: use rerun+http://HOST:PORT/proxy")
        rerun = RerunConfig(url=url, application_id=_get(s, "application_id", w, "str", "spiralwatch"),
                            interval_s=_get(s, "interval_s", w, "float", 0.5, gt=0))
    alarms_path = None
    if "alarms" in sinks:
        w = f"{src}, [sinks.alarms]"
        s = _get(sinks, "alarms", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"path"})
        alarms_path = _path(base, _get(s, "path", w, "str", "alarms.jsonl"))
    http = None
    if "http" in sinks:
        w = f"{src}, [sinks.http]"
        s = _get(sinks, "http", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"host", "port"})
        http = HttpConfig(host=_host(s, w), port=_port(s, w, 9108))
    return DaemonConfig(source=src, machines=tuple(machines), checkpoint_dir=ck_dir, checkpoint_interval_s=ck_int,
                        flush_interval_s=fl_int, replay_on_start=replay, log_level=level, limits=limits, tcp=tcp,
                        opcua=tuple(opcua), tail=tuple(tails), mcap=mcap, rerun=rerun, alarms_path=alarms_path,
                        http=http)


def load_config(path) -> DaemonConfig:
    """Read and check DAEMON.toml (docs/daemon.md)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise DaemonConfigError(f"{path}: no such configuration file") from None
    except OSError as err:
        raise DaemonConfigError(f"cannot read {path}: {err.strerror or err}") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise DaemonConfigError(f"{path}: not valid TOML: {err}") from err
    return parse_config(data, base=path.resolve().parent, source=str(path))


# =========================================================================== tracker adapter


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
    (the real :class:`monitor.tracker.SpiralTracker` or a test double).

    Contract: ``update(sample)`` returns an estimate (with ``.state`` and ``to_dict()``)
    or None, or a pair ``(estimate, alarms)``; new alarms come from ``pop_alarms()``
    when the tracker has it, else from the growth of its ``alarms`` sequence;
    ``to_dict()`` / ``cls.from_dict(d)`` are an exact, JSON-serialisable round trip;
    ``event(e)`` (optional) takes a :class:`~monitor.records.Event`.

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


# =========================================================================== small parts


def write_json_atomic(path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` atomically: temporary file in the same directory,
    fsync, os.replace, fsync of the directory. A crash leaves the old or the new file."""
    write_bytes_atomic(path, json.dumps(obj, separators=(",", ":")).encode())


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`write_json_atomic`)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def read_checkpoint(checkpoint_dir) -> dict | None:
    """The daemon checkpoint in ``checkpoint_dir`` (None when there is none)."""
    path = Path(checkpoint_dir) / CHECKPOINT_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        d = json.loads(text)
    except ValueError as err:
        raise DaemonError(f"{path}: checkpoint is not valid JSON ({err}); move it away to start afresh") from err
    if not isinstance(d, dict) or d.get("schema") != CHECKPOINT_SCHEMA:
        raise DaemonError(f"{path}: not a daemon checkpoint (schema {d.get('schema') if isinstance(d, dict) else None!r},"
                          f" expected {CHECKPOINT_SCHEMA!r})")
    return d


class TokenBucket:
    """``rate`` tokens per second up to ``burst``; rate 0 means unlimited."""

    __slots__ = ("rate", "burst", "tokens", "t")

    def __init__(self, rate: float, burst: float, now: float):
        self.rate = float(rate)
        self.burst = max(float(burst), 1.0)
        self.tokens = self.burst
        self.t = now

    def take(self, now: float) -> bool:
        if self.rate <= 0:
            return True
        tok = self.tokens + (now - self.t) * self.rate
        self.t = now
        if tok > self.burst:
            tok = self.burst
        if tok >= 1.0:
            self.tokens = tok - 1.0
            return True
        self.tokens = tok
        return False


class RejectLog:
    """Rate-limited log lines for rejects: ``burst`` lines per reason per ``interval_s``;
    the rest are counted and summarised in one line when the window closes."""

    def __init__(self, logger, interval_s: float, burst: int):
        self.log = logger
        self.interval = float(interval_s)
        self.burst = int(burst)
        self.win: dict[str, list] = {}  # reason -> [window start, lines logged, suppressed]

    def __call__(self, reason: str, origin: str, detail: str, now: float) -> None:
        w = self.win.get(reason)
        if w is None or now - w[0] >= self.interval:
            if w is not None and w[2]:
                self.log.warning("rejected %d more inputs (%s) in the last %.0f s", w[2], reason, now - w[0])
            w = self.win[reason] = [now, 0, 0]
        if w[1] < self.burst:
            w[1] += 1
            self.log.warning("rejected input (%s) from %s: %s", reason, origin, detail)
        else:
            w[2] += 1

    def tick(self, now: float) -> None:
        for reason, w in list(self.win.items()):
            if now - w[0] >= self.interval:
                if w[2]:
                    self.log.warning("rejected %d more inputs (%s) in the last %.0f s", w[2], reason, now - w[0])
                del self.win[reason]


def _finite(obj):
    """JSON-safe copy: NaN and infinities become None (alarm lines stay strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    try:
        return _finite(float(obj))
    except (TypeError, ValueError):
        return str(obj)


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


_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_name(name: str) -> str:
    """A file-name-safe form of a machine name."""
    s = _SAFE.sub("_", name).strip("._")
    return s or "machine"


# =========================================================================== sinks


class RollingMcap:
    """MCAP files of one machine, ``DIR/<machine>/<machine>_<UTC start>_<seq>.mcap``,
    chunked, flushed by the daemon, rolled by size or age.

    A file is created under a hidden temporary name, its header flushed, and then renamed,
    so every ``*.mcap`` in the directory starts with a complete MCAP header.
    """

    PATTERN = re.compile(r"_(\d{6})\.mcap$")

    def __init__(self, cfg: McapConfig, machine: MachineConfig, on_file=None):
        self.cfg = cfg
        self.machine = machine
        self.dir = cfg.dir / safe_name(machine.name)
        self.prefix = safe_name(machine.name)
        self.sink: McapSink | None = None
        self.path: Path | None = None
        self.opened_mono = 0.0
        self.n_messages = 0
        self.pending = 0  # samples written since the last flush
        self.durable = 0  # samples flushed to the operating system
        self.files = 0
        self.errors = 0
        self.on_file = on_file
        self.roll_bytes = int(cfg.roll_size_mb * (1 << 20))

    def files_on_disk(self) -> list[Path]:
        """The machine's MCAP files in creation order."""
        out = []
        if self.dir.is_dir():
            for p in self.dir.iterdir():
                m = self.PATTERN.search(p.name)
                if m and p.name.startswith(self.prefix + "_") and not p.name.startswith("."):
                    out.append((int(m.group(1)), p))
        return [p for _s, p in sorted(out)]

    def _next_seq(self) -> int:
        files = self.files_on_disk()
        if not files:
            return 1
        return int(self.PATTERN.search(files[-1].name).group(1)) + 1

    def open(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in self.dir.glob(".*.tmp"):  # a kill between create and rename, or during a recovery
            try:
                p.unlink()
            except OSError:
                pass
        seq = self._next_seq()
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        final = self.dir / f"{self.prefix}_{stamp}_{seq:06d}.mcap"
        tmp = self.dir / f".{final.name}.tmp"
        md = Metadata(machine=self.machine.name, probes=self.machine.probe_info, source="spiralwatch daemon",
                      description=f"live recording of {self.machine.name}, file {seq}",
                      extra={"machine_file": self.machine.machine_file, "file_seq": seq})
        sink = McapSink(tmp, md, compression=self.cfg.compression, chunk_size=self.cfg.chunk_size,
                        flush_interval_s=None)
        sink.register(TOPIC_ALARMS, "spiralwatch.Alarm", ALARM_SCHEMA)
        sink.flush()  # the header reaches the file before the name appears
        os.replace(tmp, final)
        self.sink, self.path = sink, final
        self.opened_mono = time.monotonic()
        self.n_messages = 0
        self.files += 1
        if self.on_file is not None:
            self.on_file(self, final)

    def write_sample(self, s: Sample) -> None:
        self.sink.write_sample(s)
        self.n_messages += 1
        self.pending += 1

    def write_event(self, e: Event) -> None:
        self.sink.write_event(e)
        self.n_messages += 1

    def write_alarm(self, d: dict) -> None:
        self.sink.write(TOPIC_ALARMS, "spiralwatch.Alarm", d, d["t"])
        self.n_messages += 1

    def flush(self) -> None:
        if self.sink is None:
            return
        self.sink.flush()
        if self.cfg.fsync:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self.durable += self.pending
        self.pending = 0

    def maybe_roll(self) -> bool:
        """Close the file and start the next when it is too big or too old (and not empty)."""
        if self.sink is None or self.n_messages == 0:
            return False
        too_old = time.monotonic() - self.opened_mono >= self.cfg.roll_interval_s
        too_big = False
        if not too_old:
            try:
                too_big = self.path.stat().st_size >= self.roll_bytes
            except OSError:
                too_big = False
        if not (too_old or too_big):
            return False
        self.close()
        self.open()
        return True

    def close(self) -> None:
        """Close the file (summary and footer); a file without messages is removed."""
        if self.sink is None:
            return
        try:
            self.sink.close()
        finally:
            self.durable += self.pending
            self.pending = 0
            self.sink = None
        if self.n_messages == 0 and self.path is not None:
            try:
                self.path.unlink()
            except OSError:
                pass


class RerunSink:
    """Live view in a rerun viewer: samples batched per probe and sent with
    ``send_columns`` every ``interval_s`` (rerun logs ~22k rows/s row by row, millions
    per second in columns); alarms and state changes as text logs."""

    def __init__(self, cfg: RerunConfig):
        import numpy as np
        import rerun as rr

        self.rr = rr
        self.np = np
        self.cfg = cfg
        self.rec = rr.RecordingStream(cfg.application_id)
        self.rec.connect_grpc(cfg.url)
        self.buf: dict[tuple, list] = {}
        self.sent = 0
        self.errors = 0

    def sample(self, machine: str, s: Sample) -> None:
        b = self.buf.get((machine, s.probe))
        if b is None:
            b = self.buf[(machine, s.probe)] = [[], [], []]
        b[0].append(s.t)
        b[1].append(s.amplitude_um_pp)
        b[2].append(s.phase_lag_deg)

    def text(self, machine: str, t: float, text: str, warn: bool = True) -> None:
        rr = self.rr
        self.rec.set_time("time", timestamp=t)
        self.rec.log(f"{machine}/alarms", rr.TextLog(text, level=rr.TextLogLevel.WARN if warn else rr.TextLogLevel.INFO))

    def flush(self) -> None:
        rr, np = self.rr, self.np
        buf, self.buf = self.buf, {}
        for (machine, probe), (ts, amp, ph) in buf.items():
            idx = [rr.TimeColumn("time", timestamp=np.asarray(ts))]
            base = f"{machine}/{probe}"
            self.rec.send_columns(f"{base}/amplitude_um_pp", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(amp)))
            self.rec.send_columns(f"{base}/phase_lag_deg", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(ph)))
            self.sent += len(ts)

    def close(self) -> None:
        try:
            self.flush()
            self.rec.flush()
            self.rec.disconnect()
        except Exception:  # noqa: BLE001 - the viewer may be gone
            pass


# =========================================================================== machines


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
        from monitor import sources as _sources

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
