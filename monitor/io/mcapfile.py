"""MCAP recordings: write, read (validating), stream, and recover truncated files.

A spiralwatch recording is an MCAP file whose messages are JSON (message encoding
``json``) described by JSON Schemas (schema encoding ``jsonschema``), one schema per
topic, so Foxglove and the ``mcap`` CLI open it as is. The topics, schemas, units, time
base, validation rules and the truncated-file behaviour are documented in
docs/data-contract.md; :data:`BUILTIN_SCHEMAS` holds the schema dicts.

Writing: :func:`write_mcap` (a whole table at once) and :class:`McapSink` (streaming,
with periodic flushes so a crash loses at most the current chunk). Reading:
:func:`read_mcap` (everything, as a :class:`~monitor.io.records.Recording`),
:func:`iter_samples` and :func:`iter_messages` (file order, for replay). The readers
scan the file record by record with their own reader (mcap's ``make_reader`` fails on a
file without a summary), so a file cut by a crash yields every complete message and
says what was lost; :func:`recover_mcap` rewrites such a file into a valid one.

Validation (:class:`SampleValidator`) is shared with the CSV reader: samples that are
not finite, have a negative amplitude or speed, a phase lag outside [0, 360), an unknown
quality or probe, go back in time for their probe, or repeat a sample exactly are
rejected and counted (:class:`ReadCounter`), never silently accepted nor fatal.
"""

from __future__ import annotations

import heapq
import json
import math
import time
from pathlib import Path

import numpy as np
from mcap.records import Channel, Message, Schema

from monitor.io.records import (
    EVENT_KINDS,
    SAMPLE_COLUMNS,
    SCHEMA_VERSION,
    TOPIC_EVENTS,
    TOPIC_METADATA,
    TOPIC_STATE,
    TOPIC_TRUTH,
    TOPIC_VECTORS,
    DataError,
    Event,
    Metadata,
    ProbeInfo,
    Recording,
    Sample,
    SampleTable,
    samples_frame,
)
from monitor.io.scan import _Scan
from monitor.io.schemas import _STATE_FIELDS, BUILTIN_SCHEMAS, MESSAGE_ENCODING, PROFILE, SCHEMA_ENCODING
from monitor.io.validate import ReadCounter, SampleValidator

__all__ = [
    "BUILTIN_SCHEMAS",
    "McapSink",
    "ReadCounter",
    "SampleValidator",
    "iter_messages",
    "iter_samples",
    "read_mcap",
    "samples_frame",
    "write_mcap",
]


# --------------------------------------------------------------------------- small helpers


def _ns(t) -> int:
    """MCAP log time in ns of ``t`` seconds; DataError outside the uint64 range."""
    t = float(t)
    if not math.isfinite(t):
        raise DataError(f"message time {t!r} is not finite; MCAP log times are ns since the epoch")
    if not 0.0 <= t < 1.8e10:  # before int(): t * 1e9 overflows to inf for huge t
        raise DataError(f"message time {t!r} s is outside the MCAP range (0 .. 1.8e10 s since 1970)")
    return min(int(t * 1e9), (1 << 64) - 1)


def _clean(obj, where="message"):
    """Plain JSON types: numpy scalars/arrays converted, non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v, where) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist(), where)
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (complex, np.complexfloating)):
        raise DataError(f"{where}: complex value {obj!r} is not JSON; write real and imaginary parts as two fields")
    if isinstance(obj, Path):
        return str(obj)
    raise DataError(f"{where}: value {obj!r} of type {type(obj).__name__} is not JSON-encodable")


def _fnum(v):
    """float or None (NaN/inf) for JSON."""
    v = float(v)
    return v if math.isfinite(v) else None


def _dumps(d) -> bytes:
    return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()


def _sample_tuples(samples):
    """(t, probe, A, phi, speed, quality) tuples from a DataFrame or an iterable of Sample."""
    import pandas as pd  # here, not at import: reading a recording for the diagnosis needs no pandas

    if isinstance(samples, pd.DataFrame):
        missing = [c for c in SAMPLE_COLUMNS[:5] if c not in samples.columns]
        if missing:
            raise DataError(f"sample table lacks column(s) {', '.join(missing)}; "
                            f"needs {', '.join(SAMPLE_COLUMNS)} (quality optional)")
        n = len(samples)
        q = samples["quality"].tolist() if "quality" in samples.columns else ["good"] * n
        return list(zip(samples["t_s"].astype(float).tolist(), [str(p) for p in samples["probe"].tolist()],
                        samples["amplitude_um_pp"].astype(float).tolist(),
                        samples["phase_lag_deg"].astype(float).tolist(),
                        samples["speed_rpm"].astype(float).tolist(), [str(x) for x in q]))
    out = []
    for s in samples:
        if not isinstance(s, Sample):
            raise DataError(f"expected Sample objects or a DataFrame, got {type(s).__name__}")
        out.append((float(s.t), str(s.probe), float(s.amplitude_um_pp), float(s.phase_lag_deg),
                    float(s.speed_rpm), str(s.quality)))
    return out


def _compression(name):
    """mcap's CompressionType of ``name`` (mcap.writer imported here: with importlib.metadata and
    lz4 it costs tens of milliseconds that reading a recording does not need)."""
    from mcap.writer import CompressionType

    key = "none" if name in (None, "", False) else str(name).lower()
    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if key not in table:
        raise DataError(f"compression {name!r}: use 'zstd', 'lz4' or 'none'")
    return table[key]


def _metadata_dict(md: Metadata) -> dict:
    probes = []
    for p in md.probes:
        if isinstance(p, str):
            p = ProbeInfo(p)
        probes.append({"name": str(p.name), "z_m": None if p.z_m is None else _fnum(p.z_m),
                       "angle_deg": None if p.angle_deg is None else _fnum(p.angle_deg),
                       "kind": str(p.kind), "bearing": None if p.bearing is None else str(p.bearing)})
    return {"version": SCHEMA_VERSION, "machine": str(md.machine), "probes": probes,
            "start_time_s": None if md.start_time is None else _fnum(md.start_time),
            "source": str(md.source or ""), "description": str(md.description or ""),
            "extra": _clean(dict(md.extra or {}), "metadata.extra")}


# --------------------------------------------------------------------------- writing


class McapSink:
    """Streaming MCAP writer of a spiralwatch recording.

    ``metadata`` (a :class:`Metadata`, or None for an anonymous recording) is written as
    the first message, at ``metadata.start_time`` or else at the time of the first
    message. Chunks close when they exceed ``chunk_size`` bytes, on :meth:`flush`, and
    every ``flush_interval_s`` seconds of wall-clock time (None: never), so a crash loses
    at most the data since the last flush; :func:`read_mcap` and :func:`recover_mcap`
    read such a file. Use as a context manager or call :meth:`close` (which writes the
    summary and footer).

    Built-in topics: :meth:`write_sample` (``/vibration/1x``, plus a ``/machine/state``
    message whenever the speed changes) and :meth:`write_event` (``/machine/events``,
    plus ``/machine/state`` for speed, load, field_current and heat_ratio events). Other
    topics: :meth:`register` a JSON schema, then :meth:`write`.
    """

    def __init__(self, path, metadata: Metadata | None = None, compression: str = "zstd",
                 chunk_size: int = 1 << 20, flush_interval_s: float | None = 10.0):
        self.path = Path(path)
        self.metadata = metadata if metadata is not None else Metadata(machine="")
        if not isinstance(self.metadata, Metadata):
            raise DataError(f"metadata must be a records.Metadata, not {type(metadata).__name__}")
        if int(chunk_size) < 1:
            raise DataError(f"chunk_size {chunk_size} must be >= 1 byte")
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise DataError(f"flush_interval_s {flush_interval_s} must be > 0 (or None: no timed flushes)")
        ctype = _compression(compression)
        self.flush_interval_s = flush_interval_s
        self._meta_payload = _metadata_dict(self.metadata)  # fail before creating the file
        self._file = open(self.path, "wb")
        from mcap.writer import Writer

        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=ctype)
        self._writer.start(profile=PROFILE, library="spiralwatch io_mcap (mcap-python)")
        self._schemas: dict[str, tuple[str, dict]] = {}  # topic -> (name, schema) registered, not yet used
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._seq: dict[int, int] = {}
        self._state = {"speed_rpm": None, "load_mw": None, "field_current_a": None, "heat_ratio": None}
        self._meta_written = False
        self._last_flush = time.monotonic()
        self.count = 0
        self.closed = False

    # -- topics

    def register(self, topic: str, schema_name: str, json_schema: dict) -> None:
        """Declare the JSON schema of an extra topic; the MCAP schema and channel are
        written lazily with its first message."""
        if not isinstance(topic, str) or not topic:
            raise DataError(f"topic {topic!r} must be a non-empty string")
        if not isinstance(json_schema, dict):
            raise DataError(f"topic {topic}: the JSON schema must be a dict, not {type(json_schema).__name__}")
        if topic in BUILTIN_SCHEMAS and (schema_name, json_schema) != BUILTIN_SCHEMAS[topic]:
            raise DataError(f"topic {topic} is a built-in topic with schema {BUILTIN_SCHEMAS[topic][0]!r}; "
                            "register extra topics under other names")
        if topic in self._channels and self._channels[topic][1] != schema_name:
            raise DataError(f"topic {topic} already carries schema {self._channels[topic][1]!r}, "
                            f"cannot switch to {schema_name!r}")
        json.dumps(json_schema)  # must be JSON itself
        self._schemas[topic] = (str(schema_name), json_schema)

    def _channel(self, topic: str, schema_name: str | None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            if schema_name is not None and schema_name != ch[1]:
                raise DataError(f"topic {topic} carries schema {ch[1]!r}, not {schema_name!r}")
            return ch[0]
        if topic in self._schemas:
            name, schema = self._schemas[topic]
        elif topic in BUILTIN_SCHEMAS:
            name, schema = BUILTIN_SCHEMAS[topic]
        else:
            name = schema_name or topic.strip("/").replace("/", ".")
            schema = {"title": name, "type": "object"}  # permissive: not registered
        if schema_name is not None and schema_name != name:
            raise DataError(f"topic {topic} is registered with schema {name!r}, not {schema_name!r}")
        sid = self._writer.register_schema(name=name, encoding=SCHEMA_ENCODING,
                                           data=json.dumps(schema, indent=None).encode())
        cid = self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        self._channels[topic] = (cid, name)
        return cid

    # -- messages

    def _check_open(self):
        if self.closed:
            raise DataError(f"{self.path}: the recording is closed")

    def _add(self, topic: str, payload: bytes, t: float, schema_name=None) -> None:
        ns = _ns(t)
        if not self._meta_written:
            self._write_metadata(t)
        cid = self._channel(topic, schema_name)
        seq = self._seq.get(cid, 0) + 1
        self._seq[cid] = seq
        self._writer.add_message(channel_id=cid, log_time=ns, data=payload, publish_time=ns, sequence=seq & 0xFFFFFFFF)
        self.count += 1
        if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def _write_metadata(self, t) -> None:
        self._meta_written = True
        t0 = self.metadata.start_time if self.metadata.start_time is not None else t
        self._add(TOPIC_METADATA, _dumps(self._meta_payload), t0 if t0 is not None else 0.0)

    def _state_update(self, t, **changes) -> None:
        new = dict(self._state)
        new.update(changes)
        if new != self._state:
            self._state = new
            self._add(TOPIC_STATE, _dumps({"version": SCHEMA_VERSION, "t_s": float(t), **{k: v for k, v in new.items()}}), t)

    def write_sample(self, s: Sample) -> None:
        """Write one 1x vector (non-finite values are written as null; readers reject them)."""
        self._check_open()
        self._write_tuple((s.t, s.probe, s.amplitude_um_pp, s.phase_lag_deg, s.speed_rpm, s.quality))

    def _write_tuple(self, row) -> None:
        t, probe, a, phi, speed, quality = row
        t = float(t)
        sp = _fnum(speed)
        if sp != self._state["speed_rpm"]:
            self._state_update(t, speed_rpm=sp)
        self._add(TOPIC_VECTORS, _dumps({"version": SCHEMA_VERSION, "t_s": t, "probe": str(probe),
                                         "amplitude_um_pp": _fnum(a), "phase_lag_deg": _fnum(phi),
                                         "speed_rpm": sp, "quality": str(quality)}), t)

    def write_event(self, e: Event) -> None:
        """Write one event; speed/load/field_current/heat_ratio events also update the state."""
        self._check_open()
        t = float(e.t)
        value = None if e.value is None else _fnum(e.value)
        self._add(TOPIC_EVENTS, _dumps({"version": SCHEMA_VERSION, "t_s": t, "kind": str(e.kind),
                                        "value": value, "text": str(e.text or "")}), t)
        field = _STATE_FIELDS.get(e.kind)
        if field is not None and value is not None:
            self._state_update(t, **{field: value})

    def write(self, topic: str, schema_name: str, payload: dict, t: float) -> None:
        """Write ``payload`` (a JSON-able dict; numpy values converted, NaN -> null) on
        ``topic`` at time ``t`` (s since the epoch). A topic never :meth:`register`-ed
        gets a permissive schema ``{"title": schema_name, "type": "object"}``."""
        self._check_open()
        if not isinstance(payload, dict):
            raise DataError(f"topic {topic}: message must be a dict, not {type(payload).__name__}")
        self._add(topic, _dumps(_clean(payload, topic)), t, schema_name)

    def _write_truth(self, row: dict) -> None:
        t = row["t_s"]
        self._add(TOPIC_TRUTH, _dumps({"version": SCHEMA_VERSION, **_clean(row, TOPIC_TRUTH)}), t)

    # -- file

    def flush(self) -> None:
        """Close the current chunk and write it to disk (readable after a crash)."""
        if self.closed:
            return
        self._writer.flush()
        self._file.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self.closed:
            return
        try:
            if not self._meta_written:
                self._write_metadata(None)
            self._writer.finish()
        finally:
            self.closed = True
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def write_mcap(path, samples, *, events=(), metadata: Metadata | None = None, truth=None,
               compression: str = "zstd", chunk_size: int = 1 << 20) -> int:
    """Write a recording to ``path``; returns the number of messages written.

    ``samples``: DataFrame with :data:`SAMPLE_COLUMNS` (quality optional) or an iterable
    of :class:`Sample`, written in the given order; ``events``: iterable of
    :class:`Event`; ``metadata``: written first on ``/metadata``; ``truth``: optional
    DataFrame with a ``t_s`` column, one ``/truth`` message per row. Events and truth
    rows are merged into the sample stream by time (events first at equal times). The
    writer records values as given (NaN as null); the readers validate.
    """
    rows = _sample_tuples(samples)
    evs = list(events)
    for e in evs:
        if not isinstance(e, Event):
            raise DataError(f"events must be Event objects, got {type(e).__name__}")
    evs.sort(key=lambda e: float(e.t))
    truth_rows = []
    if truth is not None:
        import pandas as pd

        if not isinstance(truth, pd.DataFrame):
            raise DataError(f"truth must be a DataFrame, not {type(truth).__name__}")
        if "t_s" not in truth.columns:
            raise DataError(f"truth table needs a t_s column (has {', '.join(map(str, truth.columns))})")
        for c in truth.columns:
            if truth[c].dtype.kind in "cMm":
                raise DataError(f"truth column {c!r} has dtype {truth[c].dtype}: use numbers, strings or booleans")
        truth_rows = truth.to_dict("records")
    md = metadata
    stream = heapq.merge(((float(e.t), 0, e) for e in evs), ((r[0], 1, r) for r in rows),
                         ((float(r["t_s"]), 2, r) for r in truth_rows), key=lambda x: x[0])
    with McapSink(path, md, compression=compression, chunk_size=chunk_size, flush_interval_s=None) as sink:
        for _t, kind, item in stream:
            if kind == 0:
                sink.write_event(item)
            elif kind == 1:
                sink._write_tuple(item)
            else:
                sink._write_truth(item)
    return sink.count


# --------------------------------------------------------------------------- record-level scan


# --------------------------------------------------------------------------- decoding


def _num(d, key):
    """float (None -> nan) or raise KeyError/TypeError."""
    v = d[key]
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{key} is {type(v).__name__}, not a number")
    try:
        return float(v)
    except OverflowError:  # a JSON integer beyond the float range
        raise ValueError(f"{key} = {str(v)[:20]}... is beyond the float range") from None


def _str(d, key):
    v = d[key]
    if not isinstance(v, str):
        raise TypeError(f"{key} is {type(v).__name__}, not a string")
    return v


def _decode_metadata(d) -> Metadata:
    probes = []
    for p in d.get("probes") or []:
        if not isinstance(p, dict) or not isinstance(p.get("name"), str):
            raise TypeError("probes[] entry without a name")
        z = p.get("z_m")
        ang = p.get("angle_deg")
        probes.append(ProbeInfo(name=p["name"], z_m=None if z is None else float(z),
                                angle_deg=None if ang is None else float(ang),
                                kind=str(p.get("kind") or "relative"), bearing=p.get("bearing")))
    st = d.get("start_time_s")
    extra = d.get("extra") or {}
    if not isinstance(extra, dict):
        raise TypeError("extra is not an object")
    return Metadata(machine=_str(d, "machine"), probes=tuple(probes), start_time=None if st is None else float(st),
                    source=str(d.get("source") or ""), description=str(d.get("description") or ""), extra=extra)


_DECODE = json.JSONDecoder().decode  # what json.loads uses for a str with no options


def _loads(data: bytes):
    """json.loads(data): a message starting with "{" and no NUL second byte is UTF-8 for
    json.detect_encoding, so it is decoded directly (no encoding sniffing per message)."""
    if data[:1] == b"{" and data[1:2] != b"\x00":
        return _DECODE(data.decode("utf-8", "surrogatepass"))
    return json.loads(data)


def _fast_row(d):
    """The sample tuple of a ``/vibration/1x`` message whose fields are all present and of the
    plain types (float numbers, a non-empty probe and quality string), else None: the same
    values :func:`_num` and :func:`_str` give, without their checks per field."""
    try:
        t, probe, a = d["t_s"], d["probe"], d["amplitude_um_pp"]
        phi, speed, quality = d["phase_lag_deg"], d["speed_rpm"], d["quality"]
    except KeyError:
        return None
    if (type(t) is float and type(a) is float and type(phi) is float and type(speed) is float
            and type(probe) is str and probe and type(quality) is str):
        return (t, probe, a, phi, speed, quality)
    return None


def _iter_raw(path, counter: ReadCounter, probes=None):
    """(topic, t, kind, payload) in file order; kind 'sample' payloads are validated
    tuples, 'event' Event, 'metadata' Metadata, 'truth' dict, 'other' decoded JSON dict
    (or raw bytes when not JSON)."""
    scan = _Scan(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    validator = SampleValidator(counter, probes)
    have_probe_arg = probes is not None
    seen_meta = False
    n = 0
    try:
        for rec in scan.records():
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
                continue
            if isinstance(rec, Channel):
                if rec.topic in BUILTIN_SCHEMAS and rec.message_encoding != MESSAGE_ENCODING:
                    raise DataError(f"{path}: topic {rec.topic} uses message encoding {rec.message_encoding!r}; "
                                    f"spiralwatch reads and writes {MESSAGE_ENCODING!r} (docs/data-contract.md)")
                channels[rec.id] = rec
                continue
            if not isinstance(rec, Message):
                continue
            n += 1
            counter.messages = n
            ch = channels.get(rec.channel_id)
            if ch is None:
                counter.reject("malformed message", f"message {n} (channel {rec.channel_id} was never declared)")
                continue
            topic = ch.topic
            counter.topics[topic] = counter.topics.get(topic, 0) + 1
            builtin = topic in BUILTIN_SCHEMAS
            try:
                d = _loads(rec.data)
            except (ValueError, UnicodeDecodeError, RecursionError) as err:
                if builtin:
                    why = "JSON nested too deeply" if isinstance(err, RecursionError) else "not JSON"
                    counter.reject("malformed message", f"message {n} ({topic}: {why})")
                else:
                    yield topic, rec.log_time / 1e9, "other", rec.data
                continue
            if not builtin:
                yield topic, rec.log_time / 1e9, "other", d
                continue
            try:
                if not isinstance(d, dict):
                    raise TypeError("not a JSON object")
                if d.get("version") != SCHEMA_VERSION:
                    counter.reject("unsupported version", f"message {n} ({topic}: version {d.get('version')!r})")
                    continue
                if topic == TOPIC_VECTORS:
                    row = _fast_row(d)
                    if row is None:  # the general decoding (ints, nulls, missing or mistyped fields)
                        t = _num(d, "t_s") if "t_s" in d else rec.log_time / 1e9
                        probe = _str(d, "probe")
                        if not probe:
                            raise TypeError("empty probe name")
                        row = (t, probe, _num(d, "amplitude_um_pp"), _num(d, "phase_lag_deg"),
                               _num(d, "speed_rpm"), _str(d, "quality"))
                    why = validator.reason(*row)  # = validator.check(*row, f"message {n}")
                    if why is None:
                        validator.record(*row)
                        yield topic, row[0], "sample", row
                    else:
                        counter.reject(why, f"message {n}")
                    continue
                t = _num(d, "t_s") if "t_s" in d else rec.log_time / 1e9
                if topic == TOPIC_EVENTS:
                    kind = _str(d, "kind")
                    if kind not in EVENT_KINDS:
                        counter.reject("unknown event kind", f"message {n} (kind {kind!r})")
                        continue
                    v = d.get("value")
                    if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                        raise TypeError("value is not a number")
                    if not math.isfinite(t):
                        counter.reject("nan", f"message {n}")
                        continue
                    yield topic, t, "event", Event(t, kind, None if v is None else float(v), str(d.get("text") or ""))
                elif topic == TOPIC_METADATA:
                    md = _decode_metadata(d)
                    if not seen_meta:
                        seen_meta = True
                        if not have_probe_arg and md.probes:
                            validator.set_probes(md.probe_names())
                        yield topic, t, "metadata", md
                elif topic == TOPIC_TRUTH:
                    row = {k: v for k, v in d.items() if k != "version"}
                    row["t_s"] = t
                    yield topic, t, "truth", row
                else:  # TOPIC_STATE: informational
                    yield topic, t, "state", d
            except (KeyError, TypeError, ValueError, AttributeError, OverflowError, RecursionError) as err:
                what = f"missing field {err}" if isinstance(err, KeyError) else str(err)[:200]
                counter.reject("malformed message", f"message {n} ({topic}: {what})")
    finally:
        counter.truncated = scan.truncated
        counter.lost = scan.lost_text()


def iter_messages(path, *, probes=None, report: ReadCounter | None = None):
    """Decoded messages in file order as ``(topic, t, obj)``: obj is a :class:`Metadata`
    (``/metadata``), a validated :class:`Sample` (``/vibration/1x``; rejects are skipped
    and counted in ``report``), an :class:`Event`, a dict (``/truth``, ``/machine/state``
    and other JSON topics) or bytes (non-JSON topics)."""
    counter = report if report is not None else ReadCounter(str(path))
    for topic, t, kind, obj in _iter_raw(path, counter, probes):
        if kind == "sample":
            yield topic, t, Sample(*obj)
        else:
            yield topic, t, obj


def iter_samples(path, *, probes=None, report: ReadCounter | None = None):
    """Validated :class:`Sample` objects in file order (streaming replay).

    Pass a :class:`ReadCounter` as ``report`` to learn what was rejected and whether the
    file was truncated (``report.report()`` once the generator is exhausted)."""
    counter = report if report is not None else ReadCounter(str(path))
    for _topic, _t, kind, obj in _iter_raw(path, counter, probes):
        if kind == "sample":
            yield Sample(*obj)


def read_mcap(path, *, probes=None, frame: bool = True) -> Recording:
    """Read a whole recording (validated; see :class:`SampleValidator`).

    Samples come back sorted by time (ties in file order), events sorted by time, the
    first ``/metadata`` message, the truth table (or None). A truncated file yields every
    complete message with ``report.truncated`` and ``report.lost`` set; only a file that
    is not MCAP at all (or uses another message encoding) raises :class:`DataError`.
    ``frame=False``: the samples as a :class:`~monitor.io.records.SampleTable` and the
    truth as a tuple of row dicts (sorted by time), without importing pandas.
    """
    counter = ReadCounter(str(path))
    rows, events, truth = [], [], []
    md = None
    for _topic, _t, kind, obj in _iter_raw(path, counter, probes):
        if kind == "sample":
            rows.append(obj)
        elif kind == "event":
            events.append(obj)
        elif kind == "truth":
            truth.append(obj)
        elif kind == "metadata":
            md = obj
    events.sort(key=lambda e: e.t)
    if not frame:
        truth.sort(key=lambda r: r["t_s"])  # stable, as the DataFrame's sort below
        return Recording(samples=SampleTable.from_rows(rows), events=tuple(events), metadata=md,
                         truth=tuple(truth) or None, report=counter.report())
    tdf = None
    if truth:
        import pandas as pd

        tdf = pd.DataFrame.from_records(truth)
        if not tdf["t_s"].is_monotonic_increasing:
            tdf = tdf.sort_values("t_s", kind="stable").reset_index(drop=True)
    return Recording(samples=samples_frame(rows), events=tuple(events), metadata=md, truth=tdf,
                     report=counter.report())


# --------------------------------------------------------------------------- recovery


