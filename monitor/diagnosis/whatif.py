"""What-if studies: how a modification moves the hot-spot stability threshold.

A modification file (TOML) describes changes to a machine; :func:`what_if` applies them,
recomputes the stability chart of the diagnosed hot spot(s) and mechanism (at the
diagnosed q) and reports the new threshold at rated speed, the new margin of the
diagnosed heat ratio and the speed ranges where spirals would grow, before and after.
The Eckert et al. options map onto it: low-friction brushes ([heat] ratio_factor),
stiffer bearings (tilting-pad: [[bearing]] kxx_factor...), a longer bearing span
([span] shift_m).

Format (every table optional; unknown keys are errors)::

    name = "tilting-pad bearings at NDE and END"

    [[bearing]]             # a bearing or seal of the machine, by name
    name = "NDE"
    kxx_factor = 3.0        # multiply a coefficient at every table speed ...
    cxx_factor = 0.8
    kxy = 0.0               # ... or set it: one number (all speeds) or a list per table speed
    kyx = 0.0

    [[pedestal]]            # the pedestal under a bearing
    bearing = "END"
    kx_factor = 2.0         # kx, ky, cx, cy, mass (mx and my) absolute or *_factor
    mass = 600.0

    [span]                  # move a bearing axially by shift_m (machine files only)
    bearing = "END"
    shift_m = 1.0           # outboard end bearing: the shaft is lengthened under it and the
                            # parts outboard of the bearing move with it ("stretch")

    [heat]
    ratio_factor = 0.54     # heat ratio times this at every speed (e.g. brush friction 0.14 / 0.26)

    [analysis]
    speeds_rpm = [300, 5400, 120]   # chart speeds: START, STOP, COUNT (default 5-150 % of rated)

Bearing, pedestal and heat changes work for every machine with an FE description
(machine files, ROSS rotors, machine files over ROSS rotors); a span change needs a
native machine file (the mesh is rebuilt from the edited file) and is reported as
unavailable for ROSS-based machines; exported matrices (.npz) allow only [heat].
"""

from __future__ import annotations

import copy
import math
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import model
from spiralwatch_errors import MachineFileError, SpiralwatchError
from model.thermal import mechanism_name, mechanism_order
from model.tomlio import read_toml

RPM = math.pi / 30.0
COEFF_KEYS = ("kxx", "kxy", "kyx", "kyy", "cxx", "cxy", "cyx", "cyy", "mxx", "mxy", "myx", "myy")
PED_KEYS = {"kx": "kx", "ky": "ky", "cx": "cx", "cy": "cy", "mx": "mx", "my": "my"}


class WhatIfError(SpiralwatchError, ValueError):
    """A modification file is malformed or cannot be applied to this machine."""


@dataclass(frozen=True)
class Modification:
    name: str = ""
    bearings: tuple = ()      # dicts: name + coefficient changes
    pedestals: tuple = ()     # dicts: bearing + changes
    span: tuple = ()          # dicts: bearing, shift_m, stretch
    heat_ratio_factor: float = 1.0
    speeds_rpm: tuple | None = None
    source: str = ""

    def describe(self) -> list[str]:
        out = []
        for b in self.bearings:
            ch = ", ".join(f"{k} {'x' + format(v, 'g') if k.endswith('_factor') else '= ' + str(v)}".replace(
                "_factor", "") for k, v in b.items() if k != "name")
            out.append(f"bearing {b['name']}: {ch}")
        for p in self.pedestals:
            ch = ", ".join(f"{k.replace('_factor', '')} {'x' + format(v, 'g') if k.endswith('_factor') else '= ' + str(v)}"
                           for k, v in p.items() if k != "bearing")
            out.append(f"pedestal of {p['bearing']}: {ch}")
        for s in self.span:
            out.append(f"bearing {s['bearing']} moved {s['shift_m']:+g} m")
        if self.heat_ratio_factor != 1.0:
            out.append(f"heat ratio x{self.heat_ratio_factor:g}")
        return out


def _num(v, where):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise WhatIfError(f"{where}: {v!r} must be a finite number")
    return float(v)


def parse_modification(data: dict, source: str = "<modification>") -> Modification:
    """Validate a modification table (see the module docstring)."""
    allowed = {"name", "description", "bearing", "pedestal", "span", "heat", "analysis"}
    bad = sorted(set(data) - allowed)
    if bad:
        raise WhatIfError(f"{source}: unknown key(s) {bad}; allowed: {sorted(allowed)}")
    bearings = []
    for i, t in enumerate(data.get("bearing", []) or []):
        where = f"{source}, [[bearing]] #{i + 1}"
        if not isinstance(t, dict) or "name" not in t:
            raise WhatIfError(f"{where}: needs name = the bearing or seal to change")
        entry = {"name": str(t["name"])}
        for k, v in t.items():
            if k == "name":
                continue
            base = k[:-7] if k.endswith("_factor") else k
            if base not in COEFF_KEYS:
                raise WhatIfError(f"{where}: unknown key {k!r}; use {', '.join(COEFF_KEYS)} or <coeff>_factor")
            if k.endswith("_factor"):
                f = _num(v, f"{where}, {k}")
                if f < 0:
                    raise WhatIfError(f"{where}: {k}={f} must be >= 0")
                entry[k] = f
            elif isinstance(v, list):
                entry[k] = [_num(x, f"{where}, {k}") for x in v]
            else:
                entry[k] = _num(v, f"{where}, {k}")
        bearings.append(entry)
    pedestals = []
    for i, t in enumerate(data.get("pedestal", []) or []):
        where = f"{source}, [[pedestal]] #{i + 1}"
        if not isinstance(t, dict) or ("bearing" not in t and "name" not in t):
            raise WhatIfError(f"{where}: needs bearing = the bearing whose pedestal changes")
        entry = {"bearing": str(t.get("bearing", t.get("name")))}
        for k, v in t.items():
            if k in ("bearing", "name"):
                continue
            base = k[:-7] if k.endswith("_factor") else k
            if base not in (*PED_KEYS, "mass"):
                raise WhatIfError(f"{where}: unknown key {k!r}; use kx, ky, cx, cy, mass (mx, my) or *_factor")
            val = _num(v, f"{where}, {k}")
            if val < 0 or (base in ("kx", "ky", "mass", "mx", "my") and not k.endswith("_factor") and val <= 0):
                raise WhatIfError(f"{where}: {k}={val} must be > 0")
            entry[k] = val
        pedestals.append(entry)
    spans = data.get("span", [])
    if isinstance(spans, dict):
        spans = [spans]
    span = []
    for i, t in enumerate(spans or []):
        where = f"{source}, [span] #{i + 1}"
        if not isinstance(t, dict) or "bearing" not in t or "shift_m" not in t:
            raise WhatIfError(f"{where}: needs bearing and shift_m")
        bad = sorted(set(t) - {"bearing", "shift_m", "stretch"})
        if bad:
            raise WhatIfError(f"{where}: unknown key(s) {bad}; allowed bearing, shift_m, stretch")
        span.append({"bearing": str(t["bearing"]), "shift_m": _num(t["shift_m"], f"{where}, shift_m"),
                     "stretch": t.get("stretch")})
    heat = data.get("heat", {}) or {}
    bad = sorted(set(heat) - {"ratio_factor"})
    if bad:
        raise WhatIfError(f"{source}, [heat]: unknown key(s) {bad}; allowed: ratio_factor")
    hf = _num(heat.get("ratio_factor", 1.0), f"{source}, [heat] ratio_factor")
    if hf <= 0:
        raise WhatIfError(f"{source}, [heat]: ratio_factor={hf} must be > 0")
    an = data.get("analysis", {}) or {}
    bad = sorted(set(an) - {"speeds_rpm"})
    if bad:
        raise WhatIfError(f"{source}, [analysis]: unknown key(s) {bad}; allowed: speeds_rpm")
    speeds = None
    if "speeds_rpm" in an:
        v = an["speeds_rpm"]
        if not (isinstance(v, list) and len(v) == 3):
            raise WhatIfError(f"{source}, [analysis] speeds_rpm must be [START, STOP, COUNT]")
        a, b, n = _num(v[0], "START"), _num(v[1], "STOP"), int(_num(v[2], "COUNT"))
        if not (0 < a < b) or n < 2:
            raise WhatIfError(f"{source}, [analysis] speeds_rpm={v}: need 0 < START < STOP and COUNT >= 2")
        speeds = tuple(np.linspace(a, b, n).tolist())
    return Modification(name=str(data.get("name", data.get("description", ""))), bearings=tuple(bearings),
                        pedestals=tuple(pedestals), span=tuple(span), heat_ratio_factor=hf, speeds_rpm=speeds,
                        source=source)


def load_modification(path) -> Modification:
    p = Path(path)
    return parse_modification(read_toml(p, "modification file", WhatIfError), str(p))


# --------------------------------------------------------------------------- sweeps

SWEEP_TABLES = ("bearing", "pedestal", "span", "heat")
MAX_SWEEP = 1000


def sweep_values(text: str, where: str) -> list[float]:
    """``START:STOP:N`` (N evenly spaced, ends included), ``START:STOP:N:log`` (geometric) or
    ``V1,V2,...`` as floats; a malformed value is a :class:`WhatIfError` naming it."""
    def num(x):
        try:
            v = float(x)
        except ValueError:
            raise WhatIfError(f"{where}: {x.strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise WhatIfError(f"{where}: {x.strip()!r} must be finite")
        return v

    if ":" in text:
        parts = text.split(":")
        if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3].strip() not in ("lin", "log")):
            raise WhatIfError(f"{where}: {text!r}: use START:STOP:N, START:STOP:N:log or V1,V2,...")
        a, b = num(parts[0]), num(parts[1])
        try:
            n = int(parts[2])
        except ValueError:
            raise WhatIfError(f"{where}: N={parts[2].strip()!r} must be a whole number") from None
        if not 2 <= n <= MAX_SWEEP:
            raise WhatIfError(f"{where}: N={n} must be in [2, {MAX_SWEEP}]")
        if len(parts) == 4 and parts[3].strip() == "log":
            if a <= 0 or b <= 0:
                raise WhatIfError(f"{where}: a log sweep needs START and STOP > 0 (got {a:g}, {b:g})")
            return np.geomspace(a, b, n).tolist()
        return np.linspace(a, b, n).tolist()
    vals = [num(x) for x in text.split(",") if x.strip()]
    if not vals or len(vals) > MAX_SWEEP:
        raise WhatIfError(f"{where}: {text!r}: give 1 to {MAX_SWEEP} values")
    return vals


def sweep_modifications(text: str) -> list[Modification]:
    """The modifications of a one-parameter sweep ``KEY=VALUES`` (``--sweep``).

    KEY names fields of the modification format (module docstring), one table at a time:

    * ``bearing.NAME.FIELD[+FIELD...]``: FIELD a coefficient (kxx ... myy, set) or
      ``<coeff>_factor``, e.g. ``bearing.DE.kxx_factor+kyy_factor`` (the DE bearing's direct
      stiffnesses scaled together);
    * ``pedestal.BEARING.FIELD[+FIELD...]``: kx, ky, cx, cy, mass (mx, my) or ``*_factor``;
    * ``span.BEARING.shift_m``; ``heat.ratio_factor``.

    VALUES: ``START:STOP:N``, ``START:STOP:N:log`` or ``V1,V2,...`` (:func:`sweep_values`).
    Point i is the modification setting every FIELD to value i; each is validated as a
    modification file would be, so an out-of-range value names the sweep and the field.
    """
    where = f"--sweep {text!r}"
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise WhatIfError(f"{where}: use KEY=START:STOP:N (e.g. bearing.DE.kxx_factor+kyy_factor=0.5:2:7:log)")
    table, _, rest = key.partition(".")
    if table not in SWEEP_TABLES:
        raise WhatIfError(f"{where}: {table!r} is not a sweepable table; use one of {', '.join(SWEEP_TABLES)}")
    if table == "heat":
        if rest != "ratio_factor":
            raise WhatIfError(f"{where}: the heat key is heat.ratio_factor (got {key!r})")
        name, fields = None, ["ratio_factor"]
    else:
        name, dot, field = rest.rpartition(".")
        fields = [f.strip() for f in field.split("+")]
        if not dot or not name or not all(fields):
            raise WhatIfError(f"{where}: {key!r}: use {table}.NAME.FIELD (e.g. {table}."
                              + ("DE.kxx_factor" if table == "bearing" else "DE.shift_m" if table == "span"
                                 else "DE.mass_factor") + ")")
        if table == "span" and fields != ["shift_m"]:
            raise WhatIfError(f"{where}: the span field is shift_m (got {field!r})")
    vals = sweep_values(values, where)
    out = []
    for v in vals:
        if table == "heat":
            data = {"heat": {"ratio_factor": v}}
        elif table == "span":
            data = {"span": {"bearing": name, "shift_m": v}}
        else:
            data = {table: [{("name" if table == "bearing" else "bearing"): name, **{f: v for f in fields}}]}
        out.append(parse_modification({"name": f"{key} = {v:.4g}", **data}, where))
    return out


# --------------------------------------------------------------------------- TOML writing


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise WhatIfError(f"cannot write {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise WhatIfError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def dump_toml(data: dict) -> str:
    """A minimal TOML writer for machine-file dictionaries (tables, arrays of tables)."""
    lines = []

    def is_table_array(v):
        return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    def emit(prefix, d):
        scal = {k: v for k, v in d.items() if not isinstance(v, dict) and not is_table_array(v)}
        for k, v in scal.items():
            lines.append(f"{_key(k)} = {_toml_value(v)}")
        for k, v in d.items():
            name = f"{prefix}.{_key(k)}" if prefix else _key(k)
            if isinstance(v, dict):
                lines.append("")
                lines.append(f"[{name}]")
                emit(name, v)
            elif is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(name, item)

    emit("", data)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- applying


def _machine_path(spec) -> Path | None:
    p = Path(spec)
    if p.exists():
        return p
    shipped = model.MACHINES_DIR / f"{spec}.toml"
    return shipped if shipped.exists() else None


def _is_ross_based(path: Path) -> bool:
    try:
        data = read_toml(path, "machine file")
    except MachineFileError:
        return False
    return "ross" in data.get("machine", {}) or "ross_version" in data or any(k.startswith("ShaftElement_") for k in data)


def _shift_span(path: Path, span: dict) -> tuple[str, list[str]]:
    """Edited machine-file text with one bearing moved; returns (text, notes)."""
    data = copy.deepcopy(read_toml(path, "machine file"))
    notes = []
    bearings = data.get("bearing", [])
    names = [b.get("name") for b in bearings]
    if span["bearing"] not in names:
        raise WhatIfError(f"[span]: no bearing {span['bearing']!r} in {path} (bearings: {names})")
    b = bearings[names.index(span["bearing"])]
    z_old = float(b["z"])
    dz = span["shift_m"]
    zs = sorted(float(x["z"]) for x in bearings)
    outboard_hi = z_old >= zs[-1] and dz > 0
    outboard_lo = z_old <= zs[0] and dz < 0
    stretch = span["stretch"] if span["stretch"] is not None else (outboard_hi or outboard_lo)
    if not stretch:
        b["z"] = z_old + dz
        notes.append(f"bearing {span['bearing']} moved from z = {z_old:g} m to {z_old + dz:g} m")
        return dump_toml(data), notes
    # stretch: lengthen the shaft at the bearing; everything on the far side moves with it
    sections = data.get("shaft", [])
    z = float(sections[0].get("z0", 0.0)) if sections else 0.0
    bounds = []
    for s in sections:
        bounds.append((z, z + float(s["length"])))
        z += float(s["length"])
    if dz > 0:
        # the section holding the bearing (inboard side) grows; parts at z >= z_old move out
        idx = next((i for i, (a, c) in enumerate(bounds) if a < z_old <= c + 1e-12), None)
        if idx is None:
            raise WhatIfError(f"[span]: bearing {span['bearing']!r} at z = {z_old} m is not on the shaft")
        s = sections[idx]
        if "od_left" in s or "id_left" in s:
            raise WhatIfError(f"[span]: the shaft section under bearing {span['bearing']!r} is tapered; "
                              "give stretch = false and a shift that stays on the shaft")
        s["length"] = float(s["length"]) + dz

        def move(x):
            return x + dz if x >= z_old - 1e-9 else x
    else:
        idx = next((i for i, (a, c) in enumerate(bounds) if a - 1e-12 <= z_old < c), None)
        if idx is None:
            raise WhatIfError(f"[span]: bearing {span['bearing']!r} at z = {z_old} m is not on the shaft")
        s = sections[idx]
        if "od_left" in s or "id_left" in s:
            raise WhatIfError(f"[span]: the shaft section under bearing {span['bearing']!r} is tapered")
        s["length"] = float(s["length"]) - dz
        if idx == 0:
            sections[0]["z0"] = float(sections[0].get("z0", 0.0)) + dz

        def move(x):
            return x + dz if x <= z_old + 1e-9 else x
        if idx != 0:
            raise WhatIfError("[span]: moving an inboard-end bearing outwards is supported only when it sits on "
                              "the first shaft section")
    for key in ("bearing", "seal", "disk", "point_mass", "probe"):
        for t in data.get(key, []) or []:
            if "z" in t:
                t["z"] = move(float(t["z"]))
    for t in data.get("hotspot", []) or []:
        z0, z1 = float(t["z0"]), float(t["z1"])
        if (z0 - z_old) * (z1 - z_old) < 0:
            raise WhatIfError(f"[span]: hot spot {t.get('name')!r} straddles bearing {span['bearing']!r}")
        t["z0"], t["z1"] = move(z0), move(z1)
    notes.append(f"bearing {span['bearing']} moved {dz:+g} m with the shaft lengthened under it "
                 f"(section {s.get('name', idx + 1)!r}: {float(s['length']) - abs(dz):g} -> {float(s['length']):g} m);"
                 " outboard parts moved with it")
    return dump_toml(data), notes


def _coef_array(current, value, where):
    cur = np.asarray(current, float)
    if isinstance(value, list):
        if len(value) != len(cur):
            raise WhatIfError(f"{where}: {len(value)} values for a table of {len(cur)} speeds")
        return np.asarray(value, float)
    return np.full(len(cur), float(value))


def _check_names(bearings, mod: Modification) -> None:
    """Every bearing, seal and pedestal ``mod`` names is one of ``bearings`` (else WhatIfError)."""
    tags = {b.tag: b for b in bearings}
    src = f"{mod.source}: " if mod.source and mod.source != "<modification>" else ""
    for ch in mod.bearings:
        if ch["name"] not in tags:
            raise WhatIfError(f"{src}[[bearing]] {ch['name']!r}: no such bearing or seal (have: {', '.join(tags)})")
    for ch in mod.pedestals:
        if ch["bearing"] not in tags:
            raise WhatIfError(f"{src}[[pedestal]] {ch['bearing']!r}: no such bearing (have: {', '.join(tags)})")
        if tags[ch["bearing"]].pedestal is None:
            raise WhatIfError(f"{src}[[pedestal]]: bearing {ch['bearing']!r} has no pedestal in this machine")


def check_targets(spec, mods) -> None:
    """Fail early: every bearing and pedestal the modifications ``mods`` name exists in the
    machine ``spec`` (one error naming the first that does not and its source), so a sweep
    stops at start rather than in every task. Machines without an FE description pass
    (:func:`apply_modification` reports what it cannot apply)."""
    path = _machine_path(spec)
    if path is None or path.suffix == ".npz" or not any(m.bearings or m.pedestals for m in mods):
        return
    bearings = model.load_rotor(path).bearings
    for m in mods:
        _check_names(bearings, m)


def apply_modification(spec, mod: Modification):
    """The modified machine: (RotorSystem, notes, unavailable)."""
    notes, unavailable = [], []
    path = _machine_path(spec)
    fe = path is not None and path.suffix != ".npz"
    if not fe and (mod.bearings or mod.pedestals or mod.span):
        unavailable.append("bearing, pedestal and span changes need an FE description; this machine is given as "
                           "exported matrices (.npz): only [heat] is applied")
        return model.load_machine(spec), notes, unavailable
    if not fe:
        return model.load_machine(spec), notes, unavailable
    if mod.span:
        if _is_ross_based(path):
            unavailable.append("span: the mesh of a ROSS rotor comes from ROSS; move the bearing in ROSS "
                               "(or give the machine as a native machine file) - span change not applied")
            rotor = model.load_rotor(path)
        else:
            cur = path
            with tempfile.TemporaryDirectory() as d:
                for sp_ in mod.span:
                    t, n = _shift_span(cur, sp_)
                    notes += n
                    cur = Path(d) / f"modified_{len(notes)}.toml"
                    cur.write_text(t)
                try:
                    rotor = model.load_rotor(cur)
                except MachineFileError as err:
                    raise WhatIfError(f"[span]: the modified machine is invalid: {err}") from err
    else:
        rotor = model.load_rotor(path)
    _check_names(rotor.bearings, mod)
    tags = {b.tag: i for i, b in enumerate(rotor.bearings)}
    bearings = list(rotor.bearings)
    for ch in mod.bearings:
        i = tags[ch["name"]]
        b = bearings[i]
        coeffs = {k: np.asarray(v, float).copy() for k, v in b.coeffs.items()}
        ns = len(b.speeds)
        for k, v in ch.items():
            if k == "name":
                continue
            base = k[:-7] if k.endswith("_factor") else k
            cur = coeffs.get(base, np.zeros(ns))
            coeffs[base] = cur * v if k.endswith("_factor") else _coef_array(cur, v, f"[[bearing]] {ch['name']} {k}")
        for kk in ("kxx", "kyy", "cxx", "cyy"):
            if np.any(coeffs.get(kk, np.zeros(1)) < 0) and b.kind == "bearing":
                raise WhatIfError(f"[[bearing]] {ch['name']!r}: {kk} would be negative")
        bearings[i] = replace(b, coeffs=coeffs)
    for ch in mod.pedestals:
        i = tags[ch["bearing"]]
        b = bearings[i]
        pd = b.pedestal
        vals = {"mx": pd.mx, "my": pd.my, "kx": pd.kx, "ky": pd.ky, "cx": pd.cx, "cy": pd.cy}
        for k, v in ch.items():
            if k == "bearing":
                continue
            base = k[:-7] if k.endswith("_factor") else k
            keys = ("mx", "my") if base == "mass" else (base,)
            for kk in keys:
                vals[kk] = vals[kk] * v if k.endswith("_factor") else v
        bearings[i] = replace(b, pedestal=replace(pd, **vals))
    rotor = replace(rotor, bearings=tuple(bearings))
    return model.assemble(rotor), notes, unavailable


# --------------------------------------------------------------------------- study


@dataclass(frozen=True)
class WhatIfResult:
    modification: Modification
    hotspots: tuple
    mechanism: str
    q: float
    p: float
    rated_speed_rpm: float
    before: dict
    after: dict
    notes: tuple = ()
    unavailable: tuple = ()

    def to_dict(self) -> dict:
        return {
            "name": self.modification.name,
            "source": self.modification.source,
            "changes": self.modification.describe(),
            "hotspots": list(self.hotspots),
            "mechanism": self.mechanism,
            "q_per_s": self.q,
            "p": self.p,
            "rated_speed_rpm": self.rated_speed_rpm,
            "before": self.before,
            "after": self.after,
            "notes": list(self.notes),
            "unavailable": list(self.unavailable),
        }


def _f(x):
    return float(x) if x is not None and np.isfinite(x) else None


def _study(system, hotspots, mechanism, q, p, speeds_rpm, rated_rpm, heat_factor):
    from monitor.diagnosis.diagnosis import chart_for, governing_mode, unstable_ranges

    k = mechanism_order(mechanism)
    allsp = np.unique(np.concatenate([np.asarray(speeds_rpm, float), [rated_rpm]]))
    ch, hs, dirs = chart_for(system, hotspots, mechanism, q, allsp)
    h = heat_factor * p * (allsp * RPM) ** (k + 1) / q
    i = int(np.argmin(np.abs(allsp - rated_rpm)))
    hsr = _f(hs[i])
    hr = float(h[i])
    gm = None
    try:
        W = rated_rpm * RPM
        shape = np.tile(np.array([1.0, -1.0j]), len(hotspots)) / math.sqrt(2 * len(hotspots))
        gm = governing_mode(system, W, hotspots, shape, mechanism)
    except SpiralwatchError:
        gm = None
    return {
        "h_star_rated": hsr,
        "h_rated": hr,
        "margin_rated": (hsr / hr) if hsr else None,
        "stable_at_rated": (hsr is None) or (hr < hsr),
        "direction_rated": dirs[i],
        "unstable_ranges": [{"from_rpm": a, "to_rpm": b, "direction": d} for a, b, d in unstable_ranges(allsp, h, hs, dirs)],
        "chart": {"speeds_rpm": allsp.tolist(), "h_star": [_f(x) for x in hs], "h": h.tolist(), "direction": list(dirs)},
        "governing_mode": gm,
    }


def study_grid(system, mod: Modification, speeds_rpm=None) -> tuple[float, np.ndarray]:
    """(rated speed rpm, chart speeds rpm) of a what-if on ``system``: ``speeds_rpm``, else the
    modification's [analysis] speeds_rpm, else 5-150 % of rated in 60 steps."""
    rated = system.rated_speed / RPM if system.rated_speed else None
    if rated is None:
        raise WhatIfError(f"machine {system.name!r} has no rated speed: a what-if needs one")
    speeds = speeds_rpm if speeds_rpm is not None else (mod.speeds_rpm or np.linspace(0.05 * rated, 1.5 * rated, 60))
    return float(rated), np.asarray(speeds, float)


def baseline_study(system, hotspots, mechanism, q, p, rated_rpm, speeds_rpm) -> dict:
    """The "before" half of a what-if: the unmodified machine (shared by every modification
    evaluated on the same chart speeds)."""
    return _study(system, hotspots, mechanism_name(mechanism), q, p, speeds_rpm, rated_rpm, 1.0)


def modified_study(spec, hotspots, mechanism, q, p, mod: Modification, rated_rpm, speeds_rpm,
                   before: dict) -> WhatIfResult:
    """The "after" half: rebuild ``spec`` with ``mod`` applied and study it next to ``before``
    (:func:`baseline_study` on the same speeds). Needs no unmodified RotorSystem, so a Dask
    worker can run it from plain arguments."""
    mechanism = mechanism_name(mechanism)
    new, notes, unavailable = apply_modification(spec, mod)
    for nm in hotspots:
        new.hotspot(nm)
    after = _study(new, hotspots, mechanism, q, p, speeds_rpm, rated_rpm, mod.heat_ratio_factor)
    return WhatIfResult(mod, tuple(hotspots), mechanism, float(q), float(p), float(rated_rpm), before, after,
                        tuple(notes), tuple(unavailable))


def what_if(spec, system, hotspots, mechanism, q, p, mod: Modification, *, speeds_rpm=None) -> WhatIfResult:
    """Threshold, margin and unstable ranges before and after ``mod``.

    Parameters
    ----------
    spec : machine name or path (to rebuild the modified machine)
    system : RotorSystem of the unmodified machine
    hotspots, mechanism, q, p : the diagnosed explanation (h = p W^(k+1) / q)
    mod : Modification
    """
    rated, speeds = study_grid(system, mod, speeds_rpm)
    before = baseline_study(system, hotspots, mechanism, q, p, rated, speeds)
    return modified_study(spec, hotspots, mechanism, q, p, mod, rated, speeds, before)


def limit_cycle_what_if(spec, system, mod: Modification, speeds_rpm, mechanism: str, h0: float, law, *,
                        q: float = 1e-3, hotspots=None, h_speed_rpm=None, heat_factor=None, progress=None):
    """Limit-circle amplitude before and after ``mod`` at each speed (model.limit).

    The same saturating heat input h = h0 f(s / s_sat) (``law``: model.limit.SaturationLaw;
    h0 held, or given at ``h_speed_rpm`` with p held) on the machine and on the modified
    one, h0 times ``heat_factor`` (default the modification's [heat] ratio_factor) after
    it. Returns (the modified RotorSystem, tuple of model.limit.LimitCycleComparison,
    notes, unavailable).
    """
    from model.limit import compare_limit_cycles, heat_ratio_at

    new, notes, unavailable = apply_modification(spec, mod)
    factor = mod.heat_ratio_factor if heat_factor is None else heat_factor
    ref = None if h_speed_rpm is None else h_speed_rpm * RPM
    out = []
    for i, rpm in enumerate(speeds_rpm):
        W = float(rpm) * RPM
        out.append(compare_limit_cycles(system, new, W, mechanism, heat_ratio_at(h0, W, mechanism, ref), law, q=q,
                                        hotspots=hotspots, heat_factor_after=factor))
        if progress is not None:
            progress(i + 1, len(speeds_rpm))
    return new, tuple(out), tuple(notes), tuple(unavailable)
