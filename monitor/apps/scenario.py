"""Scenario files of the simulator (TOML): parsing and validation with messages naming the key and the file (docs/scenario.md)."""

from __future__ import annotations

import datetime as dt
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.thermal import mechanism_name, mechanism_order
from model.tomlio import read_toml
from spiralwatch_errors import SpiralwatchError

RPM = math.pi / 30.0
SCHEMA = "spiralwatch.simulate/1"


DAY = 86400.0


EVENT_KINDS = ("brushes_in", "brushes_out", "heat_ratio", "load", "operator", "field_current")


SATURATIONS = ("rational", "tanh")


class ScenarioError(SpiralwatchError, ValueError):
    """A scenario file is malformed: the message names the key, the value and the table."""


_DURATION = re.compile(r"^\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(s|sec|min|h|d)\s*$")


_UNIT_S = {"s": 1.0, "sec": 1.0, "min": 60.0, "h": 3600.0, "d": DAY}


_CLOCK = re.compile(r"^\s*(\d{1,2}):(\d{2})(?::(\d{2}(?:\.\d*)?))?\s*$")


def _close(word: str, options) -> str:
    import difflib

    m = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {m[0]!r}?)" if m else ""


class _T:
    """One TOML table being read: every key must be consumed or known (unknown = error)."""

    def __init__(self, data, where: str, source: str):
        if not isinstance(data, dict):
            raise ScenarioError(f"{where} must be a table, not {type(data).__name__} ({source})")
        self.data, self.where, self.source = data, where, source
        self.used: set = set()

    def err(self, msg: str) -> ScenarioError:
        return ScenarioError(f"{msg} ({self.source}, {self.where})")

    def has(self, key) -> bool:
        return key in self.data

    def raw(self, key, default=None):
        self.used.add(key)
        return self.data.get(key, default)

    def req(self, key):
        if key not in self.data:
            raise self.err(f"missing required key {key!r}")
        return self.raw(key)

    def num(self, key, default=None, *, required=False, gt=None, ge=None, lt=None, le=None, unit=""):
        if key not in self.data:
            if required:
                raise self.err(f"missing required key {key!r}")
            self.used.add(key)
            return default
        v = self.raw(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(f"{key}={v!r} must be a number")
        v = float(v)
        u = f" {unit}" if unit else ""
        if not math.isfinite(v):
            raise self.err(f"{key}={v} must be finite")
        for bound, ok, word in ((gt, lambda a, b: a > b, ">"), (ge, lambda a, b: a >= b, ">="),
                                (lt, lambda a, b: a < b, "<"), (le, lambda a, b: a <= b, "<=")):
            if bound is not None and not ok(v, bound):
                raise self.err(f"{key}={v:g}{u} must be {word} {bound:g}{u}")
        return v

    def int(self, key, default=None, *, ge=None):
        v = self.raw(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(f"{key}={v!r} must be a whole number")
        if ge is not None and v < ge:
            raise self.err(f"{key}={v} must be >= {ge}")
        return v

    def str(self, key, default=None, *, required=False, choices=None):
        if key not in self.data and required:
            raise self.err(f"missing required key {key!r}")
        v = self.raw(key, default)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.err(f"{key}={v!r} must be a string")
        if choices is not None and v not in choices:
            raise self.err(f"{key}={v!r} must be one of {', '.join(map(repr, choices))}{_close(v, choices)}")
        return v

    def bool(self, key, default):
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(f"{key}={v!r} must be true or false")
        return v

    def names(self, key, default=None):
        v = self.raw(key, default)
        if v is None:
            return None
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(s, str) and s for s in v):
            raise self.err(f"{key}={v!r} must be a list of names")
        dup = sorted({s for s in v if v.count(s) > 1})
        if dup:
            raise self.err(f"{key}: {dup[0]!r} listed twice")
        return list(v)

    def vector(self, key, default=0j, *, per=""):
        """A 1x vector [amplitude_um_pp, phase_lag_deg] as a phasor (um, 0-peak)."""
        v = self.raw(key)
        if v is None:
            return default
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in v)):
            raise self.err(f"{key}={v!r} must be [amplitude_um_pp{per}, phase_lag_deg] (two numbers)")
        if v[0] < 0:
            raise self.err(f"{key}: amplitude {v[0]:g} um pp{per} must be >= 0")
        return 0.5 * float(v[0]) * complex(np.exp(-1j * np.deg2rad(float(v[1]))))

    def done(self, allowed=None):
        allowed = set(allowed) if allowed is not None else self.used
        extra = [k for k in self.data if k not in allowed and k not in self.used]
        if extra:
            k = extra[0]
            ok = sorted(allowed | self.used)
            raise self.err(f"unknown key {k!r}{_close(k, ok)}; allowed keys: {', '.join(ok)}")


def _parse_start(v, t: _T) -> tuple[float, dt.tzinfo]:
    if isinstance(v, dt.datetime):
        d = v
    elif isinstance(v, str):
        try:
            d = dt.datetime.fromisoformat(v.strip())
        except ValueError:
            raise t.err(f"start={v!r} is not an ISO date-time like 2021-06-15T16:15:00+02:00") from None
    elif isinstance(v, dt.date):
        d = dt.datetime(v.year, v.month, v.day)
    else:
        raise t.err(f"start={v!r} must be an ISO date-time like 2021-06-15T16:15:00+02:00")
    if d.tzinfo is None:
        d = d.replace(tzinfo=dt.timezone.utc)
    return d.timestamp(), d.tzinfo


class _Clock:
    """Converts scenario time values to seconds after the start."""

    def __init__(self, start: float, tz):
        self.start, self.tz = start, tz
        self.start_dt = dt.datetime.fromtimestamp(start, tz)

    def offset(self, v, key: str, t: _T, *, allow_negative=False) -> float:
        if isinstance(v, bool):
            raise t.err(f"{key}={v!r} must be a time")
        if isinstance(v, (int, float)):
            s = float(v)
            if not math.isfinite(s):
                raise t.err(f"{key}={v} must be finite")
        elif isinstance(v, dt.datetime):
            d = v if v.tzinfo is not None else v.replace(tzinfo=self.tz)
            s = d.timestamp() - self.start
        elif isinstance(v, dt.time):
            s = self._clock(v.hour, v.minute, v.second + v.microsecond * 1e-6)
        elif isinstance(v, str):
            m = _DURATION.match(v)
            c = _CLOCK.match(v)
            if m:
                s = float(m.group(1)) * _UNIT_S[m.group(2)]
            elif c:
                hh, mm = int(c.group(1)), int(c.group(2))
                ss = float(c.group(3)) if c.group(3) else 0.0
                if hh > 23 or mm > 59 or ss >= 60:
                    raise t.err(f"{key}={v!r} is not a clock time HH:MM[:SS]")
                s = self._clock(hh, mm, ss)
            else:
                try:
                    d = dt.datetime.fromisoformat(v.strip())
                except ValueError:
                    raise t.err(
                        f"{key}={v!r} is not a time: give seconds after the start (a number), a duration "
                        "'90 min' (s, min, h, d), a clock time '17:12' on the start day or an ISO date-time"
                    ) from None
                d = d if d.tzinfo is not None else d.replace(tzinfo=self.tz)
                s = d.timestamp() - self.start
        else:
            raise t.err(f"{key}={v!r} must be a time (seconds, '90 min', '17:12' or ISO date-time)")
        if s < 0 and not allow_negative:
            raise t.err(f"{key}={v!r} lies {-s:g} s before the scenario start {self.start_dt.isoformat()}")
        return s

    def _clock(self, hh, mm, ss) -> float:
        d0 = self.start_dt
        d = d0.replace(hour=hh, minute=mm, second=int(ss), microsecond=int(round((ss % 1) * 1e6)))
        return d.timestamp() - self.start

    def duration(self, v, key: str, t: _T) -> float:
        if isinstance(v, str) and _DURATION.match(v):
            s = self.offset(v, key, t)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            s = float(v)
        else:
            raise t.err(f"{key}={v!r} must be a duration: seconds (number) or a string like '90 min', '2 h', '7 d'")
        if not (math.isfinite(s) and s > 0):
            raise t.err(f"{key}={v!r} must be > 0")
        return s


@dataclass(frozen=True)
class HotSpotSpec:
    """A simulated hot spot: dw/dt = p W (iW)^k f(|sigma|) sigma - q w (module docstring)."""

    name: str
    mechanism: str
    q: float
    p: float
    h: float | None
    h_speed_rpm: float
    active: bool = True
    saturation_um_pp: float | None = None
    saturation: str = "rational"
    q_period_s: float | None = None  # q to be chosen for this spiral period (resolve_q)
    q_machine: str | None = None

    def heat_ratio(self, speed_rpm: float, p: float | None = None) -> float:
        p = self.p if p is None else p
        return p * (speed_rpm * RPM) ** (mechanism_order(self.mechanism) + 1) / self.q


@dataclass(frozen=True)
class ScheduleEntry:
    t: float
    speed_rpm: float
    ramp_s: float = 0.0


@dataclass(frozen=True)
class EventSpec:
    t: float
    kind: str
    hotspots: tuple = ()
    value: float | None = None
    p: float | None = None
    q: float | None = None
    text: str = ""
    logged: bool = True


@dataclass(frozen=True)
class ProbeSpec:
    name: str
    noise_um_pp: float = 0.0
    noise_deg: float = 0.0
    dropout_fraction: float = 0.0
    bad_fraction: float = 0.0
    gain: float = 1.0
    bias_um_pp: float = 0.0
    bias_deg: float = 0.0
    runout: complex = 0j
    load_sensitivity: complex = 0j
    drift_per_day: complex = 0j
    daily: complex = 0j
    daily_peak_hour: float = 15.0
    random_walk_per_sqrt_h: float = 0.0


@dataclass(frozen=True)
class Outage:
    probes: tuple
    t0: float
    t1: float


@dataclass(frozen=True)
class Storage:
    deadband_um_pp: float = 0.0
    deadband_deg: float = 0.0
    heartbeat_s: float = 600.0


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario (docs/scenario.md). Times are seconds after ``start``."""

    name: str
    machine: str
    start: float
    start_iso: str
    duration_s: float
    seed: int
    interval_s: float
    jitter_s: float
    truth_interval_s: float
    min_speed_rpm: float
    ramp_step_rpm: float
    speed_noise_rpm: float
    unbalance: tuple
    unbalance_target: dict | None
    hotspots: tuple
    schedule: tuple
    events: tuple
    probe_names: tuple | None
    probe_defaults: dict
    probe_overrides: tuple  # ((name, settings dict), ...)
    outages: tuple
    storage: Storage | None
    load_initial: float
    load_reference: float
    load_tau_s: float
    load_unit: str
    description: str = ""
    source: str = ""
    base_dir: str = "."
    text: str = ""


_TOP = ("scenario", "sampling", "storage", "unbalance", "unbalance_target", "hotspot", "schedule", "event",
        "probes", "probe", "outage", "load")


def load_scenario(path) -> Scenario:
    """Read and check a scenario TOML file (docs/scenario.md)."""
    path = Path(path)
    data = read_toml(path, "scenario", ScenarioError)  # a regular file, UTF-8, TOML, not nested too deeply
    text = path.read_text(encoding="utf-8")
    return parse_scenario(data, source=str(path), base_dir=str(path.parent), text=text)


def _list_of_tables(data, key, source) -> list:
    v = data.get(key, [])
    if isinstance(v, dict):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
        raise ScenarioError(f"[[{key}]] must be an array of tables ({source})")
    return v


def parse_scenario(data: dict, *, source: str = "<scenario>", base_dir: str = ".", text: str = "") -> Scenario:
    """Check a scenario given as a dict (from TOML); every problem names its key and table."""
    top = _T(data, "top level", source)
    extra = [k for k in data if k not in _TOP]
    if extra:
        raise top.err(f"unknown table or key {extra[0]!r}{_close(extra[0], _TOP)}; allowed: {', '.join(_TOP)}")
    if "scenario" not in data:
        raise ScenarioError(f"missing required table [scenario] ({source})")
    s = _T(data["scenario"], "[scenario]", source)
    name = s.str("name", required=True)
    machine = s.str("machine", required=True)
    description = s.str("description", "")
    start, tz = _parse_start(s.req("start"), s)
    clock = _Clock(start, tz)
    duration = clock.duration(s.req("duration"), "duration", s)
    seed = s.int("seed", 0, ge=0)
    s.done()

    sm = _T(data.get("sampling", {}), "[sampling]", source)
    interval = sm.num("interval_s", 10.0, gt=0, unit="s")
    jitter = sm.num("jitter_s", 0.0, ge=0, unit="s")
    if jitter >= 0.5 * interval:
        raise sm.err(f"jitter_s={jitter:g} s must be < interval_s / 2 = {0.5 * interval:g} s (scans keep their order)")
    truth_dt = sm.num("truth_interval_s", interval, gt=0, unit="s")
    min_speed = sm.num("min_speed_rpm", 60.0, ge=0, unit="rpm")
    ramp_step = sm.num("ramp_step_rpm", 2.0, gt=0, unit="rpm")
    speed_noise = sm.num("speed_noise_rpm", 0.0, ge=0, unit="rpm")
    if duration / interval > 5e6 or duration / truth_dt > 5e6:
        raise sm.err(f"duration {duration:g} s at interval_s={interval:g} s / truth_interval_s={truth_dt:g} s "
                     "gives more than 5 million scans")
    sm.done()

    storage = None
    if "storage" in data:
        st = _T(data["storage"], "[storage]", source)
        storage = Storage(st.num("deadband_um_pp", 0.0, ge=0, unit="um pp"), st.num("deadband_deg", 0.0, ge=0, unit="deg"),
                          st.num("heartbeat_s", 600.0, gt=0, unit="s"))
        st.done()

    unb = []
    for i, u in enumerate(_list_of_tables(data, "unbalance", source)):
        t = _T(u, f"[[unbalance]] #{i + 1}", source)
        if t.has("z") == t.has("node"):
            raise t.err("give exactly one of 'z' (m) or 'node' (index)")
        where = t.num("z") if t.has("z") else t.int("node", ge=0)
        if t.has("me_kg_m") == (t.has("mass_kg") or t.has("radius_m")):
            raise t.err("give either 'me_kg_m' (mass times eccentricity, kg m) or 'mass_kg' and 'radius_m'")
        if t.has("me_kg_m"):
            me = t.num("me_kg_m", ge=0, unit="kg m")
        else:
            me = t.num("mass_kg", required=True, ge=0, unit="kg") * t.num("radius_m", required=True, ge=0, unit="m")
        unb.append((where, me, t.num("angle_deg", 0.0)))
        t.done()
    target = None
    if "unbalance_target" in data:
        t = _T(data["unbalance_target"], "[unbalance_target]", source)
        if not unb:
            raise t.err("needs at least one [[unbalance]] to scale")
        if t.has("probe") == t.has("hotspot"):
            raise t.err("give exactly one of 'probe' (with amplitude_um_pp, phase_lag_deg) or 'hotspot' "
                        "(with orbit_um_pp)")
        if t.has("probe"):
            target = {"probe": t.str("probe", required=True),
                      "amplitude_um_pp": t.num("amplitude_um_pp", required=True, gt=0, unit="um pp"),
                      "phase_lag_deg": t.num("phase_lag_deg", required=True)}
        else:
            target = {"hotspot": t.str("hotspot", required=True),
                      "orbit_um_pp": t.num("orbit_um_pp", required=True, gt=0, unit="um pp")}
        target["speed_rpm"] = t.num("speed_rpm", None, gt=0, unit="rpm")
        target["machine"] = t.str("machine", None)
        t.done()

    hot = []
    for i, h in enumerate(_list_of_tables(data, "hotspot", source)):
        t = _T(h, f"[[hotspot]] #{i + 1}", source)
        nm = t.str("name", required=True)
        t.where = f"[[hotspot]] #{i + 1} {nm!r}"
        mech = t.str("mechanism", required=True, choices=("displacement", "velocity", "acceleration", "a", "b", "c"))
        mech = mechanism_name(mech)
        if t.has("q") == t.has("q_period_s"):
            raise t.err("give exactly one of 'q' (1/s) or 'q_period_s' (q chosen for that spiral period)")
        q = t.num("q", None, gt=0, unit="1/s")
        q_period = t.num("q_period_s", None, gt=0, unit="s")
        q_machine = t.str("q_machine", None)
        if q_machine is not None and q_period is None:
            raise t.err("'q_machine' goes with 'q_period_s'")
        hs = t.num("h_speed_rpm", None, gt=0, unit="rpm")
        if t.has("h") == t.has("p"):
            raise t.err("give exactly one of 'h' (heat ratio at h_speed_rpm) or 'p'")
        if q_period is not None and not t.has("h"):
            raise t.err("'q_period_s' needs 'h' (the heat ratio is held while q is chosen)")
        k = mechanism_order(mech)
        if t.has("h"):
            hv = t.num("h", ge=0)
            if hs is None:
                hs = _first_speed(data, source)
            p = hv * q / (hs * RPM) ** (k + 1) if q is not None else None
        else:
            p = t.num("p", ge=0)
            hv = None
            hs = hs if hs is not None else _first_speed(data, source)
        sat = t.num("saturation_um_pp", None, gt=0, unit="um pp")
        hot.append(HotSpotSpec(nm, mech, q, p, hv, hs, t.bool("active", True), sat,
                               t.str("saturation", "rational", choices=SATURATIONS), q_period, q_machine))
        t.done()
    names = [h.name for h in hot]
    if len(set(names)) != len(names):
        raise ScenarioError(f"[[hotspot]]: hot spot {sorted({n for n in names if names.count(n) > 1})[0]!r} "
                            f"listed twice ({source})")

    sched = []
    for i, e in enumerate(_list_of_tables(data, "schedule", source)):
        t = _T(e, f"[[schedule]] #{i + 1}", source)
        tt = clock.offset(t.req("t"), "t", t)
        rpm = t.num("speed_rpm", required=True, ge=0, unit="rpm")
        if t.has("ramp_s") and t.has("rate_rpm_per_min"):
            raise t.err("give at most one of 'ramp_s' and 'rate_rpm_per_min'")
        ramp = t.num("ramp_s", 0.0, ge=0, unit="s")
        rate = t.num("rate_rpm_per_min", None, gt=0, unit="rpm/min")
        sched.append([tt, rpm, ramp, rate, t])
        t.done()
    if not sched:
        raise ScenarioError(f"missing [[schedule]]: at least one entry {{t = 0, speed_rpm = ...}} ({source})")
    if sched[0][0] != 0:
        raise sched[0][4].err(f"the first schedule entry must be at t = 0 (the speed at the start), not {sched[0][0]:g} s")
    entries = []
    prev_rpm, busy_until = None, 0.0
    for k_, (tt, rpm, ramp, rate, t) in enumerate(sched):
        if k_ and tt < busy_until - 1e-9:
            raise t.err(f"t={tt:g} s comes before the previous entry's step or ramp ends ({busy_until:g} s); "
                        "entries must be in time order")
        if rate is not None:
            ramp = 0.0 if prev_rpm is None else abs(rpm - prev_rpm) / rate * 60.0
        if k_ == 0:
            ramp = 0.0
        entries.append(ScheduleEntry(tt, rpm, ramp))
        prev_rpm, busy_until = rpm, tt + ramp
    if busy_until > duration + 1e-9:
        raise sched[-1][4].err(f"the ramp ends at {busy_until:g} s, after the scenario ends ({duration:g} s)")

    load_t = _T(data.get("load", {}), "[load]", source)
    load0 = load_t.num("initial", 0.0)
    load_ref = load_t.num("reference", load0)
    load_tau = load_t.num("tau_s", 0.0, ge=0, unit="s")
    load_unit = load_t.str("unit", "MW")
    load_t.done()

    events = []
    for i, e in enumerate(_list_of_tables(data, "event", source)):
        t = _T(e, f"[[event]] #{i + 1}", source)
        kind = t.str("kind", required=True)
        if kind == "speed":
            raise t.err("kind='speed': speed changes go in [[schedule]]")
        if kind not in EVENT_KINDS:
            raise t.err(f"kind={kind!r} must be one of {', '.join(map(repr, EVENT_KINDS))}{_close(kind, EVENT_KINDS)}")
        tt = clock.offset(t.req("t"), "t", t)
        if tt > duration:
            raise t.err(f"t={tt:g} s lies after the scenario end ({duration:g} s)")
        hs_names = t.names("hotspots")
        if hs_names is None:
            hs_names = names if kind in ("brushes_in", "brushes_out", "heat_ratio") else []
        elif kind not in ("brushes_in", "brushes_out", "heat_ratio"):
            raise t.err(f"kind={kind!r} takes no 'hotspots'")
        for nm in hs_names:
            if nm not in names:
                raise t.err(f"hotspots: {nm!r} is not a simulated [[hotspot]] (have: {', '.join(names) or 'none'})")
        value = t.num("value")
        p = t.num("p", None, ge=0)
        q = t.num("q", None, gt=0, unit="1/s")
        if kind == "heat_ratio":
            if value is None and p is None and q is None:
                raise t.err("kind='heat_ratio' needs 'value' (new h at each hot spot's h_speed_rpm), 'p' or 'q'")
            if value is not None and p is not None:
                raise t.err("give 'value' (h) or 'p', not both")
            if value is not None and value < 0:
                raise t.err(f"value={value:g} (heat ratio) must be >= 0")
        elif p is not None or q is not None:
            raise t.err(f"kind={kind!r} takes no 'p' or 'q'")
        if kind == "load" and value is None:
            raise t.err("kind='load' needs 'value' (the new load)")
        events.append(EventSpec(tt, kind, tuple(hs_names), value, p, q, t.str("text", ""), t.bool("logged", True)))
        t.done()
    events.sort(key=lambda ev: ev.t)

    pd_ = _T(data.get("probes", {}), "[probes]", source)
    include = pd_.names("names")
    defaults = _probe_settings(pd_, {})
    pd_.done()
    per = {}
    probe_tables = data.get("probe", {})
    if not isinstance(probe_tables, dict):
        raise ScenarioError(f"[probe] must be a table of probe tables like [probe.\"NDE X\"] ({source})")
    for pname, tab in probe_tables.items():
        t = _T(tab, f"[probe.{pname!r}]", source)
        per[pname] = _probe_settings(t, defaults, full=True)
        t.done()

    outs = []
    for i, o in enumerate(_list_of_tables(data, "outage", source)):
        t = _T(o, f"[[outage]] #{i + 1}", source)
        pr = t.names("probes")
        t0 = clock.offset(t.req("start"), "start", t)
        t1 = clock.offset(t.req("end"), "end", t)
        if t1 <= t0:
            raise t.err(f"end ({t1:g} s) must be after start ({t0:g} s)")
        outs.append(Outage(tuple(pr) if pr else (), t0, t1))
        t.done()

    return Scenario(
        name=name, machine=machine, start=start, start_iso=clock.start_dt.isoformat(), duration_s=duration,
        seed=seed, interval_s=interval, jitter_s=jitter, truth_interval_s=truth_dt, min_speed_rpm=min_speed,
        ramp_step_rpm=ramp_step, speed_noise_rpm=speed_noise, unbalance=tuple(unb), unbalance_target=target,
        hotspots=tuple(hot), schedule=tuple(entries), events=tuple(events),
        probe_names=tuple(include) if include is not None else None, probe_defaults=defaults,
        probe_overrides=tuple(sorted(per.items())),
        outages=tuple(outs), storage=storage, load_initial=load0, load_reference=load_ref, load_tau_s=load_tau,
        load_unit=load_unit, description=description, source=source, base_dir=base_dir, text=text,
    )


def _first_speed(data, source) -> float:
    sch = data.get("schedule", [])
    for e in sch if isinstance(sch, list) else []:
        if isinstance(e, dict) and isinstance(e.get("speed_rpm"), (int, float)) and e["speed_rpm"] > 0:
            return float(e["speed_rpm"])
    raise ScenarioError(f"[[hotspot]]: 'h' needs 'h_speed_rpm' (no positive schedule speed to default to) ({source})")


_PROBE_KEYS = ("noise_um_pp", "noise_deg", "dropout_fraction", "bad_fraction")


_PROBE_ONLY = ("gain", "bias_um_pp", "bias_deg", "runout", "load_sensitivity", "drift", "daily", "daily_peak_hour",
               "random_walk_um_pp_per_sqrt_h")


def _probe_settings(t: _T, defaults: dict, full: bool = False) -> dict:
    out = dict(defaults)
    for k in _PROBE_KEYS:
        if t.has(k):
            lim = {"le": 1.0} if k.endswith("fraction") else {}
            out[k] = t.num(k, ge=0, **lim)
    # per-probe instrument terms are allowed in [probes] too (they then apply to all)
    for k in ("gain", "bias_um_pp", "bias_deg", "daily_peak_hour"):
        if t.has(k):
            out[k] = t.num(k, gt=0) if k == "gain" else t.num(k)
    if t.has("random_walk_um_pp_per_sqrt_h"):
        out["random_walk_per_sqrt_h"] = t.num("random_walk_um_pp_per_sqrt_h", ge=0)
    for k, per in (("runout", ""), ("load_sensitivity", " per load unit"), ("drift", " per day"), ("daily", "")):
        if t.has(k):
            out["drift_per_day" if k == "drift" else k] = t.vector(k, per=per)
    t.used.update(_PROBE_KEYS + _PROBE_ONLY + ("names",) * (not full))
    if full and t.has("names"):
        raise t.err("unknown key 'names' (the probe list goes in [probes])")
    return out
