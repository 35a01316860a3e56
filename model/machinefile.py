"""Read a spiralwatch machine file (TOML, SI units) into a :class:`~model.rotor.Rotor`.

A machine file describes a rotor-bearing machine for hot-spot analysis: shaft sections,
disks, point masses, bearings and seals (constant or tabulated over speed), pedestals,
hot-spot seats and probes (THEORY.md sections 2-3). Alternatively ``[machine] ross``
points at a ROSS rotor file for the shaft, disks and bearings, and the machine file adds
only hot spots, probes and pedestals. The format is documented in docs/machine-file.md.

The mesh has a node at every section boundary and at every disk, point mass, bearing,
seal, probe and hot-spot seat end and middle; sections are then cut into equal elements
no longer than ``[mesh] max_element_length``. Nodes closer than ``MERGE_TOL`` merge.

Every mistake in the file raises :class:`~model.errors.MachineFileError` with a message
that names the entry, the key, the value, the bound and the file, e.g.::

    bearing 'NDE': kxx=-2e+08 N/m must be >= 0 at 3000 rpm (demo.toml, [[bearing]] #2)
"""

from __future__ import annotations

import bisect
import difflib
import math
import reprlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import MachineFileError
from .ross import read_ross
from .system import MAX_LENGTH, MAX_NODES
from .tomlio import read_toml
from .rotor import (
    COEFFS, MASS_COEFFS, Bearing, Disk, HotSpotSeat, Material, Pedestal, Probe, Rotor, ShaftSegment,
)

MERGE_TOL = 1e-9
"""Nodes (and positions) closer than this (m) are the same node."""

MIN_ELEMENT_ASPECT = 1e-3
"""Shortest shaft element as a fraction of its outer diameter. A shorter Timoshenko element
has a shear stiffness kGA/L so far above the rest of the model that the matrices lose all
digits (a 1 nm element on a 0.5 m shaft: stiffness ratio about 1e19); shipped machines have
0.026 or more."""

DEFAULT_MAX_ELEMENT_LENGTH = 0.1
"""Default ``[mesh] max_element_length`` (m)."""


DEFAULT_ALPHA_TH = 12e-6
"""Default thermal expansion coefficient of a material (1/K)."""

RPM = math.pi / 30.0  # rad/s per rpm

_REQUIRED = object()

_UNITS = {
    "E": "Pa", "G": "Pa", "rho": "kg/m^3", "alpha_th": "1/K", "length": "m", "z0": "m",
    "z1": "m", "z": "m", "od": "m", "id": "m", "od_left": "m", "od_right": "m",
    "id_left": "m", "id_right": "m", "width": "m", "diameter": "m", "mass": "kg", "mx": "kg",
    "my": "kg", "Id": "kg m^2", "Ip": "kg m^2", "kx": "N/m", "ky": "N/m", "cx": "N s/m",
    "cy": "N s/m", "max_element_length": "m", "rated_speed_rpm": "rpm", "speeds_rpm": "rpm",
    "angle_deg": "deg",
}
_UNITS.update({k: "N/m" for k in COEFFS[:4]})
_UNITS.update({k: "N s/m" for k in COEFFS[4:]})
_UNITS.update({k: "kg" for k in MASS_COEFFS})

TOP_KEYS = ("machine", "materials", "mesh", "shaft", "disk", "point_mass", "bearing", "seal",
            "pedestal", "hotspot", "probe")
MACHINE_KEYS = ("name", "description", "rated_speed_rpm", "ross")
MATERIAL_KEYS = ("E", "G", "poisson", "rho", "alpha_th")
MESH_KEYS = ("max_element_length",)
SHAFT_KEYS = ("name", "length", "od", "od_left", "od_right", "id", "id_left", "id_right",
              "material", "elements", "z0")
DISK_KEYS = ("name", "z", "mass", "Id", "Ip", "od", "id", "width", "material")
POINT_MASS_KEYS = ("name", "z", "mass")
SUPPORT_KEYS = ("name", "z", "speeds_rpm") + COEFFS + MASS_COEFFS
PEDESTAL_KEYS = ("mass", "mx", "my", "kx", "ky", "cx", "cy")
HOTSPOT_KEYS = ("name", "z0", "z1", "diameter", "alpha_th", "reference", "motion", "housing")
PROBE_KEYS = ("name", "z", "angle_deg", "kind", "target", "bearing")
NATIVE_ONLY = ("materials", "mesh", "shaft", "disk", "point_mass", "bearing", "seal")


_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = 60
_SHORT.maxlist, _SHORT.maxdict, _SHORT.maxlevel = 6, 4, 2


def _fmt(val) -> str:
    """A value as the user would have written it (floats in short form, long values cut)."""
    if isinstance(val, float):
        return f"{val:.6g}"
    return _SHORT.repr(val)


class _Table:
    """A TOML table with where it came from, and typed accessors that fail clearly.

    ``head`` names the entry (``bearing 'NDE'``), ``loc`` the file and table
    (``demo.toml, [[bearing]] #2``); errors read ``head: message (loc)``.
    """

    def __init__(self, data: dict, head: str, loc: str):
        self.data, self.head, self.loc = data, head, loc

    def error(self, msg: str) -> MachineFileError:
        return MachineFileError(f"{self.head}: {msg} ({self.loc})")

    def has(self, key: str) -> bool:
        return key in self.data

    def check_keys(self, allowed) -> None:
        """Reject keys not in ``allowed``, listing the allowed ones."""
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise self.error(f"unknown key {_fmt(key)}{hint}; allowed keys: {', '.join(allowed)}")

    def raw(self, key, default=_REQUIRED):
        """The value of ``key`` as read; ``default`` when absent (error if required)."""
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise self.error(f"missing required key {key!r}")
        return default

    def as_number(self, key, val, label=None) -> float:
        """``val`` (read from ``key``) as a finite float."""
        label = label or key
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise self.error(f"{label}={_fmt(val)} must be a number")
        if not math.isfinite(val):
            raise self.error(f"{label}={_fmt(val)} must be finite")
        return float(val)

    def check_bounds(self, key, val, gt=None, ge=None, lt=None, label=None, suffix=""):
        unit = _UNITS.get(key, "")
        shown = f"{label or key}={_fmt(val)}{' ' + unit if unit else ''}"
        if gt is not None and not val > gt:
            raise self.error(f"{shown} must be > {_fmt(gt)}{suffix}")
        if ge is not None and not val >= ge:
            raise self.error(f"{shown} must be >= {_fmt(ge)}{suffix}")
        if lt is not None and not val < lt:
            raise self.error(f"{shown} must be < {_fmt(lt)}{suffix}")

    def number(self, key, default=_REQUIRED, *, gt=None, ge=None, lt=None):
        """A finite float (or ``default`` when absent and not required)."""
        val = self.raw(key, default)
        if key not in self.data:
            return val
        val = self.as_number(key, val)
        self.check_bounds(key, val, gt=gt, ge=ge, lt=lt)
        if _UNITS.get(key) == "m" and abs(val) > MAX_LENGTH:
            raise self.error(f"{key}={_fmt(val)} m is beyond the {_fmt(MAX_LENGTH)} m any machine dimension may have")
        return val

    def integer(self, key, default=_REQUIRED, *, ge=None, le=None):
        val = self.raw(key, default)
        if key not in self.data:
            return val
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.error(f"{key}={_fmt(val)} must be an integer")
        self.check_bounds(key, val, ge=ge)
        if le is not None and val > le:
            raise self.error(f"{key}={val} must be <= {le}")
        return val

    def numbers(self, key, *, ge=None):
        """A non-empty list of finite floats."""
        val = self.raw(key, _REQUIRED)
        if not isinstance(val, list) or not val:
            raise self.error(f"{key}={_fmt(val)} must be a non-empty list of numbers")
        out = np.array([self.as_number(key, v, f"{key}[{i}]") for i, v in enumerate(val)])
        for i, v in enumerate(out):
            self.check_bounds(key, v, ge=ge, label=f"{key}[{i}]")
        return out

    def string(self, key, default=_REQUIRED, *, choices=None):
        val = self.raw(key, default)
        if key not in self.data:
            return val
        if not isinstance(val, str) or not val.strip():
            raise self.error(f"{key}={_fmt(val)} must be a non-empty string")
        if choices is not None and val not in choices:
            raise self.error(f"{key}={_fmt(val)} must be one of {', '.join(map(repr, choices))}")
        return val

    def exclusive(self, *groups) -> int:
        """Index of the one key group present (each group all-or-nothing); error otherwise."""
        present = [i for i, g in enumerate(groups) if any(k in self.data for k in g)]
        names = " or ".join("/".join(g) for g in groups)
        if len(present) != 1:
            if not present:
                raise self.error(f"give {names}")
            given = " and ".join("/".join(groups[i]) for i in present)
            raise self.error(f"give exactly one of {names}, not {given}")
        group = groups[present[0]]
        missing = [k for k in group if k not in self.data]
        if missing:
            raise self.error(f"{'/'.join(group)} go together; missing {', '.join(map(repr, missing))}")
        return present[0]


# --------------------------------------------------------------------------- reading


def _entries(data: dict, key: str, file: str, head_word: str) -> list[_Table]:
    """The ``[[key]]`` array of tables as _Table objects (``[]`` when absent)."""
    val = data.get(key, [])
    if not isinstance(val, list) or not all(isinstance(v, dict) for v in val):
        raise MachineFileError(
            f"{key} must be an array of tables written as [[{key}]] headers, "
            f"got {type(val).__name__} ({file})"
        )
    out = []
    for i, tab in enumerate(val, start=1):
        name = tab.get("name")
        head = f"{head_word} {_fmt(name)}" if isinstance(name, str) else f"{head_word} #{i}"
        out.append(_Table(tab, head, f"{file}, [[{key}]] #{i}"))
    return out


def _single(data: dict, key: str, file: str, head: str) -> _Table:
    val = data.get(key, {})
    if not isinstance(val, dict):
        raise MachineFileError(f"{head}: must be a table written as a [{key}] header ({file})")
    return _Table(val, head, file)


def _unique_names(tables: list[_Table], what: str) -> list[str]:
    names = []
    for t in tables:
        name = t.string("name")
        if name in names:
            raise t.error(f"duplicate {what} name {name!r}")
        names.append(name)
    return names


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class _Layer:
    idl: float
    odl: float
    idr: float
    odr: float
    material: Material
    shear: bool = True
    rotary_inertia: bool = True
    gyroscopic: bool = True
    tag: str = ""


@dataclass(frozen=True)
class _Section:
    """Shaft between za and zb (m), one or more layers, cut into elements <= h long."""

    za: float
    zb: float
    layers: tuple
    h: float


def _material(t: _Table, name: str) -> Material:
    E = t.number("E", gt=0)
    if t.exclusive(("G",), ("poisson",)) == 0:
        G_s = t.number("G", gt=0)
    else:
        nu = t.number("poisson", gt=-1.0, lt=0.5)
        G_s = E / (2.0 * (1.0 + nu))
    return Material(name, E, G_s, t.number("rho", gt=0), t.number("alpha_th", DEFAULT_ALPHA_TH, gt=0))


def _materials(data: dict, file: str) -> dict:
    mats = data.get("materials", {})
    if not isinstance(mats, dict):
        raise MachineFileError(f"materials: must be a table of [materials.NAME] tables ({file})")
    out = {}
    for name, tab in mats.items():
        if not isinstance(tab, dict):
            raise MachineFileError(
                f"material {name!r}: must be a table written as a [materials.{name}] header ({file})"
            )
        t = _Table(tab, f"material {name!r}", f"{file}, [materials.{name}]")
        t.check_keys(MATERIAL_KEYS)
        out[name] = _material(t, name)
    return out


def _lookup_material(t: _Table, materials: dict) -> Material:
    name = t.string("material")
    if name not in materials:
        raise t.error(
            f"material={name!r} is not defined; defined materials: {', '.join(materials) or 'none'} "
            "(add a [materials.NAME] table)"
        )
    return materials[name]


def _diameters(t: _Table, base: str, required: bool) -> tuple[float, float]:
    """(left, right) value of ``base`` ("od" or "id"): one key, or base_left and base_right.

    An optional one (the bore) is 0 when absent and may be 0; a required one must be > 0.
    """
    keys = (base + "_left", base + "_right")
    if not required and not any(t.has(k) for k in (base,) + keys):
        return 0.0, 0.0
    bound = {"gt": 0} if required else {"ge": 0}
    if t.exclusive((base,), keys) == 0:
        d = t.number(base, **bound)
        return d, d
    return t.number(keys[0], **bound), t.number(keys[1], **bound)


def _shaft_sections(data: dict, file: str, materials: dict, h_default: float) -> list[_Section]:
    tables = _entries(data, "shaft", file, "shaft section")
    if not tables:
        raise MachineFileError(
            f"no [[shaft]] sections: give the shaft, or [machine] ross = \"file\" ({file})"
        )
    sections = []
    z = 0.0
    for i, t in enumerate(tables):
        t.check_keys(SHAFT_KEYS)
        if t.has("z0"):
            if i > 0:
                raise t.error("z0 is allowed only on the first [[shaft]] section (sections are contiguous)")
            z = t.number("z0")
        length = t.number("length", gt=0)
        odl, odr = _diameters(t, "od", required=True)
        idl, idr = _diameters(t, "id", required=False)
        for side, di, do in (("left", idl, odl), ("right", idr, odr)):
            if di >= do:
                raise t.error(
                    f"inner diameter {_fmt(di)} m must be < outer diameter {_fmt(do)} m at the {side} end"
                )
        mat = _lookup_material(t, materials)
        n_el = t.integer("elements", None, ge=1, le=MAX_NODES)
        h = length / n_el if n_el is not None else h_default
        tag = t.string("name", f"shaft{i + 1}")
        sections.append(_Section(z, z + length, (_Layer(idl, odl, idr, odr, mat, tag=tag),), h))
        z += length
    return sections


def _ross_sections(rotor: Rotor) -> list[_Section]:
    """The ROSS rotor's elements as sections (layers kept), never subdivided."""
    zn = rotor.nodes_z
    by_n = {}
    for s in rotor.shaft:
        by_n.setdefault(s.n, []).append(
            _Layer(s.idl, s.odl, s.idr, s.odr, s.material, s.shear, s.rotary_inertia, s.gyroscopic, s.tag)
        )
    return [_Section(zn[n], zn[n + 1], tuple(layers), math.inf) for n, layers in sorted(by_n.items())]


def _mesh(sections: list[_Section], points, file: str) -> tuple[np.ndarray, tuple]:
    """Nodes and shaft elements: a node at every section end and point, elements <= h.

    Points closer than MERGE_TOL to a node already placed join it (section ends first).
    """
    forced = sorted({s.za for s in sections} | {sections[-1].zb})
    for p in sorted(points):
        i = bisect.bisect_left(forced, p)
        if all(abs(p - forced[j]) > MERGE_TOL for j in (i - 1, i) if 0 <= j < len(forced)):
            forced.insert(i, p)
    pieces = []
    for s in sections:
        cuts = [s.za] + [p for p in forced if s.za + MERGE_TOL < p < s.zb - MERGE_TOL] + [s.zb]
        for a, b in zip(cuts[:-1], cuts[1:]):
            pieces.append((s, a, b, 1 if math.isinf(s.h) else max(1, math.ceil((b - a) / s.h - 1e-9))))
    count = 1 + sum(p[3] for p in pieces)
    if count > MAX_NODES:
        raise MachineFileError(
            f"the mesh would have {count} nodes, more than the {MAX_NODES} allowed: make "
            f"[mesh] max_element_length or a section's elements coarser ({file})"
        )
    nodes = [sections[0].za]
    segments = []
    for s, a, b, n_el in pieces:
        for k in range(1, n_el + 1):
            z_left, z_right = nodes[-1], (b if k == n_el else a + (b - a) * k / n_el)
            _check_element_length(s, z_left, z_right, file)
            segments += _elements(s, len(nodes) - 1, z_left, z_right)
            nodes.append(z_right)
    return np.array(nodes), tuple(segments)


def _check_element_length(s: _Section, z_left: float, z_right: float, file: str) -> None:
    """MachineFileError when the element z_left..z_right is shorter than MIN_ELEMENT_ASPECT x its OD."""
    od = max(max(ly.odl, ly.odr) for ly in s.layers)
    if z_right - z_left < MIN_ELEMENT_ASPECT * od:
        raise MachineFileError(
            f"shaft element from z={_fmt(z_left)} to {_fmt(z_right)} m is {_fmt(z_right - z_left)} m long, "
            f"shorter than {_fmt(MIN_ELEMENT_ASPECT)} x its outer diameter {_fmt(od)} m: a section that "
            f"short, or a bearing, disk, probe or hot spot that close to a section end or another "
            f"point, leaves the stiffness matrix without accurate digits; join or move them ({file})"
        )


def _elements(s: _Section, n: int, z_left: float, z_right: float) -> list[ShaftSegment]:
    """One element per layer of section ``s`` from z_left to z_right (linear taper)."""
    t0, t1 = ((z - s.za) / (s.zb - s.za) for z in (z_left, z_right))
    out = []
    for ly in s.layers:
        out.append(
            ShaftSegment(
                n=n, L=z_right - z_left,
                idl=ly.idl + (ly.idr - ly.idl) * t0, odl=ly.odl + (ly.odr - ly.odl) * t0,
                idr=ly.idl + (ly.idr - ly.idl) * t1, odr=ly.odl + (ly.odr - ly.odl) * t1,
                material=ly.material, shear=ly.shear, rotary_inertia=ly.rotary_inertia,
                gyroscopic=ly.gyroscopic, tag=ly.tag,
            )
        )
    return out


def _check_on_shaft(t: _Table, key: str, z: float, sections) -> None:
    za, zb = sections[0].za, sections[-1].zb
    if not za - MERGE_TOL <= z <= zb + MERGE_TOL:
        raise t.error(f"{key}={_fmt(z)} m lies outside the shaft [{_fmt(za)}, {_fmt(zb)}] m")


def _section_at(sections, z: float) -> _Section:
    for s in sections:
        if z <= s.zb:
            return s
    return sections[-1]


# --------------------------------------------------------------------------- masses


@dataclass(frozen=True)
class _Mass:
    name: str
    z: float
    m: float
    Id: float
    Ip: float


def _disk(t: _Table, materials: dict) -> _Mass:
    t.check_keys(DISK_KEYS)
    name, z = t.string("name"), t.number("z")
    if t.exclusive(("mass", "Id", "Ip"), ("od", "width", "material")) == 0:
        if t.has("id"):
            raise t.error("id applies only to a disk given by od/width/material, not by mass/Id/Ip")
        return _Mass(name, z, t.number("mass", gt=0), t.number("Id", ge=0), t.number("Ip", ge=0))
    od, di, w = t.number("od", gt=0), t.number("id", 0.0, ge=0), t.number("width", gt=0)
    if di >= od:
        raise t.error(f"id={_fmt(di)} m must be < od={_fmt(od)} m")
    rho = _lookup_material(t, materials).rho
    m = rho * math.pi / 4.0 * (od**2 - di**2) * w
    Ip = m / 8.0 * (od**2 + di**2)
    return _Mass(name, z, m, Ip / 2.0 + m * w**2 / 12.0, Ip)


def _point_mass(t: _Table) -> _Mass:
    t.check_keys(POINT_MASS_KEYS)
    return _Mass(t.string("name"), t.number("z"), t.number("mass", gt=0), 0.0, 0.0)


# --------------------------------------------------------------------------- supports


@dataclass(frozen=True)
class _Support:
    name: str
    z: float
    kind: str
    speeds: tuple
    coeffs: dict
    pedestal: Pedestal | None


def _coefficients(t: _Table, kind: str) -> tuple[tuple, dict]:
    """(speeds in rad/s, {coefficient: array}); scalars are constant over the table.

    kxx, kyy, cxx, cyy are required; cross-coupled and mass coefficients default to 0.
    """
    rpm = None
    if t.has("speeds_rpm"):
        rpm = t.numbers("speeds_rpm", ge=0)
        for i in range(1, len(rpm)):
            if not rpm[i] > rpm[i - 1]:
                raise t.error(
                    f"speeds_rpm must be strictly increasing: speeds_rpm[{i}]={_fmt(rpm[i])} rpm "
                    f"follows speeds_rpm[{i - 1}]={_fmt(rpm[i - 1])} rpm"
                )
    n = 1 if rpm is None else len(rpm)
    coeffs = {}
    for c in COEFFS + MASS_COEFFS:
        val = t.raw(c, _REQUIRED if c in ("kxx", "kyy", "cxx", "cyy") else 0.0)
        if isinstance(val, list):
            if rpm is None:
                raise t.error(
                    f"{c} is a list of {len(val)} values but speeds_rpm is not given; add "
                    "speeds_rpm = [...] of the same length, or give a single number"
                )
            arr = t.numbers(c)
            if len(arr) != n:
                raise t.error(f"{c} has {len(arr)} values but speeds_rpm has {n}")
        else:
            arr = np.full(n, t.as_number(c, val))
        coeffs[c] = arr
    signed = ("cxx", "cyy") if kind == "seal" else ("kxx", "kyy", "cxx", "cyy")
    for c in signed:
        for i, v in enumerate(coeffs[c]):
            at = "" if rpm is None else f" at {_fmt(rpm[i])} rpm"
            t.check_bounds(c, v, ge=0, suffix=at)
    speeds = (0.0,) if rpm is None else tuple(float(r * RPM) for r in rpm)
    return speeds, coeffs


def _pedestal(t: _Table, extra_keys=()) -> Pedestal:
    t.check_keys(PEDESTAL_KEYS + tuple(extra_keys))
    if t.exclusive(("mass",), ("mx", "my")) == 0:
        mx = my = t.number("mass", gt=0)
    else:
        mx, my = t.number("mx", gt=0), t.number("my", gt=0)
    return Pedestal(mx, my, t.number("kx", gt=0), t.number("ky", gt=0),
                    t.number("cx", 0.0, ge=0), t.number("cy", 0.0, ge=0))


def _pedestal_table(t: _Table, parent_table: str) -> _Table:
    val = t.data["pedestal"]
    if not isinstance(val, dict):
        raise t.error(f"pedestal must be a table written as a [{parent_table}.pedestal] header")
    return _Table(val, f"{t.head} pedestal", f"{t.loc}, [{parent_table}.pedestal]")


def _support(t: _Table, kind: str) -> _Support:
    if kind == "seal" and t.has("pedestal"):
        raise t.error("a seal cannot have a pedestal; pedestals belong to [[bearing]] entries")
    t.check_keys(SUPPORT_KEYS + (("pedestal",) if kind == "bearing" else ()))
    name, z = t.string("name"), t.number("z")
    speeds, coeffs = _coefficients(t, kind)
    ped = _pedestal(_pedestal_table(t, kind)) if t.has("pedestal") else None
    return _Support(name, z, kind, speeds, coeffs, ped)


def _ross_pedestals(data: dict, file: str, bearings: list[Bearing]) -> list[Bearing]:
    """Attach ``[[pedestal]]`` entries (bearing = ROSS tag) to the ROSS bearings."""
    tags = {b.tag: b for b in bearings}
    out = dict(tags)
    for t in _entries(data, "pedestal", file, "pedestal"):
        tag = t.string("bearing")
        t.head = f"pedestal of {tag!r}"
        if tag not in tags:
            known = ", ".join(tags) or "none"
            raise t.error(f"bearing={tag!r} is not a bearing of the ROSS rotor; its bearings: {known}")
        if tags[tag].kind != "bearing":
            raise t.error(f"bearing={tag!r} is a seal; a seal cannot have a pedestal")
        if out[tag].pedestal is not None:
            raise t.error(f"bearing {tag!r} already has a pedestal from an earlier [[pedestal]]")
        out[tag] = replace(tags[tag], pedestal=_pedestal(t, ("bearing",)))
    return list(out.values())


# --------------------------------------------------------------------------- hot spots, probes


def _hotspot(t: _Table, sections, supports: dict) -> HotSpotSeat:
    """A hot-spot seat; ``supports`` maps bearing/seal names to (kind, z, has_pedestal)."""
    t.check_keys(HOTSPOT_KEYS)
    name = t.string("name")
    z0, z1 = t.number("z0"), t.number("z1")
    _check_on_shaft(t, "z0", z0, sections)
    _check_on_shaft(t, "z1", z1, sections)
    if not z1 > z0:
        raise t.error(f"z1={_fmt(z1)} m must be > z0={_fmt(z0)} m")
    if z1 - z0 < 1e3 * MERGE_TOL:
        raise t.error(f"seat length z1 - z0 = {_fmt(z1 - z0)} m must be >= {_fmt(1e3 * MERGE_TOL)} m")
    diameter = t.number("diameter", gt=0)
    mid = 0.5 * (z0 + z1)
    alpha = t.number("alpha_th", None, gt=0)
    if alpha is None:
        alpha = _section_at(sections, mid).layers[0].material.alpha_th
    reference = t.string("reference", "bearings", choices=("bearings", "seat"))
    motion = t.string("motion", "absolute", choices=("absolute", "relative"))
    housing = t.string("housing", None)
    if reference == "bearings":
        outside = [n for n, (k, z, _) in supports.items()
                   if k == "bearing" and (z < z0 - MERGE_TOL or z > z1 + MERGE_TOL)]
        if len(outside) < 2:
            raise t.error(
                f"fewer than two bearings lie outside the seat [{_fmt(z0)}, {_fmt(z1)}] m "
                f"(outside: {', '.join(map(repr, outside)) or 'none'}); set reference = \"seat\" "
                "to measure the deflection from the chord through the seat ends"
            )
    if motion == "relative":
        peds = sorted(n for n, (k, _, p) in supports.items() if p)
        if housing is None or housing not in peds:
            raise t.error(
                f"motion = \"relative\" needs housing = the name of a bearing with a pedestal "
                f"(housing={housing!r}; bearings with pedestals: {', '.join(map(repr, peds)) or 'none'})"
            )
    elif housing is not None:
        raise t.error(f"housing={housing!r} applies only with motion = \"relative\"")
    return HotSpotSeat(name, z0, z1, diameter, alpha, None, reference, motion, housing)


def _probe(t: _Table, sections, supports: dict) -> Probe:
    """A probe; a shaft probe without ``bearing`` refers to the nearest bearing."""
    t.check_keys(PROBE_KEYS)
    name = t.string("name")
    target = t.string("target", "shaft", choices=("shaft", "pedestal"))
    kind = t.string("kind", "relative" if target == "shaft" else "absolute", choices=("relative", "absolute"))
    angle = t.number("angle_deg")
    bearing = t.string("bearing", None)
    bearings = {n: (z, p) for n, (k, z, p) in supports.items() if k == "bearing"}
    if bearing is not None and bearing not in bearings:
        known = ", ".join(map(repr, bearings)) or "none"
        raise t.error(f"bearing={bearing!r} is not a bearing; bearings: {known}")
    if target == "pedestal":
        if kind != "absolute":
            raise t.error(
                'kind = "relative" does not apply to target = "pedestal" '
                "(a pedestal probe reads the pedestal's absolute motion)"
            )
        if bearing is None:
            raise t.error("target = \"pedestal\" needs bearing = the name of a bearing with a pedestal")
        if not bearings[bearing][1]:
            raise t.error(f"target = \"pedestal\" but bearing {bearing!r} has no pedestal")
        z = t.number("z", bearings[bearing][0])
    else:
        z = t.number("z")
        if bearing is None and kind == "relative" and bearings:
            bearing = min(bearings, key=lambda n: abs(bearings[n][0] - z))
    _check_on_shaft(t, "z", z, sections)
    return Probe(name, z, angle, kind, bearing, target)


# --------------------------------------------------------------------------- assembly


def _node_index(nodes: np.ndarray, z: float) -> int:
    """The node at ``z`` (the mesh put one within MERGE_TOL of every point)."""
    return int(np.argmin(np.abs(nodes - z)))


def _machine(data: dict, file: str) -> _Table:
    m = _single(data, "machine", file, "[machine]")
    if "machine" not in data:
        raise MachineFileError(f"missing [machine] table with at least name = \"...\" ({file})")
    m.check_keys(MACHINE_KEYS)
    return m


def _native(data: dict, file: str):
    """Sections, masses and supports from [[shaft]], [[disk]], [[point_mass]], [[bearing]], [[seal]]."""
    if "pedestal" in data:
        raise MachineFileError(
            f"[[pedestal]] is only for ROSS rotors ([machine] ross = ...); give a "
            f"[bearing.pedestal] table under its [[bearing]] instead ({file})"
        )
    materials = _materials(data, file)
    mesh = _single(data, "mesh", file, "[mesh]")
    mesh.check_keys(MESH_KEYS)
    h = mesh.number("max_element_length", DEFAULT_MAX_ELEMENT_LENGTH, gt=0)
    sections = _shaft_sections(data, file, materials, h)
    disks = _entries(data, "disk", file, "disk")
    pms = _entries(data, "point_mass", file, "point mass")
    _unique_names(disks + pms, "disk or point mass")
    masses = [_disk(t, materials) for t in disks] + [_point_mass(t) for t in pms]
    for t, m in zip(disks + pms, masses):
        _check_on_shaft(t, "z", m.z, sections)
    tables = [(t, "bearing") for t in _entries(data, "bearing", file, "bearing")]
    tables += [(t, "seal") for t in _entries(data, "seal", file, "seal")]
    _unique_names([t for t, _ in tables], "bearing or seal")
    supports = [_support(t, kind) for t, kind in tables]
    for (t, _), s in zip(tables, supports):
        _check_on_shaft(t, "z", s.z, sections)
    if not any(s.kind == "bearing" for s in supports):
        raise MachineFileError(f"no [[bearing]]: a machine needs at least one bearing ({file})")
    return sections, masses, supports, h


def _from_ross(data: dict, file: str, machine: _Table, ross: str):
    """Sections, masses and bearings of the ROSS rotor named by ``[machine] ross``."""
    present = [k for k in NATIVE_ONLY if k in data]
    if present:
        raise machine.error(
            f"ross={ross!r} gives the shaft, disks, bearings and seals, so "
            f"{', '.join(present)} must not be given too (only [[hotspot]], [[probe]], [[pedestal]])"
        )
    ross_path = Path(file).parent / ross
    try:
        rotor = read_ross(ross_path)
    except MachineFileError as err:
        raise machine.error(f"ross={ross!r}: {err}") from err
    zn = rotor.nodes_z
    masses = [_Mass(d.tag, zn[d.node], d.m, d.Id, d.Ip) for d in rotor.disks]
    bearings = _ross_pedestals(data, file, list(rotor.bearings))
    supports = [_Support(b.tag, zn[b.node], b.kind, b.speeds, b.coeffs, b.pedestal) for b in bearings]
    return _ross_sections(rotor), masses, supports, str(ross_path)


def load_machine_file(path) -> Rotor:
    """Read a machine file (TOML, SI units, speeds in rpm) into a :class:`Rotor`.

    Parameters
    ----------
    path : str or Path
        The machine file; ``[machine] ross`` is relative to its directory.

    Returns
    -------
    Rotor
        Nodes (m) with one at every section end, disk, point mass, bearing, seal, probe
        and hot-spot seat end and middle (``HotSpotSeat.node`` is the middle); bearing
        speeds and ``rated_speed`` in rad/s (rpm * pi / 30).

    Raises
    ------
    MachineFileError
        Missing or unreadable file, invalid TOML, unknown or missing keys, wrong types,
        values out of range, unknown names; the message names file, table, key and value.

    Examples
    --------
    >>> from model.rotor import assemble
    >>> rotor = load_machine_file("model/machines/demo_sr.toml")
    >>> [h.name for h in assemble(rotor).hotspots]
    ['SR1', 'SR2']
    """
    path = Path(path)
    file = str(path)
    data = read_toml(path, "machine file")
    top = _Table(data, "machine file", file)
    top.check_keys(TOP_KEYS)
    machine = _machine(data, file)
    name = machine.string("name")
    description = machine.string("description", "")
    rpm = machine.number("rated_speed_rpm", None, gt=0)
    ross = machine.string("ross", None)
    if ross is None:
        sections, masses, supports, h = _native(data, file)
        ross_file = None
    else:
        sections, masses, supports, ross_file = _from_ross(data, file, machine, ross)
        h = None
    sup_info = {s.name: (s.kind, s.z, s.pedestal is not None) for s in supports}
    hot_tables = _entries(data, "hotspot", file, "hot spot")
    probe_tables = _entries(data, "probe", file, "probe")
    _unique_names(hot_tables, "hot spot")
    _unique_names(probe_tables, "probe")
    seats = [_hotspot(t, sections, sup_info) for t in hot_tables]
    probes = [_probe(t, sections, sup_info) for t in probe_tables]
    points = [z for s in seats for z in (s.z0, 0.5 * (s.z0 + s.z1), s.z1)]
    if ross is None:
        points += [m.z for m in masses] + [s.z for s in supports] + [p.z for p in probes]
    nodes, segments = _mesh(sections, points, file)
    seats = [replace(s, node=_node_index(nodes, 0.5 * (s.z0 + s.z1))) for s in seats]
    disks = tuple(Disk(_node_index(nodes, m.z), m.m, m.Id, m.Ip, m.name) for m in masses)
    bearings = tuple(
        Bearing(s.name, _node_index(nodes, s.z), s.speeds, s.coeffs, s.pedestal, s.kind) for s in supports
    )
    return Rotor(
        name=name,
        nodes_z=tuple(float(z) for z in nodes),
        shaft=segments,
        disks=disks,
        bearings=bearings,
        hotspots=tuple(seats),
        probes=tuple(probes),
        rated_speed=None if rpm is None else rpm * RPM,
        source=file,
        extra={"description": description, "ross_file": ross_file, "max_element_length": h},
    )
