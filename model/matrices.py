"""Machines given as matrices exported from another FE program (``.npz``).

Keys (SI units, lateral DOFs ordered and signed as in THEORY.md section 2):

=====================  ============================================================
``M``, ``G``, ``K_R``  (n, n) mass, gyroscopic (multiplies W), rotor-alone stiffness
``speeds_rad_s``       (ns,) speeds of the per-speed tables
``K_<i>``, ``D_<i>``   (n, n) full stiffness and bearing damping (without W G) at
                       ``speeds_rad_s[i]``, i = 0 .. ns-1
``hotspot_names``      (m,) names; for each: ``T_<name>`` (n, 2)
``hotspot_nodes``      (m,) node of each hot spot (its x, y DOFs are 4 node, 4 node + 1)
optional               ``nodes_z_m`` (nn,), ``bearing_nodes``, ``um_per_K_<name>`` (2,),
                       ``probe_names`` (np,) with ``probe_vectors`` (np, n),
                       ``name``, ``rated_speed_rad_s``
=====================  ============================================================

K and D are interpolated over speed like bearing tables (PCHIP, held outside).
Limits: plain (non-object) arrays only, loaded without pickle; at most ``4 MAX_NODES``
DOFs and :data:`MAX_NPZ_BYTES` of arrays in all; every array finite.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .errors import MachineFileError
from .system import MAX_NODES, HotSpotDofs, ProbeDofs, RotorSystem, SpeedTable

MAX_NPZ_BYTES = 2**30
"""Largest total size of the arrays in a matrix file (bytes, uncompressed)."""

_ZIP_ERRORS = (OSError, EOFError, ValueError, zipfile.BadZipFile, NotImplementedError, RuntimeError, zlib.error)


def _headers(path: Path) -> dict:
    """{key: (shape, dtype)} of every array of an ``.npz``, read without loading it."""
    out = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
            out[info.filename[:-4]] = (shape, dtype)
    return out


def _open(path: Path):
    """The arrays' headers and the lazily loading ``NpzFile``; MachineFileError otherwise."""
    if not path.is_file():
        raise MachineFileError(f"matrix file {path} {'does not exist' if not path.exists() else 'is not a regular file'}")
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            magic = f.read(6)
        if size == 0:
            raise MachineFileError(f"matrix file {path} is empty")
        if magic == b"\x93NUMPY":
            raise MachineFileError(f"{path} is a single .npy array, not an .npz archive of named arrays (numpy.savez)")
        if not zipfile.is_zipfile(path):
            raise MachineFileError(f"{path} is not an .npz archive (numpy.savez) of named arrays")
        heads = _headers(path)
    except _ZIP_ERRORS as err:
        raise MachineFileError(f"cannot read matrix file {path}: {err}") from err
    total = 0
    for key, (shape, dtype) in heads.items():
        if dtype.hasobject:
            raise MachineFileError(
                f"{path}: array {key!r} holds Python objects; save plain numeric or string arrays "
                "(matrix files are read without pickle)"
            )
        total += int(np.prod(shape, dtype=float)) * dtype.itemsize
    if total > MAX_NPZ_BYTES:
        raise MachineFileError(f"{path}: its arrays hold {total / 2**20:.0f} MiB, more than {MAX_NPZ_BYTES // 2**20} MiB")
    try:
        return heads, np.load(path, allow_pickle=False)
    except _ZIP_ERRORS as err:
        raise MachineFileError(f"cannot read matrix file {path}: {err}") from err


def load_matrices(path) -> RotorSystem:
    """Read an ``.npz`` matrix export into a :class:`~model.system.RotorSystem`.

    Raises
    ------
    MachineFileError
        Not an ``.npz`` archive (empty, a renamed ``.npy``, corrupt), object arrays,
        missing keys, wrong shapes or types, non-finite entries, speeds not strictly
        increasing, hot-spot nodes out of range, more than ``4 MAX_NODES`` DOFs.
    """
    path = Path(path)
    heads, data = _open(path)
    keys = set(heads)

    def get(key, shape=None, kind="number"):
        if key not in keys:
            raise MachineFileError(f"{path}: missing array {key!r} (have: {', '.join(sorted(keys))})")
        dtype = heads[key][1]
        if kind == "number" and dtype.kind not in "iuf":
            raise MachineFileError(f"{path}: {key} has dtype {dtype}, expected real numbers")
        if kind == "integer" and dtype.kind not in "iu":
            raise MachineFileError(f"{path}: {key} has dtype {dtype}, expected integers")
        if kind == "text" and dtype.kind not in "US":
            raise MachineFileError(f"{path}: {key} has dtype {dtype}, expected strings")
        if shape is not None and heads[key][0] != shape:
            raise MachineFileError(f"{path}: {key} has shape {heads[key][0]}, expected {shape}")
        try:
            a = data[key]
        except _ZIP_ERRORS as err:
            raise MachineFileError(f"cannot read array {key!r} of {path}: {err}") from err
        if kind == "number":
            a = a.astype(float)
            if not np.all(np.isfinite(a)):
                raise MachineFileError(f"{path}: {key} has non-finite entries")
        return a

    def names(key):
        out = [str(s) for s in np.atleast_1d(get(key, kind="text")).ravel()]
        if len(set(out)) != len(out) or not all(out):
            raise MachineFileError(f"{path}: {key} must be distinct non-empty names, got {out[:8]}")
        return out

    shape = heads.get("M", ((),))[0]
    if "M" in keys and (len(shape) != 2 or shape[0] != shape[1] or not 1 <= shape[0] <= 4 * MAX_NODES):
        raise MachineFileError(f"{path}: M has shape {shape}, expected square (n, n) with 1 <= n <= {4 * MAX_NODES}")
    M = get("M")
    n = M.shape[0]
    G, K_R = get("G", (n, n)), get("K_R", (n, n))
    speeds = np.atleast_1d(get("speeds_rad_s")).ravel()
    if not 1 <= len(speeds) <= 1000 or np.any(np.diff(speeds) <= 0) or np.any(speeds < 0):
        raise MachineFileError(
            f"{path}: speeds_rad_s must hold 1 to 1000 speeds >= 0 rad/s, strictly increasing; got {speeds[:8]}"
        )
    Ks = np.array([get(f"K_{i}", (n, n)) for i in range(len(speeds))])
    Ds = np.array([get(f"D_{i}", (n, n)) for i in range(len(speeds))])
    dK = Ks - K_R[None]
    active = np.flatnonzero(np.any(dK != 0, axis=(0, 1)) | np.any(dK != 0, axis=(0, 2)) | np.any(Ds != 0, axis=(0, 1)) | np.any(Ds != 0, axis=(0, 2)))
    ix = np.ix_(np.arange(len(speeds)), active, active)
    tables = (SpeedTable("exported K, D", active, speeds, dK[ix], Ds[ix]),) if len(active) else ()
    hs_names = names("hotspot_names") if "hotspot_names" in keys else []
    nodes = np.atleast_1d(get("hotspot_nodes", kind="integer")).ravel() if hs_names else []
    if len(nodes) != len(hs_names):
        raise MachineFileError(f"{path}: {len(hs_names)} hotspot_names but {len(nodes)} hotspot_nodes")
    nodes_z = np.atleast_1d(get("nodes_z_m")).ravel() if "nodes_z_m" in keys else None
    if nodes_z is not None and 4 * len(nodes_z) > n:
        raise MachineFileError(f"{path}: nodes_z_m has {len(nodes_z)} nodes, more than the {n} DOFs hold (4 per node)")
    hot = []
    for nm, nd in zip(hs_names, nodes):
        if not 0 <= 4 * nd + 1 < n:
            raise MachineFileError(f"{path}: hot spot {nm!r} node {nd} is outside the {n} DOFs")
        T = get(f"T_{nm}", (n, 2))
        S = np.zeros((2, n))
        S[0, 4 * nd], S[1, 4 * nd + 1] = 1.0, 1.0
        um = get(f"um_per_K_{nm}", (2,)) if f"um_per_K_{nm}" in keys else np.full(2, np.nan)
        z = float(nodes_z[nd]) if nodes_z is not None and nd < len(nodes_z) else float("nan")
        hot.append(HotSpotDofs(nm, int(nd), T, S, um, z=z))
    probes = []
    if "probe_names" in keys:
        pn = names("probe_names")
        pv = get("probe_vectors", (len(pn), n))
        probes = [ProbeDofs(nm, v, float("nan"), float("nan"), "absolute") for nm, v in zip(pn, pv)]
    name = str(get("name", kind="text")) if "name" in keys else path.name.removesuffix(".npz").removesuffix(".matrices")
    nnodes = len(nodes_z) if nodes_z is not None else n // 4
    bearing_nodes = tuple(int(b) for b in np.atleast_1d(get("bearing_nodes", kind="integer")).ravel()) if "bearing_nodes" in keys else ()
    if any(not 0 <= b < nnodes for b in bearing_nodes):
        raise MachineFileError(f"{path}: bearing_nodes {list(bearing_nodes)[:8]} must lie in 0..{nnodes - 1}")
    rated = None
    if "rated_speed_rad_s" in keys:
        r = np.atleast_1d(get("rated_speed_rad_s")).ravel()
        if len(r) != 1 or not r[0] > 0:
            raise MachineFileError(f"{path}: rated_speed_rad_s must be one speed > 0 rad/s, got {r[:4]}")
        rated = float(r[0])
    labels = tuple(f"n{i}.{d}" for i in range(nnodes) for d in ("x", "y", "alpha", "beta"))
    labels = labels + tuple(f"dof{i}" for i in range(len(labels), n))
    return RotorSystem(
        name=name,
        M=sp.csr_matrix(M),
        G=sp.csr_matrix(G),
        K_R=sp.csr_matrix(K_R),
        K0=sp.csr_matrix(K_R),
        C0=sp.csr_matrix((n, n)),
        tables=tables,
        hotspots=tuple(hot),
        probes=tuple(probes),
        dof_labels=labels[:n],
        rotor_dofs=4 * nnodes if 4 * nnodes <= n else n,
        nodes_z=nodes_z,
        bearing_nodes=bearing_nodes,
        rated_speed=rated,
        source=str(path),
    )
