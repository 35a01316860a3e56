"""Read rotors saved by ROSS (``ross.Rotor.save``, ROSS 2.x TOML) without importing ROSS.

Supported elements: ``ShaftElement`` (with its ``.material`` table), ``DiskElement``,
``PointMass``, ``BearingElement`` and ``SealElement`` (coefficient lists over
``frequency`` in rad/s). Element matrices are recomputed from the geometry with
spiralwatch's own Timoshenko element (the same formulation as ROSS's, Cowper's shear
coefficient), so the ROSS file is a geometry exchange format, not a matrix dump.
Node positions follow ROSS: node n+1 sits one element length after node n.
"""

from __future__ import annotations

import reprlib
from pathlib import Path

import numpy as np

from .errors import MachineFileError
from .tomlio import read_toml
from .rotor import COEFFS, MASS_COEFFS, Bearing, Disk, Material, Rotor, ShaftSegment
from .system import MAX_LENGTH, MAX_NODES


def _short(val) -> str:
    """``val`` for a message: floats in short form, long values cut."""
    return f"{val:.6g}" if isinstance(val, float) else reprlib.repr(val)


def _num(table, key, where, path, default=None, *, gt=None, ge=None, lt=None, le=None, unit=""):
    """``table[key]`` as a finite float within the bounds given (``default`` when absent)."""
    if key not in table:
        if default is not None:
            return default
        raise MachineFileError(f"{where}: missing key {key!r} ({path})")
    val = table[key]
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise MachineFileError(f"{where}: {key}={_short(val)} must be a number ({path})")
    if not np.isfinite(val):
        raise MachineFileError(f"{where}: {key}={_short(val)} must be finite ({path})")
    for bound, ok, word in ((gt, lambda b: val > b, ">"), (ge, lambda b: val >= b, ">="),
                            (lt, lambda b: val < b, "<"), (le, lambda b: val <= b, "<=")):
        if bound is not None and not ok(bound):
            raise MachineFileError(f"{where}: {key}={val:.6g}{unit} must be {word} {bound:g} ({path})")
    return float(val)


def _node(table, where, path) -> int:
    """The element's node number ``n``: a whole number in 0 .. MAX_NODES."""
    n = _num(table, "n", where, path)
    if n != int(n) or not 0 <= n <= MAX_NODES:
        raise MachineFileError(f"{where}: n={_short(table['n'])} must be a whole number in 0..{MAX_NODES} ({path})")
    return int(n)


def _series(tab, key, where, path, default):
    """A coefficient or ``frequency``: a number or a non-empty flat list of finite numbers."""
    val = tab.get(key, default)
    vals = val if isinstance(val, list) else [val]
    if not vals or len(vals) > 10_000 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in vals):
        raise MachineFileError(
            f"{where}: {key}={_short(val)} must be a number or a non-empty list of up to 10000 numbers ({path})"
        )
    arr = np.array(vals, float)
    if not np.all(np.isfinite(arr)):
        raise MachineFileError(f"{where}: {key} has non-finite values ({path})")
    return arr


def read_ross(path, *, name: str | None = None, hotspots=(), probes=(), rated_speed=None) -> Rotor:
    """Read a ROSS rotor TOML file into a :class:`~model.rotor.Rotor`.

    Parameters
    ----------
    path : str or Path
        The TOML file written by ``ross.Rotor.save``.
    hotspots, probes : sequences of HotSpotSeat and Probe
        ROSS has no notion of either; a machine file that references a ROSS rotor
        supplies them.

    Raises
    ------
    MachineFileError
        Unreadable TOML, an element without its keys, a negative length or diameter,
        a bearing on a node that does not exist.
    """
    path = Path(path)
    data = read_toml(path, "ROSS rotor file")
    shaft, disks, bearings = [], [], []
    for key, tab in data.items():
        if not isinstance(tab, dict) or key == "parameters":
            continue
        kind, _, tag = key.partition("_")
        where = f"[{key}]"
        if kind == "ShaftElement":
            mat = tab.get("material")
            if not isinstance(mat, dict):
                raise MachineFileError(f"{where}: missing material table ({path})")
            E = _num(mat, "E", where + ".material", path, gt=0)
            if "G_s" in mat:
                G_s = _num(mat, "G_s", where + ".material", path, gt=0)
            else:
                nu = _num(mat, "Poisson", where + ".material", path, gt=-1, lt=0.5)
                G_s = E / (2 * (1 + nu))
            material = Material(
                str(mat.get("name", "material")), E, G_s, _num(mat, "rho", where + ".material", path, gt=0)
            )
            vals = {k: _num(tab, k, where, path, gt=0 if k == "L" else None, le=MAX_LENGTH, unit=" m")
                    for k in ("L", "idl", "odl")}
            vals["idr"] = _num(tab, "idr", where, path, vals["idl"], le=MAX_LENGTH, unit=" m")
            vals["odr"] = _num(tab, "odr", where, path, vals["odl"], le=MAX_LENGTH, unit=" m")
            for side in ("l", "r"):
                if not 0 <= vals["id" + side] < vals["od" + side]:
                    raise MachineFileError(
                        f"{where}: id{side}={vals['id' + side]} m must be >= 0 and < od{side}="
                        f"{vals['od' + side]} m ({path})"
                    )
            if _num(tab, "axial_force", where, path, 0.0) or _num(tab, "torque", where, path, 0.0):
                raise MachineFileError(f"{where}: axial_force and torque are not supported ({path})")
            shaft.append(
                ShaftSegment(
                    n=_node(tab, where, path),
                    material=material,
                    shear=bool(tab.get("shear_effects", True)),
                    rotary_inertia=bool(tab.get("rotary_inertia", True)),
                    gyroscopic=bool(tab.get("gyroscopic", True)),
                    tag=str(tab.get("tag", tag)),
                    **vals,
                )
            )
            method = tab.get("shear_method_calc", "cowper")
            if method != "cowper":
                raise MachineFileError(
                    f"{where}: shear_method_calc={_short(method)}; only 'cowper' is supported ({path})"
                )
        elif kind == "DiskElement":
            disks.append(
                Disk(
                    _node(tab, where, path),
                    _num(tab, "m", where, path, ge=0),
                    _num(tab, "Id", where, path, ge=0),
                    _num(tab, "Ip", where, path, ge=0),
                    str(tab.get("tag", tag)),
                )
            )
        elif kind == "PointMass":
            mx = _num(tab, "mx", where, path, 0.0, ge=0)
            my = _num(tab, "my", where, path, mx, ge=0)
            if mx != my:
                raise MachineFileError(f"{where}: anisotropic point mass mx != my is not supported ({path})")
            disks.append(Disk(_node(tab, where, path), mx, 0.0, 0.0, str(tab.get("tag", tag))))
        elif kind in ("BearingElement", "SealElement"):
            n = _node(tab, where, path)
            if tab.get("n_link") not in (None, "None"):
                raise MachineFileError(f"{where}: n_link (support elements) is not supported ({path})")
            coeffs = {}
            length = None
            for c in COEFFS + MASS_COEFFS:
                arr = _series(tab, c, where, path, [0.0])
                coeffs[c] = arr
                if len(arr) > 1:
                    length = len(arr) if length is None else length
                    if len(arr) != length:
                        raise MachineFileError(f"{where}: {c} has {len(arr)} values, expected {length} ({path})")
            freq = _series(tab, "frequency", where, path, [0.0])
            if np.any(np.diff(freq) <= 0):
                raise MachineFileError(f"{where}: frequency must strictly increase ({path})")
            nfreq = len(freq) if "frequency" in tab else (length or 1)
            if length is not None and len(freq) != length:
                raise MachineFileError(
                    f"{where}: frequency has {len(freq)} values but coefficients have {length} ({path})"
                )
            if "frequency" not in tab:
                freq = np.zeros(1)
            for c in coeffs:
                coeffs[c] = np.broadcast_to(coeffs[c], (nfreq,)).copy() if len(coeffs[c]) == 1 else coeffs[c]
            bearings.append(
                Bearing(
                    tag=str(tab.get("tag", tag)),
                    node=n,
                    speeds=tuple(freq[:nfreq]),
                    coeffs=coeffs,
                    kind="seal" if kind == "SealElement" else "bearing",
                )
            )
        else:
            raise MachineFileError(f"{where}: element type {kind!r} is not supported ({path})")
    if not shaft:
        raise MachineFileError(f"{path}: no ShaftElement found; is this a ROSS rotor file?")
    shaft.sort(key=lambda s: s.n)
    n_max = max(s.n for s in shaft) + 1
    z = np.zeros(n_max + 1)
    lengths = {}
    for s in shaft:
        if s.n in lengths and abs(lengths[s.n] - s.L) > 1e-12:
            raise MachineFileError(f"{path}: layered elements at n={s.n} have different lengths")
        lengths[s.n] = s.L
    for i in range(n_max):
        if i not in lengths:
            raise MachineFileError(f"{path}: no shaft element starts at node {i}")
        z[i + 1] = z[i] + lengths[i]
    for d in disks:
        if not 0 <= d.node <= n_max:
            raise MachineFileError(f"disk {d.tag!r}: node {d.node} does not exist (0..{n_max}) ({path})")
    for b in bearings:
        if not 0 <= b.node <= n_max:
            raise MachineFileError(f"{b.kind} {b.tag!r}: node {b.node} does not exist (0..{n_max}) ({path})")
    return Rotor(
        name=name or path.name.removesuffix(".toml").removesuffix(".ross"),
        nodes_z=tuple(z),
        shaft=tuple(shaft),
        disks=tuple(disks),
        bearings=tuple(bearings),
        hotspots=tuple(hotspots),
        probes=tuple(probes),
        rated_speed=rated_speed,
        source=str(path),
    )
