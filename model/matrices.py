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
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .errors import MachineFileError
from .system import HotSpotDofs, ProbeDofs, RotorSystem, SpeedTable


def load_matrices(path) -> RotorSystem:
    """Read an ``.npz`` matrix export into a :class:`~model.system.RotorSystem`.

    Raises
    ------
    MachineFileError
        Missing keys, wrong shapes, non-finite entries, hot-spot nodes out of range.
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        keys = set(data.files)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise MachineFileError(f"cannot read matrix file {path}: {err}") from err

    def get(key, shape=None):
        if key not in keys:
            raise MachineFileError(f"{path}: missing array {key!r} (have: {', '.join(sorted(keys))})")
        a = data[key]
        if shape is not None and a.shape != shape:
            raise MachineFileError(f"{path}: {key} has shape {a.shape}, expected {shape}")
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            raise MachineFileError(f"{path}: {key} has non-finite entries")
        return a

    M = get("M")
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise MachineFileError(f"{path}: M has shape {M.shape}, expected square (n, n)")
    n = M.shape[0]
    G, K_R = get("G", (n, n)), get("K_R", (n, n))
    speeds = np.atleast_1d(get("speeds_rad_s")).astype(float)
    Ks = np.array([get(f"K_{i}", (n, n)) for i in range(len(speeds))])
    Ds = np.array([get(f"D_{i}", (n, n)) for i in range(len(speeds))])
    dK = Ks - K_R[None]
    active = np.flatnonzero(np.any(dK != 0, axis=(0, 1)) | np.any(dK != 0, axis=(0, 2)) | np.any(Ds != 0, axis=(0, 1)) | np.any(Ds != 0, axis=(0, 2)))
    ix = np.ix_(np.arange(len(speeds)), active, active)
    table = SpeedTable("exported K, D", active, speeds, dK[ix], Ds[ix])
    names = [str(s) for s in np.atleast_1d(get("hotspot_names"))] if "hotspot_names" in keys else []
    nodes = np.atleast_1d(get("hotspot_nodes")).astype(int) if names else []
    if len(nodes) != len(names):
        raise MachineFileError(f"{path}: {len(names)} hotspot_names but {len(nodes)} hotspot_nodes")
    nodes_z = get("nodes_z_m").astype(float) if "nodes_z_m" in keys else None
    hot = []
    for nm, nd in zip(names, nodes):
        if not 0 <= 4 * nd + 1 < n:
            raise MachineFileError(f"{path}: hot spot {nm!r} node {nd} is outside the {n} DOFs")
        T = get(f"T_{nm}", (n, 2)).astype(float)
        S = np.zeros((2, n))
        S[0, 4 * nd], S[1, 4 * nd + 1] = 1.0, 1.0
        um = get(f"um_per_K_{nm}", (2,)).astype(float) if f"um_per_K_{nm}" in keys else np.full(2, np.nan)
        z = float(nodes_z[nd]) if nodes_z is not None and nd < len(nodes_z) else float("nan")
        hot.append(HotSpotDofs(nm, int(nd), T, S, um, z=z))
    probes = []
    if "probe_names" in keys:
        pn = [str(s) for s in np.atleast_1d(get("probe_names"))]
        pv = get("probe_vectors", (len(pn), n)).astype(float)
        probes = [ProbeDofs(nm, v, float("nan"), float("nan"), "absolute") for nm, v in zip(pn, pv)]
    name = str(get("name")) if "name" in keys else path.name.removesuffix(".npz").removesuffix(".matrices")
    nnodes = len(nodes_z) if nodes_z is not None else n // 4
    labels = tuple(f"n{i}.{d}" for i in range(nnodes) for d in ("x", "y", "alpha", "beta"))
    labels = labels + tuple(f"dof{i}" for i in range(len(labels), n))
    return RotorSystem(
        name=name,
        M=sp.csr_matrix(M),
        G=sp.csr_matrix(G),
        K_R=sp.csr_matrix(K_R),
        K0=sp.csr_matrix(K_R),
        C0=sp.csr_matrix((n, n)),
        tables=(table,),
        hotspots=tuple(hot),
        probes=tuple(probes),
        dof_labels=labels[:n],
        rotor_dofs=4 * nnodes if 4 * nnodes <= n else n,
        nodes_z=nodes_z,
        bearing_nodes=tuple(int(b) for b in np.atleast_1d(get("bearing_nodes"))) if "bearing_nodes" in keys else (),
        rated_speed=float(get("rated_speed_rad_s")) if "rated_speed_rad_s" in keys else None,
        source=str(path),
    )
