"""Raw waveform recordings: readers, writers and the channel map (docs/data-contract.md, "Raw waveforms").

Formats, by file extension:

- ``.wav`` / ``.flac``: multi-channel audio (soundfile). Channels have no names or units:
  a channel map gives them; PCM samples are fractions of full scale, ``full_scale_v`` volts.
- ``.tdms``: NI TDMS (npTDMS), the first group with channels (or the map's ``group``);
  ``wf_increment`` gives the sample rate, ``wf_start_time`` the start, ``unit_string`` the unit.
- ``.csv`` / ``.txt``: one column per channel, header ``NAME [UNIT]``; an optional time column
  (``t_s``, ``time``) gives the sample rate, else ``# sample_rate_hz: FS`` in a preamble line
  or the map's ``sample_rate_hz``.
- ``.mcap``: topic ``/vibration/raw`` (schema ``spiralwatch.RawWaveform``, :data:`RAW_SCHEMA`).

Every reader returns a :class:`RawRecording`; :func:`apply_channel_map` picks the keyphasor
and the probes, renames them and sets their scale (um per channel unit).
"""

from __future__ import annotations

import datetime as dt
import math
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from monitor.io.records import DataError

TOPIC_RAW = "/vibration/raw"
RAW_SCHEMA_NAME = "spiralwatch.RawWaveform"
MIL_UM = 25.4

#: JSON schema of a ``/vibration/raw`` message: one block of samples of every channel
RAW_SCHEMA = {
    "title": RAW_SCHEMA_NAME,
    "description": "One block of raw waveform samples of every channel, uniformly sampled; sample i of the "
                   "block is at t_s + i / sample_rate_hz. Consecutive blocks are contiguous.",
    "type": "object",
    "properties": {
        "version": {"type": "integer", "const": 1, "description": "layout version (1); readers reject others"},
        "t_s": {"type": "number", "description": "time of the block's first sample, s since the Unix epoch (UTC)"},
        "sample_rate_hz": {"type": "number", "exclusiveMinimum": 0, "description": "samples per second per channel"},
        "channels": {
            "type": "array", "minItems": 1,
            "items": {"type": "object", "properties": {
                "name": {"type": "string", "minLength": 1},
                "unit": {"type": "string", "description": "V, mV or um (mil also read)"},
                "role": {"type": "string", "enum": ["keyphasor", "probe", "other"]},
                "um_per_unit": {"type": ["number", "null"], "description": "probe scale, um per unit (1/sensitivity)"},
                "angle_deg": {"type": ["number", "null"], "description": "probe direction from +x toward +y, deg"},
            }, "required": ["name", "unit"]},
        },
        "data": {"type": "array", "description": "one array of samples per channel, all of the same length",
                 "items": {"type": "array", "items": {"type": "number"}}},
    },
    "required": ["version", "t_s", "sample_rate_hz", "channels", "data"],
    "additionalProperties": True,
}

_KP_NAME = re.compile(r"(key\s*phasor|keyphasor|^kp\b|once.per.turn|1\s*/\s*rev|\btach|\bkey\b)", re.I)
_UNIT_SCALE = {"um": 1.0, "µm": 1.0, "micron": 1.0, "mil": MIL_UM, "mils": MIL_UM}


def _ro(a):
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class RawChannel:
    """One channel of raw samples.

    ``um_per_unit``: probe scale (um per ``unit``; 1 / sensitivity), None when unknown.
    ``full_scale``: (low, high) acquisition range in ``unit`` (clipping), None when unknown.
    ``role``: "keyphasor", "probe" or "other" ("" when the file does not say).
    """

    name: str
    data: np.ndarray
    unit: str = "V"
    um_per_unit: float | None = None
    full_scale: tuple | None = None
    role: str = ""
    angle_deg: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "data", _ro(self.data))


@dataclass(frozen=True, kw_only=True)
class RawRecording:
    """Uniformly sampled channels of one acquisition (sample i at start_time_s + i / sample_rate_hz)."""

    sample_rate_hz: float
    start_time_s: float
    channels: tuple
    source: str = ""
    machine: str = ""

    def names(self) -> tuple:
        return tuple(c.name for c in self.channels)

    def channel(self, name) -> RawChannel:
        for c in self.channels:
            if c.name == name:
                return c
        if isinstance(name, int) and 0 <= name < len(self.channels):
            return self.channels[name]
        raise DataError(f"{self.source}: no channel {name!r} (channels: {', '.join(self.names())})")

    @property
    def n_samples(self) -> int:
        return int(self.channels[0].data.size) if self.channels else 0

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.sample_rate_hz


def _check(raw: RawRecording) -> RawRecording:
    src = raw.source
    if not raw.channels:
        raise DataError(f"{src}: no channels")
    if not (math.isfinite(raw.sample_rate_hz) and raw.sample_rate_hz > 0):
        raise DataError(f"{src}: sample rate {raw.sample_rate_hz!r} Hz must be > 0")
    names = raw.names()
    if len(set(names)) != len(names):
        raise DataError(f"{src}: channel names repeat ({', '.join(names)})")
    n = {c.name: c.data.size for c in raw.channels}
    if len(set(n.values())) != 1:
        txt = ", ".join(f"{k!r}: {v}" for k, v in n.items())
        raise DataError(f"{src}: channels have different lengths ({txt} samples); a recording needs equally long channels")
    if raw.n_samples < 2:
        raise DataError(f"{src}: {raw.n_samples} sample(s) per channel")
    for c in raw.channels:
        bad = int(np.sum(~np.isfinite(c.data)))
        if bad:
            raise DataError(f"{src}: channel {c.name!r} has {bad} non-finite sample(s)")
    return raw


# =========================================================================== channel map


@dataclass(frozen=True, kw_only=True)
class ProbeMap:
    name: str
    source: str | int
    um_per_unit: float | None = None
    unit: str | None = None
    angle_deg: float | None = None
    full_scale: tuple | None = None


@dataclass(frozen=True, kw_only=True)
class ChannelMap:
    """A channel map TOML (docs/data-contract.md): which channel is what, and its scale."""

    keyphasor: str | int | None = None
    probes: tuple = ()
    sample_rate_hz: float | None = None
    start_time_s: float | None = None
    full_scale_v: float | None = None
    group: str | None = None
    machine: str | None = None
    source: str = ""


_RAW_KEYS = {"keyphasor", "sample_rate_hz", "start_time", "full_scale_v", "group", "machine"}
_CH_KEYS = {"name", "source", "sensitivity_mv_per_um", "sensitivity_mv_per_mil", "unit", "angle_deg", "invert",
            "full_scale_v"}


def _time_value(v, where) -> float:
    if isinstance(v, bool):
        raise DataError(f"{where}: start_time {v!r} must be ISO 8601 or seconds since the epoch")
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, dt.datetime):
        return (v if v.tzinfo else v.replace(tzinfo=dt.timezone.utc)).timestamp()
    try:
        d = dt.datetime.fromisoformat(str(v).replace("Z", "+00:00"))
    except ValueError as err:
        raise DataError(f"{where}: start_time {v!r} must be ISO 8601 or seconds since the epoch") from err
    return (d if d.tzinfo else d.replace(tzinfo=dt.timezone.utc)).timestamp()


def _num(t, key, where, *, gt=None):
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (gt is not None and v <= gt):
        raise DataError(f"{where}: {key} = {v!r} must be a number" + (f" > {gt:g}" if gt is not None else ""))
    return float(v)


def parse_channel_map(data: dict, source: str = "<channel map>") -> ChannelMap:
    """A :class:`ChannelMap` from the TOML dict; unknown keys are refused."""
    top = set(data) - {"raw", "channel"}
    if top:
        raise DataError(f"{source}: unknown table(s) {sorted(top)} (expected [raw] and [[channel]])")
    raw = data.get("raw", {})
    if not isinstance(raw, dict):
        raise DataError(f"{source}: [raw] must be a table")
    bad = set(raw) - _RAW_KEYS
    if bad:
        raise DataError(f"{source}: [raw]: unknown key(s) {sorted(bad)} (allowed: {sorted(_RAW_KEYS)})")
    kw = {}
    if "sample_rate_hz" in raw:
        kw["sample_rate_hz"] = _num(raw, "sample_rate_hz", f"{source} [raw]", gt=0)
    if "full_scale_v" in raw:
        kw["full_scale_v"] = _num(raw, "full_scale_v", f"{source} [raw]", gt=0)
    if "start_time" in raw:
        kw["start_time_s"] = _time_value(raw["start_time"], f"{source} [raw]")
    for key in ("keyphasor", "group", "machine"):
        if key in raw:
            v = raw[key]
            if isinstance(v, bool) or not isinstance(v, (str, int)) or v == "":
                raise DataError(f"{source} [raw]: {key} = {v!r} must be a channel name or a 0-based index")
            kw[key] = v
    chans = data.get("channel", [])
    if not isinstance(chans, list):
        raise DataError(f"{source}: channel must be an array of tables ([[channel]])")
    probes = []
    for i, c in enumerate(chans, 1):
        where = f"{source} [[channel]] #{i}"
        if not isinstance(c, dict):
            raise DataError(f"{where}: must be a table")
        bad = set(c) - _CH_KEYS
        if bad:
            raise DataError(f"{where}: unknown key(s) {sorted(bad)} (allowed: {sorted(_CH_KEYS)})")
        if not isinstance(c.get("name"), str) or not c["name"]:
            raise DataError(f"{where}: name (the probe name) is required")
        src = c.get("source", c["name"])
        if isinstance(src, bool) or not isinstance(src, (str, int)):
            raise DataError(f"{where}: source = {src!r} must be a channel name or a 0-based index")
        scale = None
        unit = c.get("unit")
        if unit is not None and (not isinstance(unit, str) or unit.lower() not in ("v", "mv", *_UNIT_SCALE)):
            raise DataError(f"{where}: unit = {unit!r} must be V, mV, um or mil")
        sens = [k for k in ("sensitivity_mv_per_um", "sensitivity_mv_per_mil") if k in c]
        if len(sens) > 1:
            raise DataError(f"{where}: give one of sensitivity_mv_per_um and sensitivity_mv_per_mil")
        if sens:
            s = _num(c, sens[0], where, gt=0)
            s_v_per_um = s * 1e-3 / (MIL_UM if sens[0].endswith("mil") else 1.0)
            # scale um per channel unit: V (default) or mV
            scale = 1.0 / s_v_per_um * (1e-3 if (unit or "V").lower() == "mv" else 1.0)
        elif unit is not None and unit.lower() in _UNIT_SCALE:
            scale = _UNIT_SCALE[unit.lower()]
        if c.get("invert", False) is True and scale is not None:
            scale = -scale
        elif not isinstance(c.get("invert", False), bool):
            raise DataError(f"{where}: invert must be true or false")
        fs = None
        if "full_scale_v" in c:
            v = c["full_scale_v"]
            if (not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                 for x in v) or not v[0] < v[1]):
                raise DataError(f"{where}: full_scale_v = {v!r} must be [low, high] with low < high")
            fs = (float(v[0]), float(v[1]))
        ang = _num(c, "angle_deg", where) if "angle_deg" in c else None
        probes.append(ProbeMap(name=c["name"], source=src, um_per_unit=scale, unit=unit, angle_deg=ang, full_scale=fs))
    names = [p.name for p in probes]
    if len(set(names)) != len(names):
        raise DataError(f"{source}: probe names repeat: {names}")
    return ChannelMap(probes=tuple(probes), source=source, **kw)


def load_channel_map(path) -> ChannelMap:
    """Read a channel map TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise DataError(f"channel map {str(path)!r}: {err.strerror or err}") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"channel map {str(path)!r}: not valid TOML ({err})") from err
    return parse_channel_map(data, str(path))


def sidecar_map(path) -> Path:
    """The default channel map of a raw file: ``NAME.channels.toml`` next to it."""
    path = Path(path)
    return path.with_name(path.stem + ".channels.toml")


def _channel_scale(c: RawChannel) -> float | None:
    if c.um_per_unit is not None:
        return c.um_per_unit
    return _UNIT_SCALE.get(c.unit.lower())


def apply_channel_map(raw: RawRecording, cmap: ChannelMap | None = None, *, keyphasor=None, probes=None) -> RawRecording:
    """The keyphasor (first channel, role "keyphasor") and probes (role "probe", scaled) of ``raw``.

    The keyphasor is ``keyphasor`` (an option), else the map's, else the channel with role
    "keyphasor", else the one channel whose name looks like one (``KP``, ``Keyphasor``,
    ``once per turn``, ``1/rev``, ``tach``). Probes are ``probes`` (names), else the map's
    ``[[channel]]`` entries, else every other channel. A probe in V or mV needs a scale
    (the map's sensitivity, or the file's); um and mil channels have one.
    """
    src = raw.source
    cmap = cmap or ChannelMap()
    kp_name = keyphasor if keyphasor is not None else cmap.keyphasor
    if kp_name is None:
        kp_c = [c for c in raw.channels if c.role == "keyphasor"] or [c for c in raw.channels if _KP_NAME.search(c.name)]
        if len(kp_c) != 1:
            raise DataError(f"{src}: which channel is the keyphasor? ({', '.join(raw.names())}); "
                            f"use --keyphasor CH or keyphasor = ... in the channel map")
        kp = kp_c[0]
    else:
        kp = _by_ref(raw, kp_name)
    if probes is not None:
        entries = [next((p for p in cmap.probes if p.name == n), ProbeMap(name=n, source=n)) for n in probes]
    elif cmap.probes:
        entries = list(cmap.probes)
    else:
        entries = [ProbeMap(name=c.name, source=c.name) for c in raw.channels
                   if c.name != kp.name and c.role in ("", "probe")]
    if not entries:
        raise DataError(f"{src}: no probe channels besides the keyphasor {kp.name!r}")
    out = [replace(kp, role="keyphasor", name=kp.name)]
    for e in entries:
        c = _by_ref(raw, e.source)
        if c.name == kp.name:
            raise DataError(f"{src}: channel {c.name!r} is the keyphasor and cannot also be probe {e.name!r}")
        scale = e.um_per_unit if e.um_per_unit is not None else _channel_scale(c)
        unit = c.unit
        if e.unit is not None and e.unit.lower() in _UNIT_SCALE and e.um_per_unit is not None:
            unit = e.unit
        if scale is None:
            raise DataError(f"{src}: probe {e.name!r} (channel {c.name!r}) is in {c.unit}: give its sensitivity "
                            f"(sensitivity_mv_per_um or sensitivity_mv_per_mil in the channel map, or --sensitivity)")
        out.append(RawChannel(name=e.name, data=c.data, unit=unit, um_per_unit=scale, role="probe",
                              full_scale=e.full_scale if e.full_scale is not None else c.full_scale,
                              angle_deg=e.angle_deg if e.angle_deg is not None else c.angle_deg))
    return replace(raw, channels=tuple(out))


def _by_ref(raw: RawRecording, ref) -> RawChannel:
    for c in raw.channels:
        if c.name == ref:
            return c
    if isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit()):
        i = int(ref)
        if 0 <= i < len(raw.channels):
            return raw.channels[i]
        raise DataError(f"{raw.source}: channel index {i} out of range (0..{len(raw.channels) - 1})")
    raise DataError(f"{raw.source}: no channel {ref!r} (channels: {', '.join(raw.names())})")


# =========================================================================== readers


RAW_SUFFIXES = (".wav", ".flac", ".tdms", ".csv", ".txt", ".mcap")


def read_raw(path, cmap: ChannelMap | None = None) -> RawRecording:
    """Read a raw waveform file (format by extension, see the module docstring).

    ``cmap`` supplies what the file lacks: the sample rate (CSV without a time column), the
    start time, the full scale of a WAV file, the TDMS group.

    Raises
    ------
    DataError
        Unknown extension, unreadable or malformed file, channels of different lengths,
        non-finite samples, no sample rate.
    """
    path = Path(path)
    cmap = cmap or ChannelMap()
    suf = path.suffix.lower()
    if suf not in RAW_SUFFIXES:
        raise DataError(f"{str(path)!r}: unknown raw file type {suf or '(none)'!r} (expected {', '.join(RAW_SUFFIXES)})")
    if not path.is_file():
        raise DataError(f"{str(path)!r}: no such file")
    readers = {".wav": _read_sound, ".flac": _read_sound, ".tdms": _read_tdms, ".csv": _read_csv, ".txt": _read_csv,
               ".mcap": _read_mcap}
    try:
        raw = readers[suf](path, cmap)
    except DataError:
        raise
    except Exception as err:  # noqa: BLE001 - whatever a third-party parser raises on a corrupt file
        raise DataError(f"{str(path)!r}: not a readable {suf[1:].upper()} file ({type(err).__name__}: {err})") from err
    if cmap.sample_rate_hz is not None and suf != ".csv":
        raw = replace(raw, sample_rate_hz=cmap.sample_rate_hz)
    if cmap.start_time_s is not None:
        raw = replace(raw, start_time_s=cmap.start_time_s)
    if cmap.machine:
        raw = replace(raw, machine=str(cmap.machine))
    return _check(raw)


def _read_sound(path: Path, cmap: ChannelMap) -> RawRecording:
    import soundfile as sf

    info = sf.info(str(path))
    data, fs = sf.read(str(path), dtype="float64", always_2d=True)
    pcm = info.subtype.startswith("PCM") or info.subtype in ("ULAW", "ALAW")
    v = cmap.full_scale_v or 1.0
    unit = "V" if cmap.full_scale_v else "FS"
    bits = {"PCM_16": 16, "PCM_24": 24, "PCM_32": 32, "PCM_U8": 8, "PCM_S8": 8}.get(info.subtype, 16)
    full = (-v, v * (1 - 2.0 ** (1 - bits))) if pcm else None
    chans = tuple(RawChannel(name=str(i), data=data[:, i] * v, unit=unit, full_scale=full) for i in range(data.shape[1]))
    return RawRecording(sample_rate_hz=float(fs), start_time_s=0.0, channels=chans, source=str(path))


def _read_tdms(path: Path, cmap: ChannelMap) -> RawRecording:
    from nptdms import TdmsFile

    f = TdmsFile.read(str(path))
    groups = [g for g in f.groups() if g.channels()]
    if cmap.group is not None:
        groups = [g for g in groups if g.name == cmap.group]
        if not groups:
            raise DataError(f"{path}: no TDMS group {cmap.group!r} with channels")
    if not groups:
        raise DataError(f"{path}: no TDMS group with channels")
    g = groups[0]
    chans, fs, t0 = [], None, None
    for ch in g.channels():
        p = ch.properties
        inc = p.get("wf_increment")
        if inc is not None and float(inc) > 0:
            f_ch = 1.0 / float(inc)
            if fs is not None and abs(f_ch - fs) > 1e-6 * fs:
                raise DataError(f"{path}: channel {ch.name!r} is sampled at {f_ch:g} Hz, others at {fs:g} Hz")
            fs = f_ch
        st = p.get("wf_start_time")
        if st is not None and t0 is None:
            t0 = (np.datetime64(st, "ns") - np.datetime64(0, "ns")) / np.timedelta64(1, "s")
        upu = p.get("um_per_unit")
        ang = p.get("angle_deg")
        chans.append(RawChannel(name=ch.name, data=np.asarray(ch[:], float), unit=str(p.get("unit_string", "V")),
                                um_per_unit=None if upu is None else float(upu), role=str(p.get("role", "")),
                                angle_deg=None if ang is None else float(ang)))
    if fs is None:
        if cmap.sample_rate_hz is None:
            raise DataError(f"{path}: no wf_increment in the TDMS channels: give sample_rate_hz in the channel map")
        fs = cmap.sample_rate_hz
    return RawRecording(sample_rate_hz=fs, start_time_s=float(t0 or 0.0), channels=tuple(chans), source=str(path),
                        machine=str(g.properties.get("machine", "")))


_HDR = re.compile(r"^\s*(.*?)\s*(?:[\[(]\s*([^\])]*?)\s*[\])])?\s*$")
_TIME_NAMES = {"t", "t_s", "time", "time_s", "timestamp"}


def _read_csv(path: Path, cmap: ChannelMap) -> RawRecording:
    text = path.read_text(encoding="utf-8-sig")
    lines = text.splitlines()
    meta, i = {}, 0
    while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
        m = re.match(r"#\s*([A-Za-z_]+)\s*[:=]\s*(\S+)", lines[i])
        if m:
            meta[m.group(1).lower()] = m.group(2)
        i += 1
    if i >= len(lines):
        raise DataError(f"{path}: no header line")
    delim = max(",;\t", key=lines[i].count)
    header = [h.strip() for h in lines[i].split(delim)]
    names, units = [], []
    for h in header:
        m = _HDR.match(h)
        names.append(m.group(1))
        units.append(m.group(2) or "V")
    body = lines[i + 1:]
    rows = [r for r in body if r.strip() and not r.startswith("#")]
    if not rows:
        raise DataError(f"{path}: no data rows")
    widths = np.fromiter((r.count(delim) + 1 for r in rows), int, len(rows))
    if np.any(widths != len(header)):
        k = int(np.flatnonzero(widths != len(header))[0])
        line_no = i + 2 + body.index(rows[k])
        raise DataError(f"{path}: row {line_no} has {widths[k]} fields, the header has {len(header)}: "
                        f"channels of a recording must be equally long")
    import io

    import pandas as pd

    try:
        arr = pd.read_csv(io.StringIO("\n".join(rows)), sep=delim, header=None, dtype=float, engine="c",
                          na_filter=False).to_numpy()
    except ValueError as err:
        raise DataError(f"{path}: a cell is not a number ({err})") from err
    tcol = [j for j, n in enumerate(names) if n.lower() in _TIME_NAMES]
    fs = cmap.sample_rate_hz
    t0 = None
    if "sample_rate_hz" in meta and fs is None:
        try:
            fs = float(meta["sample_rate_hz"])
        except ValueError as err:
            raise DataError(f"{path}: sample_rate_hz {meta['sample_rate_hz']!r} is not a number") from err
    if "start_time_s" in meta:
        t0 = _time_value(float(meta["start_time_s"]) if re.fullmatch(r"[-+0-9.eE]+", meta["start_time_s"])
                         else meta["start_time_s"], str(path))
    if tcol:
        t = arr[:, tcol[0]]
        d = np.diff(t)
        if t.size < 2 or not np.all(d > 0):
            raise DataError(f"{path}: the time column {names[tcol[0]]!r} must increase")
        med = float(np.median(d))
        if np.max(np.abs(d - med)) > 0.01 * med + 1e-9:
            raise DataError(f"{path}: the time column is not uniformly sampled (steps {d.min():g}..{d.max():g} s)")
        fs = fs or 1.0 / med
        t0 = float(t[0]) if t0 is None else t0
    if fs is None:
        raise DataError(f"{path}: no sample rate: add a time column (t_s), a '# sample_rate_hz: FS' line, "
                        f"or sample_rate_hz in the channel map")
    chans = tuple(RawChannel(name=n, data=arr[:, j], unit=u) for j, (n, u) in enumerate(zip(names, units))
                  if j not in tcol)
    return RawRecording(sample_rate_hz=float(fs), start_time_s=float(t0 or 0.0), channels=chans, source=str(path))


def _read_mcap(path: Path, cmap: ChannelMap) -> RawRecording:
    from monitor.io.mcapfile import iter_messages
    from monitor.io.records import Metadata

    blocks, fs, t_first, t_next, ch_meta, machine = [], None, None, None, None, ""
    for topic, _t, obj in iter_messages(path):
        if topic == "/metadata" and isinstance(obj, Metadata):
            machine = obj.machine
        if topic != TOPIC_RAW:
            continue
        where = f"{path}: {TOPIC_RAW} message {len(blocks) + 1}"
        if not isinstance(obj, dict) or obj.get("version") != 1:
            raise DataError(f"{where}: not a version 1 {RAW_SCHEMA_NAME}")
        try:
            f_b, t_b, chs, data = float(obj["sample_rate_hz"]), float(obj["t_s"]), obj["channels"], obj["data"]
            meta = tuple((str(c["name"]), str(c["unit"]), c.get("role") or "", c.get("um_per_unit"), c.get("angle_deg"))
                         for c in chs)
            arr = [np.asarray(d, float) for d in data]
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{where}: malformed ({type(err).__name__}: {err})") from err
        if len(arr) != len(meta) or len({a.shape for a in arr}) > 1 or any(a.ndim != 1 for a in arr):
            raise DataError(f"{where}: {len(meta)} channels but data of lengths {[a.size for a in arr]}")
        if fs is None:
            fs, t_first, ch_meta = f_b, t_b, meta
        elif f_b != fs or meta != ch_meta:
            raise DataError(f"{where}: sample rate or channels differ from the first block")
        elif abs(t_b - t_next) > 0.5 / fs:
            raise DataError(f"{where}: block starts at {t_b:.6f} s, expected {t_next:.6f} s (a gap in the waveform)")
        blocks.append(np.vstack(arr) if arr else np.zeros((0, 0)))
        t_next = t_b + arr[0].size / fs
    if fs is None:
        raise DataError(f"{path}: no {TOPIC_RAW} messages (raw waveforms); a 1x recording is read by replay/diagnose")
    X = np.hstack(blocks)
    chans = tuple(RawChannel(name=m[0], data=X[j], unit=m[1], role=m[2], um_per_unit=None if m[3] is None else float(m[3]),
                             angle_deg=None if m[4] is None else float(m[4])) for j, m in enumerate(ch_meta))
    return RawRecording(sample_rate_hz=fs, start_time_s=t_first, channels=chans, source=str(path), machine=machine)


# =========================================================================== writers


def write_raw(path, raw: RawRecording, *, block_s: float = 0.1, full_scale_v: float = 20.0) -> Path | None:
    """Write ``raw`` to ``path`` (format by extension). Returns the channel map written next
    to a WAV or CSV file (``NAME.channels.toml``: names, roles, scales the file cannot hold), else None.

    WAV is 24-bit PCM with ``full_scale_v`` volts at digital full scale; MCAP messages hold
    ``block_s`` seconds each.
    """
    from monitor.io.atomic import atomic_path

    path = Path(path)
    suf = path.suffix.lower()
    if suf not in RAW_SUFFIXES:
        raise DataError(f"{str(path)!r}: unknown raw file type {suf or '(none)'!r} (expected {', '.join(RAW_SUFFIXES)})")
    raw = _check(raw)
    with atomic_path(path) as tmp:
        if suf in (".wav", ".flac"):
            import soundfile as sf

            X = np.column_stack([c.data for c in raw.channels]) / full_scale_v
            if np.max(np.abs(X)) >= 1.0:
                raise DataError(f"{path}: a sample exceeds the WAV full scale {full_scale_v:g} V")
            sf.write(tmp, X, int(round(raw.sample_rate_hz)), subtype="PCM_24", format=suf[1:].upper())
        elif suf == ".tdms":
            _write_tdms(tmp, raw)
        elif suf in (".csv", ".txt"):
            _write_csv(tmp, raw)
        else:
            _write_mcap(tmp, raw, block_s)
    if suf in (".wav", ".flac", ".csv", ".txt"):
        return _write_map(sidecar_map(path), raw, full_scale_v if suf in (".wav", ".flac") else None)
    return None


def _write_map(path: Path, raw: RawRecording, full_scale_v) -> Path:
    kp = next((c for c in raw.channels if c.role == "keyphasor"), None)

    def ref(i, c):  # WAV channels have no names: refer to them by index
        return i if full_scale_v else c.name

    lines = ["# channel map written by spiralwatch (docs/data-contract.md, raw waveforms)", "[raw]",
             f"start_time = {raw.start_time_s!r}"]
    if full_scale_v:
        lines += [f"full_scale_v = {float(full_scale_v)!r}", f"sample_rate_hz = {raw.sample_rate_hz!r}"]
    if raw.machine:
        lines.append(f"machine = {raw.machine!r}".replace("'", '"'))
    if kp is not None:
        i = raw.channels.index(kp)
        lines.append(f"keyphasor = {_toml_ref(ref(i, kp))}")
    for i, c in enumerate(raw.channels):
        if c.role != "probe":
            continue
        lines += ["", "[[channel]]", f"name = {_toml_str(c.name)}", f"source = {_toml_ref(ref(i, c))}"]
        if c.um_per_unit is not None and c.unit.lower() in ("v", "mv"):
            s = 1e3 / c.um_per_unit * (1e-3 if c.unit.lower() == "mv" else 1.0)
            lines.append(f"sensitivity_mv_per_um = {abs(s)!r}")
            if c.unit.lower() == "mv":
                lines.append('unit = "mV"')
            if s < 0:
                lines.append("invert = true")
        elif c.unit.lower() in _UNIT_SCALE:
            lines.append(f"unit = {_toml_str(c.unit)}")
        if c.angle_deg is not None:
            lines.append(f"angle_deg = {float(c.angle_deg)!r}")
    from monitor.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _toml_ref(r) -> str:
    return str(r) if isinstance(r, int) else _toml_str(r)


def _write_csv(tmp, raw: RawRecording) -> None:
    X = np.column_stack([c.data for c in raw.channels])
    head = ",".join(f"{c.name} [{c.unit}]" for c in raw.channels)
    with open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(f"# sample_rate_hz: {raw.sample_rate_hz!r}\n# start_time_s: {raw.start_time_s!r}\n{head}\n")
        np.savetxt(f, X, delimiter=",", fmt="%.9g")


def _write_tdms(tmp, raw: RawRecording) -> None:
    from nptdms import ChannelObject, GroupObject, TdmsWriter

    start = np.datetime64(int(round(raw.start_time_s * 1e9)), "ns")
    objs = [GroupObject("raw", properties={"machine": raw.machine})]
    for c in raw.channels:
        props = {"wf_increment": 1.0 / raw.sample_rate_hz, "wf_start_time": start, "unit_string": c.unit,
                 "role": c.role or "other"}
        if c.um_per_unit is not None:
            props["um_per_unit"] = float(c.um_per_unit)
        if c.angle_deg is not None:
            props["angle_deg"] = float(c.angle_deg)
        objs.append(ChannelObject("raw", c.name, np.asarray(c.data, float), properties=props))
    with TdmsWriter(tmp) as w:
        w.write_segment(objs)


def _write_mcap(tmp, raw: RawRecording, block_s: float) -> None:
    from monitor.io.mcapfile import McapSink
    from monitor.io.records import Metadata

    n_b = max(1, int(round(block_s * raw.sample_rate_hz)))
    chs = [{"name": c.name, "unit": c.unit, "role": c.role or "other", "um_per_unit": c.um_per_unit,
            "angle_deg": c.angle_deg} for c in raw.channels]
    md = Metadata(machine=raw.machine, start_time=raw.start_time_s, source=raw.source or "raw waveforms",
                  extra={"raw_sample_rate_hz": raw.sample_rate_hz})
    X = np.vstack([c.data for c in raw.channels])
    with McapSink(tmp, md, flush_interval_s=None) as sink:
        sink.register(TOPIC_RAW, RAW_SCHEMA_NAME, RAW_SCHEMA)
        for a in range(0, X.shape[1], n_b):
            t = raw.start_time_s + a / raw.sample_rate_hz
            sink.write(TOPIC_RAW, RAW_SCHEMA_NAME, {"version": 1, "t_s": t, "sample_rate_hz": raw.sample_rate_hz,
                                                    "channels": chs, "data": [row.tolist() for row in X[:, a:a + n_b]]}, t)
