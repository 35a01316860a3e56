"""CSV recordings as historians and condition-monitoring systems export them.

Two layouts (docs/data-contract.md has the full rules and example rows):

LONG  one row per sample: time, probe, amplitude, phase, speed [, status]
WIDE  one row per time stamp: time [, speed] [, status], then per probe an amplitude
      column and a phase column ("NDE X amp", "NDE X phase", or the canonical
      "NDE X_amplitude_um_pp", "NDE X_phase_lag_deg" [, "NDE X_quality"])

Header names are matched case-insensitively with synonyms (time/timestamp/t_s,
probe/point/channel/tag, amplitude/amp/ampl/magnitude, phase/phase_lag, speed/rpm,
status/quality) and an optional unit in brackets or as suffix words ("Amplitude (mil
pp)", "amp_um_0-pk", "Speed [Hz]", "phase lead"), which are converted to um pp, degrees
of phase lag and rpm. Times are ISO 8601 (naive = UTC) or seconds since the epoch;
sampling may be irregular. Rows that cannot be parsed are rejected with their row number
("row 17": line 17 of the file, the header being row 1); the samples then go through the
same validation as MCAP samples (:class:`monitor.io.mcapfile.SampleValidator`).
"""

from __future__ import annotations

import csv
import json
import math
import re
import warnings
from datetime import datetime, timezone
from pathlib import Path

from monitor.io.mcapfile import (
    ReadCounter,
    SampleValidator,
    _decode_metadata,
    _metadata_dict,
    _sample_tuples,
    samples_frame,
)
from monitor.io.records import DataError, Metadata, ProbeInfo, Recording, SampleTable
from monitor.io.atomic import atomic_path

__all__ = ["read_csv", "write_csv", "parse_time", "LONG_HEADER"]

#: prefix of the comment line in which write_csv keeps the recording's metadata (JSON)
METADATA_PREFIX = "# spiralwatch-metadata: "

#: header of write_csv(layout="long")
LONG_HEADER = ("time", "t_s", "probe", "amplitude_um_pp", "phase_lag_deg", "speed_rpm", "quality")

# --------------------------------------------------------------------------- header vocabulary

_ROLE_WORDS = {
    "time": {"time", "timestamp", "datetime", "date", "ts", "t", "utc", "epoch", "stamp", "tstamp"},
    "probe": {"probe", "point", "channel", "tag", "sensor", "transducer", "measurement", "pickup"},
    "amplitude": {"amplitude", "amp", "ampl", "magnitude", "mag", "amplitud"},
    "phase": {"phase", "ph", "angle"},
    "speed": {"speed", "rpm", "rotational", "revolutions"},
    "quality": {"status", "quality", "qual", "flag", "state", "valid", "validity"},
}
_WORD_ROLE = {w: r for r, ws in _ROLE_WORDS.items() for w in ws}
#: words that may precede a role word ("shaft speed", "1x amp", "unix time", "probe name")
_PREFIX_WORDS = {"1x", "shaft", "running", "machine", "rotor", "sample", "unix", "sampling", "record",
                 "recorded", "filtered", "vector", "nx"}
#: words that may follow a role word: units and qualifiers
_UNIT_WORDS = {"um", "µm", "μm", "micron", "microns", "micrometer", "micrometers", "micrometre", "mil", "mils",
               "pp", "pkpk", "p", "pk", "peak", "0", "rms", "deg", "degree", "degrees", "rad", "radian", "radians",
               "lag", "lead", "rpm", "hz", "r", "min", "s", "sec", "secs", "second", "seconds", "ms", "utc", "iso",
               "8601", "z", "1x", "value", "name", "id", "stamp", "time", "of", "day", "flag", "code", "lag_deg",
               "mm", "in", "ips", "g", "rev", "revs", "date"}
_SPLIT = re.compile(r"[\s_\-./:,;()\[\]{}]+")
_UNIT_BRACKET = re.compile(r"\s*[\(\[\{]([^\)\]\}]*)[\)\]\}]\s*$")

_CANON_SUFFIX = {"_amplitude_um_pp": "amplitude", "_phase_lag_deg": "phase", "_quality": "quality"}

_QUALITY_WORDS = {
    "": "good", "good": "good", "ok": "good", "valid": "good", "normal": "good", "g": "good", "true": "good",
    "suspect": "suspect", "uncertain": "suspect", "questionable": "suspect", "doubtful": "suspect", "s": "suspect",
    "bad": "bad", "invalid": "bad", "fault": "bad", "error": "bad", "failed": "bad", "b": "bad", "false": "bad",
}


def _tokens(text: str) -> list[str]:
    return [w for w in _SPLIT.split(text.strip().lower()) if w]


class _Col:
    """A recognized column: role, optional probe (wide), unit conversion."""

    def __init__(self, index, header, role, probe=None, units=()):
        self.index = index
        self.header = header
        self.role = role
        self.probe = probe
        self.units = tuple(units)
        self.scale = 1.0
        self.offset_lead = False  # phase given as lead: lag = -lead mod 360
        self.seconds = False  # time column is numeric seconds by name
        self.time_scale = 1.0


def _split_header(h: str):
    """(name text, unit tokens) of a header: a trailing bracketed unit is removed."""
    unit = []
    m = _UNIT_BRACKET.search(h)
    if m:
        unit = _tokens(m.group(1))
        h = h[:m.start()]
    return h, unit


def _role_at(tokens):
    """(role, index of the role word) when ``tokens`` end in role word + unit words."""
    for i in range(len(tokens) - 1, -1, -1):
        w = tokens[i]
        if w in _WORD_ROLE and all(x in _UNIT_WORDS for x in tokens[i + 1:]):
            # "time" is also a unit word ("sample time"); prefer the last role word
            return _WORD_ROLE[w], i
        if w not in _UNIT_WORDS:
            return None, None
    return None, None


def _classify_long(index, header):
    """A column of the long layout: the whole header is [prefix] role [units]."""
    name, unit = _split_header(header)
    toks = _tokens(name)
    if not toks:
        return None
    # prefer the first role word whose neighbours are all prefix/unit words
    for i, w in enumerate(toks):
        if w in _WORD_ROLE and all(x in _PREFIX_WORDS or x in _WORD_ROLE for x in toks[:i]) \
                and all(x in _UNIT_WORDS for x in toks[i + 1:]):
            if any(x in _WORD_ROLE and _WORD_ROLE[x] != _WORD_ROLE[w] and _WORD_ROLE[x] != "time"
                   for x in toks[:i]):
                continue
            return _make_col(index, header, _WORD_ROLE[w], None, toks[i + 1:] + unit)
    return None


def _classify_wide(index, header):
    """A per-probe column of the wide layout: <probe><sep><role>[units]."""
    low = header.strip().lower()
    for suf, role in _CANON_SUFFIX.items():
        if low.endswith(suf) and len(low) > len(suf):
            probe = header.strip()[:-len(suf)].strip()
            if probe:
                return _make_col(index, header, role, probe, _tokens(suf)[1:])
    name, unit = _split_header(header)
    # locate the role word in the original text to keep the probe name verbatim
    spans = [(m.group(0).lower(), m.start(), m.end()) for m in re.finditer(r"[^\s_\-./:,;()\[\]{}]+", name)]
    toks = [s[0] for s in spans]
    role, i = _role_at(toks)
    if role not in ("amplitude", "phase", "quality") or i == 0:
        return None
    j = i
    while j > 1 and toks[j - 1] in ("1x", "nx", "vector", "filtered"):  # "NDE X 1X Amp"
        j -= 1
    probe = name[:spans[j][1]].rstrip(" _-./:")
    if not probe:
        return None
    return _make_col(index, header, role, probe, toks[i + 1:] + unit)


class UnitWarning(UserWarning):
    """A CSV column whose unit or convention the reader had to assume."""


def _assumed(col, path) -> None:
    """Warn when an amplitude or phase header leaves its convention unsaid."""
    u = set(col.units)
    if col.role == "amplitude":
        length = bool(u & {"um", "µm", "μm", "micron", "microns", "micrometer", "micrometers", "micrometre", "mil",
                           "mils"})
        kind = bool(u & {"pp", "pkpk", "p", "pk", "peak", "0", "rms"})
        if not (length and kind):
            warnings.warn(f"{path}: amplitude column {col.header!r} does not say its unit; assumed "
                          f"{'' if length else 'um '}{'' if kind else 'peak-to-peak'} (write e.g. "
                          f"'{col.header} (um pp)')", UnitWarning, stacklevel=3)
    elif col.role == "phase" and not u & {"lag", "lead", "lag_deg"}:
        warnings.warn(f"{path}: phase column {col.header!r} does not say lag or lead; assumed degrees of phase lag "
                      f"(API 670; write e.g. '{col.header} (deg lag)')", UnitWarning, stacklevel=3)


def _make_col(index, header, role, probe, units):
    c = _Col(index, header, role, probe, units)
    u = set(units)
    if role == "amplitude":
        bad = [x for x in units if x not in _UNIT_WORDS or x in ("s", "sec", "ips", "g", "rad", "deg", "hz", "rpm",
                                                                "ms", "mm")]
        if bad or "in" in u:
            raise DataError(f"amplitude column {header!r}: unit {' '.join(units)!r} is not a displacement; "
                            "spiralwatch needs um or mil, peak-to-peak, 0-peak or rms (docs/data-contract.md)")
        scale = 25.4 if ("mil" in u or "mils" in u) else 1.0
        n_p = sum(x in ("p", "pk") for x in units)
        pp = "pp" in u or "pkpk" in u or n_p >= 2
        if "rms" in u:
            scale *= 2.0 * math.sqrt(2.0)
        elif not pp and ("0" in u or n_p == 1 or "peak" in u):
            scale *= 2.0
        c.scale = scale
    elif role == "phase":
        if u & {"um", "mil", "mils", "rpm", "hz", "s", "ms"}:
            raise DataError(f"phase column {header!r}: unit {' '.join(units)!r} is not an angle; use degrees")
        if "lead" in u:
            c.offset_lead = True
        if u & {"rad", "radian", "radians"}:
            c.scale = 180.0 / math.pi
    elif role == "speed":
        if "hz" in u:
            c.scale = 60.0
        elif u & {"rad"} and u & {"s", "sec"}:
            c.scale = 30.0 / math.pi
        elif u & {"um", "mil", "deg", "ms"}:
            raise DataError(f"speed column {header!r}: unit {' '.join(units)!r} is not a speed; use rpm or Hz")
    elif role == "time":
        if "ms" in u:
            c.seconds, c.time_scale = True, 1e-3
        elif u & {"s", "sec", "secs", "second", "seconds"} or header.strip().lower() in ("t", "t_s", "epoch"):
            c.seconds = True
    return c


# --------------------------------------------------------------------------- cell parsers


def parse_time(text: str, scale: float = 1.0) -> float | None:
    """Seconds since the epoch from ISO 8601 (naive = UTC) or a number of seconds
    (times ``scale``); None when neither."""
    s = text.strip()
    if not s:
        return None
    try:
        return float(s) * scale
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(s)
    except ValueError:
        return None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


class _Num:
    def __init__(self, decimal_comma: bool):
        self.decimal_comma = decimal_comma

    def __call__(self, text: str) -> float | None:
        s = text.strip()
        try:
            return float(s)
        except ValueError:
            if self.decimal_comma and "," in s:
                try:
                    return float(s.replace(",", "."))
                except ValueError:
                    return None
            return None


def _quality(text: str) -> str:
    s = text.strip().lower()
    return _QUALITY_WORDS.get(s, s)


# --------------------------------------------------------------------------- reading


def _open_text(path):
    raw = Path(path).read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("cp1252", errors="replace")


def _split_lines(lines, delim, first):
    """(line number, cells) of each line, or (line number, None, reason) when the CSV
    module cannot split it. One physical line is one row: a quote left open (or a field
    over ``csv.field_size_limit()``, 128 KiB) spoils that row only, not the rest of the file."""
    out = []
    reader = csv.reader(lines, delimiter=delim)
    try:
        rows = list(reader)
    except csv.Error:
        rows = None
    fast = rows is not None and len(rows) == len(lines) and not lines[-1].count('"') % 2
    if fast and not any("\n" in c or "\r" in c for r in rows for c in r):
        return [(first + i, cells, None) for i, cells in enumerate(rows)]
    for i, line in enumerate(lines):  # slow path: something spans lines or breaks the reader
        try:
            cells = next(csv.reader((line.rstrip("\r\n"),), delimiter=delim), [])
        except csv.Error as err:
            out.append((first + i, None, f"cannot split the row: {err}"))
            continue
        if line.count('"') % 2:
            out.append((first + i, None, "a quoted field is not closed on its line"))
            continue
        out.append((first + i, cells, None))
    return out


def _rows(path):
    """(header, [(line number, cells)], delimiter, header line, [(line number, reason)])
    of the data lines; rows the CSV module cannot split are returned as rejects."""
    text = _open_text(path)
    lines = text.splitlines()
    hi = 0
    while hi < len(lines) and (not lines[hi].strip() or lines[hi].lstrip().startswith("#")):
        hi += 1
    if hi >= len(lines):
        raise DataError(f"{path}: no header line (the file is empty or only comments)")
    meta = [ln[len(METADATA_PREFIX):] for ln in lines[:hi] if ln.startswith(METADATA_PREFIX)]
    head = lines[hi]
    counts = {d: head.count(d) for d in (",", ";", "\t", "|")}
    delim = max(counts, key=counts.get)
    if counts[delim] == 0:
        delim = ","
    split = _split_lines(lines[hi:], delim, hi + 1)
    if split[0][1] is None:
        raise DataError(f"{path}: cannot read the header line {hi + 1}: {split[0][2]}")
    header = [h.strip() for h in split[0][1]]
    out, bad = [], []
    for line, cells, why in split[1:]:
        if cells is None:
            bad.append((line, why))
            continue
        if not cells or all(not c.strip() for c in cells):
            continue
        if cells[0].lstrip().startswith("#"):
            continue
        out.append((line, cells))
    return header, out, delim, hi + 1, bad, meta[0] if meta else None


def _read_metadata(text, path):
    """The Metadata a write_csv comment line holds, or None (with a warning if unreadable)."""
    try:
        d = json.loads(text)
        if not isinstance(d, dict):
            raise TypeError("not a JSON object")
        return _decode_metadata(d)
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as err:
        warnings.warn(f"{path}: the spiralwatch-metadata comment line is unreadable ({str(err)[:100]}); ignored",
                      UnitWarning, stacklevel=3)
        return None


def _detect(header, layout):
    long_cols = [_classify_long(i, h) for i, h in enumerate(header)]
    roles = {}
    for c in long_cols:
        if c is not None:
            roles.setdefault(c.role, []).append(c)
    wide_cols = []
    for i, h in enumerate(header):
        if long_cols[i] is not None:  # a whole-header role ("time", "1X Amp"): no probe prefix
            continue
        wc = _classify_wide(i, h)
        if wc is not None:
            wide_cols.append(wc)
    if layout == "auto":
        if "probe" in roles:
            layout = "long"
        elif wide_cols:
            layout = "wide"
        else:
            raise DataError(
                "cannot tell the CSV layout from the header "
                f"{', '.join(repr(h) for h in header)}: a long file needs time, probe, amplitude, phase "
                "(and speed) columns, a wide file time plus '<probe> amplitude'/'<probe> phase' pairs "
                "(docs/data-contract.md)")
    if layout not in ("long", "wide"):
        raise DataError(f"layout {layout!r}: use 'auto', 'long' or 'wide'")
    return layout, roles, wide_cols


def _time_cols(roles, header, path):
    times = roles.get("time", [])
    if not times:
        raise DataError(f"{path}: no time column (looked for time, timestamp, t_s, datetime; header: "
                        f"{', '.join(repr(h) for h in header)})")
    secs = [c for c in times if c.seconds]
    isos = [c for c in times if not c.seconds]
    if len(secs) > 1 or len(isos) > 1:
        raise DataError(f"{path}: several time columns ({', '.join(repr(c.header) for c in times)}); keep one "
                        "ISO time column and/or one seconds column (t_s)")
    # prefer the exact seconds column, fall back to the ISO one cell by cell
    return [c for c in (secs[:1] + isos[:1])]


def _one(roles, role, path, required=True, what=None):
    cols = roles.get(role, [])
    if len(cols) > 1:
        raise DataError(f"{path}: columns {', '.join(repr(c.header) for c in cols)} all look like the "
                        f"{what or role} column; rename all but one")
    if not cols and required:
        raise DataError(f"{path}: no {what or role} column")
    return cols[0] if cols else None


def _cell(cells, col):
    return cells[col.index] if col is not None and col.index < len(cells) else ""


def _row_time(cells, tcols, where):
    for c in tcols:
        txt = cells[c.index] if c.index < len(cells) else ""
        if txt.strip():
            t = parse_time(txt, c.time_scale)
            if t is None:
                return None, f"{where} ({c.header} {txt.strip()!r} is not ISO 8601 or seconds)"
            return t, None
    return None, f"{where} (no time)"


def read_csv(path, *, layout: str = "auto", probes=None, speed_rpm: float | None = None,
             frame: bool = True) -> Recording:
    """Read a long or wide CSV export (``layout`` "auto" detects it).

    ``probes``: the known probe names (others are rejected as "unknown probe");
    ``speed_rpm``: the speed to use when the file has no speed column (required then).
    An empty speed cell repeats the last speed of the file (historians store on change).
    Returns a Recording whose samples are sorted by time and whose report counts every
    rejected row or sample with its row number (``frame=False``: the samples as a
    :class:`~monitor.io.records.SampleTable`, without pandas).
    """
    path = Path(path)
    header, rows, delim, header_line, unsplit, meta_text = _rows(path)
    meta = _read_metadata(meta_text, path) if meta_text is not None else None
    if probes is None and meta is not None and meta.probes:
        probes = meta.probe_names()
    layout, roles, wide_cols = _detect(header, layout)
    num = _Num(decimal_comma=(delim != ","))
    counter = ReadCounter(str(path))
    for line, why in unsplit:
        counter.reject("malformed row", f"row {line} ({why})")
    tcols = _time_cols(roles, header, path)
    speed_col = _one(roles, "speed", path, required=False)
    if speed_col is None and speed_rpm is None:
        raise DataError(f"{path}: no speed column (looked for speed, rpm, speed_rpm); give the speed "
                        "(read_csv(speed_rpm=...), or --speed-rpm on the command line)")
    if speed_rpm is not None and not (math.isfinite(float(speed_rpm)) and float(speed_rpm) >= 0):
        raise DataError(f"speed_rpm {speed_rpm!r} must be a finite number >= 0")
    ncols = len(header)
    cand = []  # (t, probe, A, phi, speed, quality, where)
    last_speed = None
    phase_seen: dict = {}  # phase column header -> [values read, negative values]

    def speed_of(cells, where):
        nonlocal last_speed
        if speed_col is None:
            return float(speed_rpm), None
        txt = _cell(cells, speed_col).strip()
        if not txt:
            if last_speed is not None:
                return last_speed, None
            if speed_rpm is not None:
                return float(speed_rpm), None
            return None, f"{where} (no speed and none before)"
        v = num(txt)
        if v is None:
            return None, f"{where} ({speed_col.header} {txt!r} is not a number)"
        v *= speed_col.scale
        last_speed = v
        return v, None

    def row_time(cells, where):
        """The row's time, or None (rejected and counted) for a wrong field count or a bad time."""
        if len(cells) != ncols and not (len(cells) > ncols and all(not c.strip() for c in cells[ncols:])):
            counter.reject("malformed row", f"{where} ({len(cells)} fields, the header has {ncols})")
            return None
        t, err = _row_time(cells, tcols, where)
        if err:
            counter.reject("malformed row", err)
            return None
        return t

    def fix_phase(col, v):
        seen = phase_seen.setdefault(col.header, [0, 0])
        seen[0] += 1
        seen[1] += v < 0
        v *= col.scale
        if col.offset_lead:
            v = (-v) % 360.0
        return v

    if layout == "long":
        pcol = _one(roles, "probe", path)
        acol = _one(roles, "amplitude", path)
        phcol = _one(roles, "phase", path)
        _assumed(acol, path), _assumed(phcol, path)
        qcol = _one(roles, "quality", path, required=False)
        for line, cells in rows:
            where = f"row {line}"
            t = row_time(cells, where)
            if t is None:
                continue
            probe = cells[pcol.index].strip()
            if not probe:
                counter.reject("malformed row", f"{where} (no probe)")
                continue
            vals, err = [], None
            for col in (acol, phcol):
                txt = cells[col.index].strip()
                v = num(txt) if txt else None
                if v is None:
                    err = f"{where} ({col.header} {txt!r} is not a number)" if txt else f"{where} (no {col.role})"
                    break
                vals.append(v)
            if err:
                counter.reject("malformed row", err)
                continue
            sp, err = speed_of(cells, where)
            if err:
                counter.reject("malformed row", err)
                continue
            q = _quality(_cell(cells, qcol))
            cand.append((t, probe, vals[0] * acol.scale, fix_phase(phcol, vals[1]), sp, q, where))
    else:
        per = {}
        for c in wide_cols:
            d = per.setdefault(c.probe, {})
            if c.role in d:
                raise DataError(f"{path}: probe {c.probe!r} has two {c.role} columns "
                                f"({d[c.role].header!r}, {c.header!r})")
            d[c.role] = c
        if not per:
            raise DataError(f"{path}: no '<probe> amplitude' / '<probe> phase' column pairs in the header "
                            f"{', '.join(repr(h) for h in header)}")
        for p, d in per.items():
            for role in ("amplitude", "phase"):
                if role not in d:
                    other = "phase" if role == "amplitude" else "amplitude"
                    raise DataError(f"{path}: probe {p!r} has an {other} column ({d[other].header!r}) "
                                    f"but no {role} column")
        gq = _one(roles, "quality", path, required=False, what="status")
        for d in per.values():
            _assumed(d["amplitude"], path), _assumed(d["phase"], path)
        for line, cells in rows:
            where = f"row {line}"
            t = row_time(cells, where)
            if t is None:
                continue
            sp, err = speed_of(cells, where)
            if err:
                counter.reject("malformed row", err)
                continue
            gqual = _quality(_cell(cells, gq))
            for p, d in per.items():
                at = cells[d["amplitude"].index].strip()
                pt = cells[d["phase"].index].strip()
                if not at and not pt:
                    continue  # no sample of this probe at this time
                a = num(at) if at else None
                ph = num(pt) if pt else None
                if a is None or ph is None:
                    col, txt = (d["amplitude"], at) if a is None else (d["phase"], pt)
                    counter.reject("malformed row", f"{where} ({col.header} {txt!r} is not a number)" if txt
                                   else f"{where} ({p}: no {col.role})")
                    continue
                qtxt = _cell(cells, d["quality"]) if "quality" in d else ""
                q = _quality(qtxt) if qtxt.strip() else gqual
                cand.append((t, p, a * d["amplitude"].scale, fix_phase(d["phase"], ph), sp, q, where))
    for head, (n_read, n_neg) in phase_seen.items():
        if n_read >= 3 and n_neg == n_read:
            warnings.warn(f"{path}: every value of phase column {head!r} is negative ({n_read} values): phase lead "
                          "or signed phase (-180..180)? spiralwatch reads phase lag 0..360; say 'lead' in the "
                          "header, or convert", UnitWarning, stacklevel=2)
    cand = _maybe_reverse(cand)
    validator = SampleValidator(counter, probes)
    good = [c[:6] for c in cand if validator.check(*c)]
    if meta is not None:
        md = meta
    else:
        names = list(dict.fromkeys(probes if probes is not None else [c[1] for c in good]))
        md = Metadata(machine="", probes=tuple(ProbeInfo(n) for n in names), source=f"csv:{path.name}")
    return Recording(samples=samples_frame(good) if frame else SampleTable.from_rows(good), events=(), metadata=md,
                     truth=None, report=counter.report())


def _maybe_reverse(cand):
    """Exports listed newest first: reverse when every probe's times only decrease."""
    if len(cand) < 2:
        return cand
    last = {}
    down = False
    for c in cand:
        t, p = c[0], c[1]
        if p in last and math.isfinite(t):
            if t > last[p]:
                return cand
            if t < last[p]:
                down = True
        if math.isfinite(t):
            last[p] = t
    return cand[::-1] if down else cand


# --------------------------------------------------------------------------- writing


def _iso_ms(t: float) -> str:
    """ISO 8601 UTC to the millisecond; "" where datetime cannot hold ``t`` (the t_s
    column still holds the exact seconds)."""
    try:
        dt = datetime.fromtimestamp(round(t * 1000.0) / 1000.0, timezone.utc)
    except (OverflowError, ValueError, OSError):
        return ""
    return dt.strftime("%Y-%m-%dT%H:%M:%S.") + f"{dt.microsecond // 1000:03d}Z"


def _fmt(v: float) -> str:
    return "" if v is None else ("nan" if v != v else repr(float(v)))


def write_csv(path, recording_or_samples, *, layout: str = "long") -> int:
    """Write samples as CSV; returns the number of data rows.

    ``long``: ``time,t_s,probe,amplitude_um_pp,phase_lag_deg,speed_rpm,quality`` with
    ``time`` ISO 8601 UTC to the millisecond and ``t_s`` the exact seconds. ``wide``:
    ``time,t_s,speed_rpm`` then ``<probe>_amplitude_um_pp,<probe>_phase_lag_deg,
    <probe>_quality`` per probe (metadata order, else first appearance), one row per
    distinct time, empty cells where a probe has no sample; needs one speed per time.
    """
    rec = recording_or_samples
    order = []
    meta_line = None
    if isinstance(rec, Recording):
        if rec.metadata is not None:
            order = list(rec.metadata.probe_names())
            meta_line = METADATA_PREFIX + json.dumps(_metadata_dict(rec.metadata), allow_nan=False,
                                                     separators=(",", ":"))
        rows = _sample_tuples(rec.samples)
    else:
        rows = _sample_tuples(rec)
    if layout not in ("long", "wide"):
        raise DataError(f"layout {layout!r}: use 'long' or 'wide'")
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        if meta_line is not None:
            f.write(meta_line + "\n")
        if layout == "long":
            w.writerow(LONG_HEADER)
            for t, p, a, ph, sp, q in rows:
                w.writerow((_iso_ms(t) if math.isfinite(t) else "", _fmt(t), p, _fmt(a), _fmt(ph), _fmt(sp), q))
            n = len(rows)
        else:
            n = _write_wide(w, rows, order)
    return n


def _write_wide(w, rows, order) -> int:
    probes = list(dict.fromkeys(order + [r[1] for r in rows]))
    idx = {p: i for i, p in enumerate(probes)}
    by_t: dict[float, dict] = {}
    speed: dict[float, float] = {}
    for t, p, a, ph, sp, q in rows:
        if not math.isfinite(t):
            raise DataError(f"probe {p!r}: time {t!r} is not finite; cannot write the wide layout")
        cell = by_t.setdefault(t, {})
        if p in cell:
            raise DataError(f"probe {p!r} has two samples at t = {t!r} s; the wide layout holds one; use long")
        if t in speed and not (speed[t] == sp or (speed[t] != speed[t] and sp != sp)):
            raise DataError(f"t = {t!r} s: probes report different speeds ({speed[t]!r}, {sp!r} rpm); "
                            "the wide layout has one speed column; use long")
        speed[t] = sp
        cell[p] = (a, ph, q)
    head = ["time", "t_s", "speed_rpm"]
    for p in probes:
        head += [f"{p}_amplitude_um_pp", f"{p}_phase_lag_deg", f"{p}_quality"]
    w.writerow(head)
    for t in sorted(by_t):
        out = [_iso_ms(t), _fmt(t), _fmt(speed[t])] + [""] * (3 * len(probes))
        for p, (a, ph, q) in by_t[t].items():
            k = 3 + 3 * idx[p]
            out[k:k + 3] = [_fmt(a), _fmt(ph), q]
        w.writerow(out)
    return len(by_t)


def read_any(path, *, layout="auto", probes=None, speed_rpm=None, frame=True) -> Recording:
    """CSV or MCAP by file extension (.mcap: MCAP; anything else: CSV); ``frame=False``: the
    samples as a :class:`~monitor.io.records.SampleTable` (no pandas)."""
    if str(path).lower().endswith(".mcap"):
        from monitor.io.mcapfile import read_mcap

        return read_mcap(path, probes=probes, frame=frame)
    return read_csv(path, layout=layout, probes=probes, speed_rpm=speed_rpm, frame=frame)

