"""Slow-time simulator of spiral vibration: hot-spot bows, the 1x vectors they make, a historian.

Model (THEORY.md sections 4-7; docs/scenario.md gives the scenario file). The state is
the rotor-fixed thermal bow of each simulated hot spot, w_j = x~_h,j + i x~_v,j (um).
Averaged over a revolution (the thermal time scale is far longer than 1/W), the thermal
equation dx~_T/dt = p W s~ - q x~_T reads

    dw_j/dt = p_j W (iW)^k_j f_j(|sigma_j|) sigma_j - q_j w_j,
    sigma = G(W) w + sigma_u(W)                                   (model.response)

with sigma_j the forward (rotor-fixed) part of hot spot j's 1x displacement (bow plus
residual unbalance), k_j = 0, 1, 2 for the displacement, velocity and acceleration
mechanisms, and f_j an optional amplitude saturation (1 without one; with one the heat
ratio falls with vibration level, so a growing spiral settles on a limit circle):

    rational:  f = 1 / (1 + r^2),     tanh:  f = tanh(r) / r,     r = 2 |sigma_j| / s_pp

(s_pp = ``saturation_um_pp``, the hot-spot orbit, peak to peak, at which f = 1/2 or
tanh(1) = 0.76). Without saturation the system is linear between events and is
advanced exactly with the matrix exponential; with one, by scipy's DOP853. Its
linearisation has the quasi-static thermal eigenvalues lambda_T - iW (exact to O(q/W));
the truth table carries both those and model.thermal.thermal_modes' exact ones.

Probe p reads the 1x phasor (um, 0-peak; signal Re(z exp(i W t)))

    z_p = P_u,p(W) + P_w,p(W) w + runout_p + drift_p(t) + daily_p(t) + walk_p(t) + k_p (L_f(t) - L_ref)

(L_f: the load through a first-order lag, k_p the load sensitivity: a load change moves
the vector along a straight line). A sample is A = gain 2 |z_p| + bias + noise,
phase lag = -arg z_p + bias + noise, taken at the historian's scan times (interval and
jitter), minus dropouts and outages, then stored by exception (amplitude or phase moved
more than a deadband since the last stored value, or a heartbeat).

The speed schedule is steps and linear ramps; a ramp is followed as a staircase of
``ramp_step_rpm`` steps (the response matrices depend on speed; they are computed per
distinct speed, one banded LU each, and cached).

>>> sc = parse_scenario(tomllib.loads(text), source="x.toml")       # doctest: +SKIP
>>> sim = simulate(sc)                                              # doctest: +SKIP
>>> sim.recording.samples.head()                                    # doctest: +SKIP
"""

from __future__ import annotations

import datetime as dt
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.linalg as sla
from scipy.integrate import solve_ivp

import model
from model.errors import SpiralwatchError
from model.response import bow_response, mechanism_factor, unbalance_response
from model.thermal import HeatInput, mechanism_name, mechanism_order, thermal_modes

from .records import SAMPLE_COLUMNS, Event, Metadata, ProbeInfo, Recording

SCHEMA = "spiralwatch.simulate/1"
RPM = math.pi / 30.0
DAY = 86400.0
EVENT_KINDS = ("brushes_in", "brushes_out", "heat_ratio", "load", "operator", "field_current")
SATURATIONS = ("rational", "tanh")


class ScenarioError(SpiralwatchError, ValueError):
    """A scenario file is malformed: the message names the key, the value and the table."""


# =========================================================================== parsing helpers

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


# =========================================================================== scenario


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
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"cannot read scenario {path}: {err}") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from err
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


# =========================================================================== simulation


@dataclass(frozen=True, eq=False)
class Simulation:
    """What :func:`simulate` returns: the recording, its segments and a JSON-ready summary."""

    recording: Recording
    segments: tuple
    summary: dict
    warnings: tuple = ()


def _resolve_machine(sc: Scenario, spec: str | None = None):
    spec = sc.machine if spec is None else spec
    p = Path(spec)
    if not p.is_absolute():
        cand = Path(sc.base_dir) / p
        if cand.exists():
            p = cand
    return model.load_machine(p if p.exists() else spec)


def resolve_q(sc: Scenario, system) -> Scenario:
    """Fix q of the hot spots that give ``q_period_s`` instead of q.

    Hot spots with the same (q_period_s, q_machine, h_speed_rpm) form a group sharing one q:
    the one for which the leading thermal mode (``model.thermal.thermal_modes``, all of the
    group active with their h at h_speed_rpm on q_machine, default the scenario's machine)
    turns with period q_period_s. Since lambda_T - iW scales with q at fixed h to
    O(q/W), q_{n+1} = q_n T(q_n) / T_target converges in a few steps.
    """
    import dataclasses

    groups: dict = {}
    for h in sc.hotspots:
        if h.q_period_s is not None:
            groups.setdefault((h.q_period_s, h.q_machine, h.h_speed_rpm), []).append(h)
    if not groups:
        return sc
    solved = {}
    for (target, mach, hs_rpm), members in groups.items():
        sysm = system if mach is None else _resolve_machine(sc, mach)
        W = hs_rpm * RPM

        def period(q):
            inputs = [HeatInput(h.name, h.mechanism, q, h.h * q / W ** (mechanism_order(h.mechanism) + 1))
                      for h in members]
            tm = thermal_modes(sysm, W, inputs)
            i = int(np.argmax(tm.alpha_per_s))
            return float(tm.period_s[i])

        q = 1e-3
        for _ in range(30):
            T = period(q)
            if not math.isfinite(T):
                raise ScenarioError(f"[[hotspot]] {members[0].name!r}: q_period_s={target:g} s: the thermal mode "
                                    f"does not turn at {hs_rpm:g} rpm on {sysm.name!r} ({sc.source})")
            q_new = q * T / target
            if abs(q_new - q) <= 1e-10 * q:
                q = q_new
                break
            q = q_new
        for h in members:
            solved[h.name] = q
    hot = []
    for h in sc.hotspots:
        if h.name in solved:
            q = solved[h.name]
            h = dataclasses.replace(h, q=q, p=h.h * q / (h.h_speed_rpm * RPM) ** (mechanism_order(h.mechanism) + 1))
        hot.append(h)
    return dataclasses.replace(sc, hotspots=tuple(hot))


def _speed_pieces(sc: Scenario):
    """[(t0, t1, rpm_used, ramp)] constant-speed pieces covering [0, duration]; ramps as staircases."""
    pieces = []
    entries = list(sc.schedule)
    cur = entries[0].speed_rpm
    t = 0.0
    for k, e in enumerate(entries):
        if e.t > t:
            pieces.append((t, e.t, cur, None))
        if e.ramp_s > 0 and e.speed_rpm != cur:
            n = max(1, int(math.ceil(abs(e.speed_rpm - cur) / sc.ramp_step_rpm)))
            edges = np.linspace(e.t, e.t + e.ramp_s, n + 1)
            for i in range(n):
                frac = (i + 0.5) / n
                pieces.append((edges[i], edges[i + 1], cur + frac * (e.speed_rpm - cur), (e.t, e.ramp_s, cur, e.speed_rpm)))
            t = e.t + e.ramp_s
        else:
            t = e.t
        cur = e.speed_rpm
    if t < sc.duration_s:
        pieces.append((t, sc.duration_s, cur, None))
    return pieces


def speed_at(sc: Scenario, times) -> np.ndarray:
    """The scheduled speed (rpm) at ``times`` (s after the start): steps and linear ramps."""
    times = np.asarray(times, float)
    out = np.full(times.shape, sc.schedule[0].speed_rpm)
    cur = sc.schedule[0].speed_rpm
    for e in sc.schedule:
        if e.ramp_s > 0:
            frac = np.clip((times - e.t) / e.ramp_s, 0.0, 1.0)
            sel = times >= e.t
            out = np.where(sel, cur + frac * (e.speed_rpm - cur), out)
        else:
            out = np.where(times >= e.t, e.speed_rpm, out)
        cur = e.speed_rpm
    return out


class _Responses:
    """Per-speed response matrices (cached): probe and hot-spot phasors of bow and unbalance."""

    def __init__(self, system, hot_names, probe_idx, unbalance):
        self.system, self.hot, self.idx, self.unb = system, hot_names, probe_idx, unbalance
        self.cache: dict = {}

    def at(self, rpm: float):
        key = round(float(rpm), 9)
        hit = self.cache.get(key)
        if hit is None:
            W = key * RPM
            dyn = self.system.dynamic_stiffness(W)
            m = len(self.hot)
            if m:
                br = bow_response(self.system, W, self.hot, dynamic=dyn)
                G, Pw = np.array(br.forward), np.array(br.probe_complex)[self.idx]
            else:
                G, Pw = np.zeros((0, 0), complex), np.zeros((len(self.idx), 0), complex)
            if self.unb and W > 0:
                ur = unbalance_response(self.system, W, self.unb, self.hot, dynamic=dyn)
                su, Pu = np.array(ur.forward) * 1e6, np.array(ur.probe)[self.idx] * 1e6
            else:
                su, Pu = np.zeros(m, complex), np.zeros(len(self.idx), complex)
            hit = (G, Pw, su, Pu)
            if len(self.cache) > 20000:
                self.cache.clear()
            self.cache[key] = hit
        return hit


def _sat(kind: str, r):
    r = np.asarray(r, float)
    if kind == "rational":
        return 1.0 / (1.0 + r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > 1e-8, np.tanh(r) / np.where(r > 1e-8, r, 1.0), 1.0 - r * r / 3.0)


def _advance_linear(A, b, w0, t0, times):
    """w(t) for dw/dt = A w + b from w(t0) = w0, exactly (matrix exponential), at sorted ``times``."""
    m = len(w0)
    aug = np.zeros((m + 1, m + 1), complex)
    aug[:m, :m], aug[:m, m] = A, b
    y = np.append(w0, 1.0)
    out = np.empty((len(times), m), complex)
    tp = t0
    for i, t in enumerate(times):
        if t > tp:
            y = sla.expm((t - tp) * aug) @ y
            tp = t
        out[i] = y[:m]
    return out


def simulate(sc: Scenario, *, system=None, progress=None) -> Simulation:
    """Run a scenario: the 1x samples a historian would store, the events, metadata and truth.

    Parameters
    ----------
    sc : Scenario
        From :func:`load_scenario` or :func:`parse_scenario`.
    system : RotorSystem, optional
        The machine (default: loaded from ``sc.machine``).
    progress : callable(done, total), optional

    Returns
    -------
    Simulation
        ``recording`` (monitor.records.Recording: samples DataFrame, events, Metadata,
        truth DataFrame), ``segments`` (one dict per constant-speed, constant-input
        piece with its thermal eigenvalue) and ``summary`` (JSON-ready).
    """
    system = system if system is not None else _resolve_machine(sc)
    sc = resolve_q(sc, system)
    warnings: list[str] = []
    seq = np.random.SeedSequence(sc.seed)
    rng_jit, rng_noise, rng_drop, rng_walk, rng_bad, rng_speed = (np.random.default_rng(s) for s in seq.spawn(6))

    # ---- probes
    pinfo = dict(sc.probe_overrides)
    include = sc.probe_names
    defaults = sc.probe_defaults
    machine_probes = [p.name for p in system.probes]
    names = list(include) if include is not None else machine_probes
    for nm in list(names) + list(pinfo):
        if nm not in machine_probes:
            raise ScenarioError(f"probe {nm!r} is not a probe of machine {system.name!r} "
                                f"(has: {', '.join(machine_probes) or 'none'}) ({sc.source})")
    for nm in pinfo:
        if nm not in names:
            raise ScenarioError(f"[probe.{nm!r}]: probe not in [probes] names ({sc.source})")
    if not names:
        raise ScenarioError(f"machine {system.name!r} has no probes to record ({sc.source})")
    specs = []
    for nm in names:
        kw = dict(defaults)
        kw.update(pinfo.get(nm, {}))
        specs.append(ProbeSpec(nm, **kw))
    pidx = [machine_probes.index(nm) for nm in names]
    for o in sc.outages:
        for nm in o.probes:
            if nm not in names:
                raise ScenarioError(f"[[outage]]: probe {nm!r} is not recorded (have: {', '.join(names)}) ({sc.source})")

    # ---- hot spots
    hot = list(sc.hotspots)
    for h in hot:
        system.hotspot(h.name)  # ModelError naming the known ones
    hot_names = [h.name for h in hot]
    m = len(hot)

    # ---- unbalance (optionally scaled and turned to a target vector)
    unb = list(sc.unbalance)
    if sc.unbalance_target is not None:
        tg = sc.unbalance_target
        tsys = system if tg.get("machine") is None else _resolve_machine(sc, tg["machine"])
        tprobes = [p.name for p in tsys.probes]
        rpm_t = tg["speed_rpm"] or sc.schedule[0].speed_rpm
        if rpm_t <= 0:
            raise ScenarioError(f"[unbalance_target]: give speed_rpm (the start speed is 0) ({sc.source})")
        if "probe" in tg:
            if tg["probe"] not in tprobes:
                raise ScenarioError(f"[unbalance_target]: probe {tg['probe']!r} is not a probe of machine "
                                    f"{tsys.name!r} ({sc.source})")
            z0 = unbalance_response(tsys, rpm_t * RPM, unb).probe[tprobes.index(tg["probe"])] * 1e6
            zt = 0.5 * tg["amplitude_um_pp"] * np.exp(-1j * np.deg2rad(tg["phase_lag_deg"]))
            what = f"probe {tg['probe']!r}"
        else:
            tsys.hotspot(tg["hotspot"])  # ModelError naming the known ones
            z0 = unbalance_response(tsys, rpm_t * RPM, unb, [tg["hotspot"]]).forward[0] * 1e6
            zt = 0.5 * tg["orbit_um_pp"] * z0 / abs(z0) if abs(z0) else 0
            what = f"hot spot {tg['hotspot']!r}"
        if abs(z0) == 0:
            raise ScenarioError(f"[unbalance_target]: the unbalance gives no response at {what} ({sc.source})")
        fac = zt / z0
        unb = [(w, me * abs(fac), ang + np.rad2deg(np.angle(fac))) for w, me, ang in unb]
    resp = _Responses(system, hot_names, pidx, unb)

    # ---- warnings: speeds outside bearing tables (where samples are taken)
    pieces = _speed_pieces(sc)
    rpms = np.array(sorted({round(pc[2], 6) for pc in pieces if pc[2] >= max(sc.min_speed_rpm, 1e-9)}))
    by_range: dict = {}
    for t in system.tables:
        if len(t.speeds) > 1 and len(rpms):
            lo, hi = t.speeds[0] / RPM, t.speeds[-1] / RPM
            out = rpms[(rpms < lo * (1 - 1e-9)) | (rpms > hi * (1 + 1e-9))]
            if len(out):
                by_range.setdefault((lo, hi, out.min(), out.max()), []).append(t.name)
    for (lo, hi, a, b), tabs in by_range.items():
        which = f"{tabs[0]!r}" if len(tabs) == 1 else f"{tabs[0]!r} and {len(tabs) - 1} more"
        rng = f"{a:.0f} rpm" if a == b else f"{a:.0f}-{b:.0f} rpm"
        warnings.append(f"speeds {rng} lie outside the coefficient table of {which} ({lo:g}-{hi:g} rpm): "
                        "coefficients held at the table end")

    # ---- time grids
    D = sc.duration_s
    n_scan = int(math.floor(D / sc.interval_s + 1e-9)) + 1
    scan = np.arange(n_scan) * sc.interval_s
    if sc.jitter_s > 0:
        scan = scan + rng_jit.uniform(-sc.jitter_s, sc.jitter_s, n_scan)
    scan = np.clip(scan, 0.0, D)
    n_tr = int(math.floor(D / sc.truth_interval_s + 1e-9)) + 1
    truth_t = np.arange(n_tr) * sc.truth_interval_s
    all_t = np.unique(np.concatenate([scan, truth_t]))

    # ---- pieces: constant speed and constant inputs
    cuts = sorted({ev.t for ev in sc.events if 0 < ev.t < D})
    split = []
    for (a, b, rpm, ramp) in pieces:
        inner = [c for c in cuts if a < c < b]
        edges = [a, *inner, b]
        split += [(edges[i], edges[i + 1], rpm, ramp) for i in range(len(edges) - 1) if edges[i + 1] > edges[i]]
    pieces = split

    active = {h.name: h.active for h in hot}
    pval = {h.name: h.p for h in hot}
    qval = {h.name: h.q for h in hot}
    load_target, load_f = sc.load_initial, sc.load_initial
    ev_i = 0
    events_out = []
    for e in sc.schedule:
        if e.ramp_s > 0:
            txt = f"ramp to {e.speed_rpm:g} rpm over {e.ramp_s:g} s"
        else:
            txt = f"speed {e.speed_rpm:g} rpm"
        events_out.append(Event(sc.start + e.t, "speed", float(e.speed_rpm), txt))

    w = np.zeros(m, complex)
    W_all = np.empty((len(all_t), m), complex)
    seg_of_t = np.empty(len(all_t), int)
    load_all = np.empty(len(all_t))
    segments = []
    eig_cache: dict = {}
    npieces = len(pieces)
    for ip, (a, b, rpm, ramp) in enumerate(pieces):
        # events at the start of this piece
        while ev_i < len(sc.events) and sc.events[ev_i].t <= a + 1e-9:
            ev = sc.events[ev_i]
            ev_i += 1
            txt = ev.text
            if ev.kind in ("brushes_in", "brushes_out"):
                for nm in ev.hotspots:
                    active[nm] = ev.kind == "brushes_in"
                txt = txt or f"{'brushes in' if ev.kind == 'brushes_in' else 'brushes out'} ({', '.join(ev.hotspots)})"
            elif ev.kind == "heat_ratio":
                for nm in ev.hotspots:
                    h = next(x for x in hot if x.name == nm)
                    if ev.q is not None:
                        qval[nm] = ev.q
                    if ev.value is not None:
                        k = mechanism_order(h.mechanism)
                        pval[nm] = ev.value * qval[nm] / (h.h_speed_rpm * RPM) ** (k + 1)
                    elif ev.p is not None:
                        pval[nm] = ev.p
                txt = txt or f"heat ratio ({', '.join(ev.hotspots)})"
            elif ev.kind == "load":
                load_target = ev.value
                txt = txt or f"load {ev.value:g} {sc.load_unit}"
            if ev.logged:
                events_out.append(Event(sc.start + ev.t, ev.kind, ev.value, txt))
        last = ip == npieces - 1
        sel = np.flatnonzero((all_t >= a) & ((all_t <= b) if last else (all_t < b)))
        G, Pw, su, Pu = resp.at(rpm)
        W = rpm * RPM
        gain = np.array([(pval[h.name] * W * mechanism_factor(W, h.mechanism)) if active[h.name] else 0.0
                         for h in hot], complex)
        q = np.array([qval[h.name] for h in hot])
        A = -np.diag(q).astype(complex) + gain[:, None] * G
        bvec = gain * su
        sat = [(j, h) for j, h in enumerate(hot) if active[h.name] and h.saturation_um_pp is not None and W > 0]
        times = all_t[sel]
        if m == 0:
            traj, w_end = np.zeros((len(times), 0), complex), w
        elif not sat:
            traj = _advance_linear(A, bvec, w, a, times) if len(times) else np.zeros((0, m), complex)
            w_end = _advance_linear(A, bvec, w, a, np.array([b]))[0]
        else:
            qd = -np.diag(q).astype(complex)
            spp = np.array([h.saturation_um_pp or np.inf for h in hot])
            kinds = [h.saturation for h in hot]
            sat_mask = np.array([h.saturation_um_pp is not None for h in hot])

            def rhs(t, y, G=G, su=su, gain=gain, qd=qd):
                ww = y[:m] + 1j * y[m:]
                sig = G @ ww + su
                f = np.ones(m)
                for j in range(m):
                    if sat_mask[j]:
                        f[j] = _sat(kinds[j], 2 * abs(sig[j]) / spp[j])
                dw = gain * f * sig + qd @ ww
                return np.concatenate([dw.real, dw.imag])

            y0 = np.concatenate([w.real, w.imag])
            te = np.concatenate([times, [b]]) if (len(times) == 0 or times[-1] < b) else times
            sol = solve_ivp(rhs, (a, b), y0, method="DOP853", t_eval=te, rtol=1e-9,
                            atol=1e-9 * max(1.0, float(np.max(np.abs(y0)) if len(y0) else 1.0)))
            if not sol.success:
                raise SpiralwatchError(f"bow integration failed on [{a:g}, {b:g}] s: {sol.message}")
            Y = sol.y[:m] + 1j * sol.y[m:]
            traj = Y[:, : len(times)].T
            w_end = Y[:, -1]
        W_all[sel] = traj
        # load through its first-order lag
        if sc.load_tau_s > 0:
            load_all[sel] = load_target + (load_f - load_target) * np.exp(-(times - a) / sc.load_tau_s)
            load_f = load_target + (load_f - load_target) * math.exp(-(b - a) / sc.load_tau_s)
        else:
            load_all[sel] = load_target
            load_f = load_target
        seg_of_t[sel] = len(segments)
        # thermal eigenvalue of this piece
        act = tuple((h.name, h.mechanism, qval[h.name], pval[h.name]) for h in hot if active[h.name])
        key = (round(rpm, 9), act, tuple(q))
        if key not in eig_cache:
            eig_cache[key] = _eigen(system, W if rpm >= sc.min_speed_rpm else 0.0, hot, act, qval, A)
        ex = eig_cache[key]
        heat = {h.name: {"active": bool(active[h.name]), "p": pval[h.name], "q_per_s": qval[h.name],
                         "h": pval[h.name] * W ** (mechanism_order(h.mechanism) + 1) / qval[h.name]} for h in hot}
        segments.append({"t0_s": a, "t1_s": b, "speed_rpm": rpm, "ramp": ramp is not None,
                         "active": [x[0] for x in act], "load": load_target, "heat": heat, **ex})
        w = w_end
        if progress is not None:
            progress(ip + 1, npieces)
    # events after the last piece start (at t = duration) are logged too
    while ev_i < len(sc.events):
        ev = sc.events[ev_i]
        ev_i += 1
        if ev.logged:
            events_out.append(Event(sc.start + ev.t, ev.kind, ev.value, ev.text))
    events_out.sort(key=lambda e: e.t)

    # ---- the noiseless 1x phasor of every probe at every time
    speed_lin = speed_at(sc, all_t)
    npb = len(specs)
    Z = np.empty((len(all_t), npb), complex)
    for iseg, seg in enumerate(segments):
        sel = seg_of_t == iseg
        if not np.any(sel):
            continue
        G, Pw, su, Pu = resp.at(seg["speed_rpm"])
        Z[sel] = Pu[None, :] + W_all[sel] @ Pw.T
    walk_grid_dt = max(60.0, sc.interval_s)
    ng = int(math.ceil(D / walk_grid_dt)) + 2
    grid = np.arange(ng) * walk_grid_dt
    for j, ps in enumerate(specs):
        off = ps.runout + ps.drift_per_day * (all_t / DAY) + ps.load_sensitivity * (load_all - sc.load_reference)
        if ps.daily:
            tod = ((sc.start + all_t) % DAY) / 3600.0
            off = off + ps.daily * np.cos(2 * np.pi * (tod - ps.daily_peak_hour) / 24.0)
        if ps.random_walk_per_sqrt_h > 0:
            s = ps.random_walk_per_sqrt_h / 2.0 * math.sqrt(walk_grid_dt / 3600.0)  # um pp -> 0-peak
            inc = s / math.sqrt(2) * (rng_walk.standard_normal(ng) + 1j * rng_walk.standard_normal(ng))
            inc[0] = 0
            walk = np.cumsum(inc)
            off = off + np.interp(all_t, grid, walk.real) + 1j * np.interp(all_t, grid, walk.imag)
        Z[:, j] = Z[:, j] + off
        below = speed_lin < sc.min_speed_rpm
        Z[below, j] = np.nan

    # ---- truth table
    ti = np.searchsorted(all_t, truth_t)
    truth = {"t_s": sc.start + truth_t, "speed_rpm": speed_lin[ti], "load": load_all[ti]}
    seg_t = seg_of_t[ti]
    truth["active_hotspots"] = [",".join(segments[s]["active"]) for s in seg_t]
    for key_ in ("alpha_per_s", "omega_rad_s", "period_s", "sim_alpha_per_s", "sim_omega_rad_s"):
        truth[key_] = np.array([segments[s][key_] for s in seg_t], float)
    truth["direction"] = [segments[s]["direction"] for s in seg_t]
    for j, ps in enumerate(specs):
        truth[f"z_re_um[{ps.name}]"] = Z[ti, j].real
        truth[f"z_im_um[{ps.name}]"] = Z[ti, j].imag
    sig = np.empty((len(ti), m), complex)  # forward 1x displacement of each hot spot (um)
    fsat = np.ones((len(ti), m))
    for iseg in np.unique(seg_t):
        sel = seg_t == iseg
        G, _, su, _ = resp.at(segments[iseg]["speed_rpm"])
        sig[sel] = W_all[ti[sel]] @ G.T + su[None, :]
    for j, h in enumerate(hot):
        truth[f"bow_h_um[{h.name}]"] = W_all[ti, j].real
        truth[f"bow_v_um[{h.name}]"] = W_all[ti, j].imag
        truth[f"orbit_um_pp[{h.name}]"] = 2 * np.abs(sig[:, j])
        h_now = np.array([segments[s]["heat"][h.name]["h"] if segments[s]["heat"][h.name]["active"] else 0.0
                          for s in seg_t])
        f = _sat(h.saturation, 2 * np.abs(sig[:, j]) / h.saturation_um_pp) if h.saturation_um_pp else np.ones(len(ti))
        truth[f"h_eff[{h.name}]"] = h_now * f
        fsat[:, j] = f
    # eigenvalue at the saturated heat ratios (frozen at each row): equals alpha/omega without saturation
    truth["alpha_eff_per_s"] = truth["alpha_per_s"].copy()
    truth["omega_eff_rad_s"] = truth["omega_rad_s"].copy()
    if any(h.saturation_um_pp for h in hot):
        cache: dict = {}
        for r in range(len(ti)):
            seg = segments[seg_t[r]]
            W = seg["speed_rpm"] * RPM
            act = [(j, h) for j, h in enumerate(hot) if seg["heat"][h.name]["active"]]
            if not act or seg["speed_rpm"] < sc.min_speed_rpm or all(fsat[r, j] == 1.0 for j, _ in act):
                continue
            key = (round(seg["speed_rpm"], 9), tuple((h.name, round(float(fsat[r, j]), 3)) for j, h in act))
            if key not in cache:
                inputs = [HeatInput(h.name, h.mechanism, seg["heat"][h.name]["q_per_s"],
                                    seg["heat"][h.name]["p"] * round(float(fsat[r, j]), 3)) for j, h in act]
                try:
                    tm = thermal_modes(system, W, inputs)
                    i = int(np.argmax(tm.alpha_per_s))
                    cache[key] = (float(tm.alpha_per_s[i]), float(tm.omega_rad_s[i]))
                except SpiralwatchError:
                    cache[key] = (math.nan, math.nan)
            truth["alpha_eff_per_s"][r], truth["omega_eff_rad_s"][r] = cache[key]
    truth_df = pd.DataFrame(truth)

    # ---- samples: scans, noise, dropouts, outages, storage by exception
    si = np.searchsorted(all_t, scan)
    rows = []
    stored = 0
    for j, ps in enumerate(specs):
        z = Z[si, j]
        ok = np.isfinite(z)
        amp = ps.gain * 2 * np.abs(np.where(ok, z, 0)) + ps.bias_um_pp
        lag = np.rad2deg(-np.angle(np.where(ok, z, 0))) + ps.bias_deg
        if ps.noise_um_pp > 0:
            amp = amp + ps.noise_um_pp * rng_noise.standard_normal(n_scan)
        if ps.noise_deg > 0:
            lag = lag + ps.noise_deg * rng_noise.standard_normal(n_scan)
        neg = amp < 0  # a negative noisy amplitude is a small vector pointing the other way
        amp = np.abs(amp)
        lag = np.mod(lag + 180.0 * neg, 360.0)
        keep = ok.copy()
        if ps.dropout_fraction > 0:
            keep &= rng_drop.random(n_scan) >= ps.dropout_fraction
        for o in sc.outages:
            if not o.probes or ps.name in o.probes:
                keep &= ~((scan >= o.t0) & (scan < o.t1))
        qual = np.full(n_scan, "good", dtype=object)
        if ps.bad_fraction > 0:
            qual[rng_bad.random(n_scan) < ps.bad_fraction] = "bad"
        idx = np.flatnonzero(keep)
        if sc.storage is not None:
            idx = _by_exception(scan[idx], amp[idx], lag[idx], qual[idx], sc.storage, idx)
        stored += len(idx)
        spd = speed_lin[si[idx]]
        if sc.speed_noise_rpm > 0:
            spd = spd + sc.speed_noise_rpm * rng_speed.standard_normal(len(idx))
        rows.append(pd.DataFrame({"t_s": sc.start + scan[idx], "probe": ps.name, "amplitude_um_pp": amp[idx],
                                  "phase_lag_deg": lag[idx], "speed_rpm": spd, "quality": qual[idx]}))
    samples = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=list(SAMPLE_COLUMNS))
    samples = samples.sort_values(["t_s", "probe"], kind="stable").reset_index(drop=True)[list(SAMPLE_COLUMNS)]
    samples["quality"] = samples["quality"].astype(str)

    # ---- metadata
    rotor_probes = {}
    try:
        rotor_probes = {p.name: p for p in model.load_rotor(system.source).probes} if system.source else {}
    except (SpiralwatchError, OSError, ValueError):
        rotor_probes = {}
    pis = []
    for nm in names:
        sp_ = system.probe(nm)
        rp = rotor_probes.get(nm)
        kind = "pedestal" if (rp is not None and rp.target == "pedestal") else sp_.kind
        pis.append(ProbeInfo(nm, float(sp_.z) if np.isfinite(sp_.z) else None, float(sp_.angle_deg), kind,
                             rp.bearing if rp is not None else None))
    extra = {
        "simulator": SCHEMA,
        "scenario": sc.name,
        "scenario_source": Path(sc.source).name,
        "seed": sc.seed,
        "duration_s": sc.duration_s,
        "sample_interval_s": sc.interval_s,
        "jitter_s": sc.jitter_s,
        "storage": None if sc.storage is None else vars(sc.storage).copy(),
        "hotspots": [{"name": h.name, "mechanism": h.mechanism, "q_per_s": h.q, "p": h.p, "h": h.h,
                      "h_speed_rpm": h.h_speed_rpm, "active_at_start": h.active, "q_period_s": h.q_period_s,
                      "q_machine": h.q_machine,
                      "saturation_um_pp": h.saturation_um_pp, "saturation": h.saturation} for h in hot],
        "unbalance": [{"where": w_, "me_kg_m": me, "angle_deg": ang} for w_, me, ang in unb],
        "load_unit": sc.load_unit,
        "noise": {ps.name: {"amplitude_um_pp": ps.noise_um_pp, "phase_deg": ps.noise_deg} for ps in specs},
    }
    meta = Metadata(machine=system.name, probes=tuple(pis), start_time=sc.start,
                    source=f"spiralwatch simulate {Path(sc.source).name}",
                    description=sc.description or sc.name, extra=extra)
    rec = Recording(samples=samples, events=tuple(events_out), metadata=meta, truth=truth_df)
    summary = _summary(sc, system, specs, segments, n_scan, stored, samples, events_out, warnings)
    return Simulation(recording=rec, segments=tuple(segments), summary=summary, warnings=tuple(warnings))


def _eigen(system, W, hot, act, qval, A) -> dict:
    """Model (exact reduced) and simulator (averaged, linearised) thermal eigenvalue of a piece."""
    out = {"alpha_per_s": math.nan, "omega_rad_s": math.nan, "period_s": math.nan, "direction": "none",
           "sim_alpha_per_s": math.nan, "sim_omega_rad_s": math.nan, "eig_note": ""}
    if not hot:
        return out
    ev = np.linalg.eigvals(A)
    lead = ev[np.argmax(ev.real)]
    out["sim_alpha_per_s"], out["sim_omega_rad_s"] = float(lead.real), float(lead.imag)
    if W <= 0:
        out["eig_note"] = "standstill or below min_speed_rpm"
        out["alpha_per_s"], out["omega_rad_s"] = -float(min(qval.values())), 0.0
        return out
    if act:
        inputs = [HeatInput(nm, mech, q, p) for nm, mech, q, p in act]
    else:  # no heat input: every bow decays, not turning (lambda = -q + iW exactly)
        inputs = [HeatInput(h.name, h.mechanism, qval[h.name], 0.0) for h in hot]
    try:
        tm = thermal_modes(system, W, inputs)
    except SpiralwatchError as err:
        try:
            tm = thermal_modes(system, W, inputs, method="dense")
            out["eig_note"] = f"dense solver ({err})"
        except SpiralwatchError as err2:
            out["eig_note"] = f"failed: {err2}"
            return out
    i = int(np.argmax(tm.alpha_per_s))
    om = 0.0 if not act else float(tm.omega_rad_s[i])  # p = 0: -q + iW exactly, no turning
    out.update(alpha_per_s=float(tm.alpha_per_s[i]), omega_rad_s=om,
               period_s=(2 * math.pi / abs(om)) if om else math.inf,
               direction=("none" if om == 0 else "forward" if om > 0 else "backward"))
    return out


def _by_exception(t, amp, lag, qual, st: Storage, idx):
    """Indices (into ``idx``) a historian stores: changed by more than a deadband, or heartbeat."""
    keep = []
    last_t = -math.inf
    last_a = last_p = None
    last_q = None
    for i in range(len(t)):
        store = last_a is None or (t[i] - last_t) >= st.heartbeat_s - 1e-9 or qual[i] != last_q
        if not store:
            dp = abs((lag[i] - last_p + 180.0) % 360.0 - 180.0)
            store = abs(amp[i] - last_a) > st.deadband_um_pp or dp > st.deadband_deg
        if store:
            keep.append(i)
            last_t, last_a, last_p, last_q = t[i], amp[i], lag[i], qual[i]
    return idx[np.array(keep, int)] if keep else idx[:0]


def _summary(sc, system, specs, segments, n_scan, stored, samples, events, warnings) -> dict:
    segs = []
    for s in segments:  # merge staircase pieces of a ramp into one entry
        if segs and s["ramp"] and segs[-1]["ramp"] and abs(segs[-1]["t1_s"] - s["t0_s"]) < 1e-9 \
                and segs[-1]["active"] == s["active"]:
            segs[-1]["t1_s"] = s["t1_s"]
            segs[-1]["speed_rpm_end"] = s["speed_rpm"]
            for k in ("alpha_per_s", "omega_rad_s", "period_s", "sim_alpha_per_s", "sim_omega_rad_s"):
                segs[-1][k] = None  # varies along a ramp (the truth table has it per step)
            segs[-1]["direction"] = None
            continue
        segs.append({k: s[k] for k in ("t0_s", "t1_s", "speed_rpm", "ramp", "active", "load", "alpha_per_s",
                                       "omega_rad_s", "period_s", "direction", "sim_alpha_per_s", "sim_omega_rad_s")})
    return {
        "scenario": sc.name,
        "source": sc.source,
        "machine": system.name,
        "start": sc.start_iso,
        "start_time_s": sc.start,
        "duration_s": sc.duration_s,
        "seed": sc.seed,
        "probes": [p.name for p in specs],
        "hotspots": [h.name for h in sc.hotspots],
        "heat_inputs": [{"name": h.name, "mechanism": h.mechanism, "q_per_s": h.q, "p": h.p, "h": h.h,
                         "h_speed_rpm": h.h_speed_rpm} for h in sc.hotspots],
        "scans": int(n_scan),
        "samples": int(len(samples)),
        "stored_fraction": float(stored / max(1, n_scan * len(specs))),
        "events": [{"t_s": e.t, "kind": e.kind, "value": e.value, "text": e.text} for e in events],
        "segments": segs,
        "warnings": list(warnings),
    }


# =========================================================================== checking helper


@dataclass(frozen=True)
class SpiralFit:
    """z(t) = c + b exp((alpha + i omega)(t - t0)) fitted to 1x phasors (um)."""

    c: complex
    b: complex
    alpha_per_s: float
    omega_rad_s: float
    t0: float
    rms_um: float

    @property
    def period_s(self) -> float:
        return 2 * math.pi / abs(self.omega_rad_s) if self.omega_rad_s else math.inf

    @property
    def direction(self) -> str:
        return "forward" if self.omega_rad_s > 0 else "backward" if self.omega_rad_s < 0 else "none"


def fit_spiral(t, z, *, omega0: float | None = None, alpha0: float = 0.0) -> SpiralFit:
    """Least-squares fit of z(t) = c + b exp((alpha + i omega)(t - t0)) (scipy least_squares).

    A check of the simulator (and of shipped recordings), not the monitor's tracker. c and
    b enter linearly and are eliminated (variable projection); (alpha, omega) start from
    ``omega0`` or from a scan over spiral periods of 5 min to 12 h in both directions.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t, float)
    z = np.asarray(z, complex)
    ok = np.isfinite(z)
    t, z = t[ok], z[ok]
    if len(t) < 6:
        raise ValueError("fit_spiral needs at least 6 finite phasors")
    t0 = float(t[0])
    tt = t - t0
    span = max(tt[-1], 1.0)

    def lin(al, om):
        e = np.exp(np.clip((al + 1j * om) * tt, -700, 700))
        X = np.column_stack([np.ones_like(e), e])
        cb, *_ = np.linalg.lstsq(X, z, rcond=None)
        return cb, z - X @ cb

    def res(x):
        _, r = lin(x[0] / span, x[1] / span)
        return np.concatenate([r.real, r.imag])

    if omega0 is None:
        best = None
        for per in np.geomspace(300.0, 12 * 3600.0, 60):
            for sgn in (1, -1):
                for al in (-2.0, 0.0, 2.0):
                    r = res([al, sgn * 2 * np.pi / per * span])
                    c = float(r @ r)
                    if best is None or c < best[0]:
                        best = (c, al, sgn * 2 * np.pi / per * span)
        x0 = [best[1], best[2]]
    else:
        x0 = [alpha0 * span, omega0 * span]
    sol = least_squares(res, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=4000)
    al, om = sol.x[0] / span, sol.x[1] / span
    cb, r = lin(al, om)
    return SpiralFit(complex(cb[0]), complex(cb[1]), float(al), float(om), t0, float(np.sqrt(np.mean(np.abs(r) ** 2))))


def phasors(samples: pd.DataFrame, probe: str):
    """(t_s, complex phasor um) of one probe from a samples table (good samples only)."""
    s = samples[(samples["probe"] == probe) & (samples["quality"] == "good")]
    z = 0.5 * s["amplitude_um_pp"].to_numpy() * np.exp(-1j * np.deg2rad(s["phase_lag_deg"].to_numpy()))
    return s["t_s"].to_numpy(float), z
