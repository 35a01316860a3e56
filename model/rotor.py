"""Finite-element description of a rotor-bearing machine, and its assembly.

The description (:class:`Rotor`) is plain data: nodes, shaft elements, disks, point
masses, bearings and seals (8 coefficients tabulated over speed, optional mass
coefficients), pedestals, hot-spot seats and probes. :func:`assemble` turns it into a
:class:`~model.system.RotorSystem` with sparse M, G, K_R, the pedestal DOFs, the hot
spots' thermal shape matrices T (THEORY.md section 3) and the probe vectors.

DOFs: 4 per shaft node (x, y, alpha = -dy/dz, beta = +dx/dz), then 2 per pedestal
(x, y), in the order the bearings are listed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .elements import curvature_load, disk_matrices, shaft_elements
from .errors import MachineFileError
from .system import HotSpotDofs, ProbeDofs, RotorSystem, SpeedTable

COEFFS = ("kxx", "kxy", "kyx", "kyy", "cxx", "cxy", "cyx", "cyy")
MASS_COEFFS = ("mxx", "mxy", "myx", "myy")


@dataclass(frozen=True)
class Material:
    """Isotropic material: E, G_s in Pa, rho in kg/m^3, alpha_th in 1/K."""

    name: str
    E: float
    G_s: float
    rho: float
    alpha_th: float = 12e-6


@dataclass(frozen=True)
class ShaftSegment:
    """One Timoshenko element from node ``n`` to ``n + 1`` (diameters in m).

    Several segments on the same ``n`` are layers of one section (summed), as ROSS does.
    """

    n: int
    L: float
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
class Disk:
    """Rigid disk: mass kg, diametral and polar inertia kg m^2. Point masses: Id = Ip = 0."""

    node: int
    m: float
    Id: float = 0.0
    Ip: float = 0.0
    tag: str = ""


@dataclass(frozen=True)
class Pedestal:
    """Pedestal between a bearing and ground, per direction: kg, N/m, N s/m."""

    mx: float
    my: float
    kx: float
    ky: float
    cx: float = 0.0
    cy: float = 0.0


@dataclass(frozen=True)
class Bearing:
    """Bearing or seal at a shaft node: 8 coefficients (arrays over ``speeds`` rad/s).

    ``coeffs`` maps kxx..cyy (and optionally mxx..myy) to arrays of the table length.
    Force on the shaft: -(K x + C x' + M x'') with K = [[kxx, kxy], [kyx, kyy]].
    """

    tag: str
    node: int
    speeds: tuple
    coeffs: dict
    pedestal: Pedestal | None = None
    kind: str = "bearing"  # or "seal"


@dataclass(frozen=True)
class HotSpotSeat:
    """A hot-spot seat [z0, z1] (m) with its node at the middle.

    ``reference``: "bearings" (deflection from the line through the nearest bearing on
    each side outside the seat) or "seat" (from the chord through the seat ends).
    ``motion``: "absolute" or "relative" (shaft minus the housing of bearing ``housing``).
    """

    name: str
    z0: float
    z1: float
    diameter: float
    alpha_th: float
    node: int | None = None
    reference: str = "bearings"
    motion: str = "absolute"
    housing: str | None = None


@dataclass(frozen=True)
class Probe:
    """A displacement probe at axial position z (m), direction angle from +x toward +y."""

    name: str
    z: float
    angle_deg: float
    kind: str = "relative"  # "relative" (shaft minus pedestal) or "absolute"
    bearing: str | None = None  # whose pedestal a relative or pedestal probe refers to
    target: str = "shaft"  # "shaft" or "pedestal"


@dataclass(frozen=True)
class Rotor:
    """Complete FE description of a machine (all SI)."""

    name: str
    nodes_z: tuple
    shaft: tuple
    disks: tuple = ()
    bearings: tuple = ()
    hotspots: tuple = ()
    probes: tuple = ()
    rated_speed: float | None = None  # rad/s
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes_z)


def _scatter(blocks, nodes, n_dof, width=8):
    """Sum element blocks (ne, width, width) into a sparse (n_dof, n_dof) matrix."""
    idx = 4 * np.asarray(nodes)[:, None] + np.arange(width)[None, :]
    rows = np.repeat(idx, width, axis=1).ravel()
    cols = np.tile(idx, (1, width)).ravel()
    return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(n_dof, n_dof))


def _err(rotor, msg):
    return MachineFileError(f"{msg} ({rotor.source or rotor.name})")


def _shaft_matrices(rotor: Rotor, n_dof: int):
    seg = rotor.shaft
    arr = {k: np.array([getattr(s, k) for s in seg], float) for k in ("L", "idl", "odl", "idr", "odr")}
    E = np.array([s.material.E for s in seg])
    Gs = np.array([s.material.G_s for s in seg])
    rho = np.array([s.material.rho for s in seg])
    K = np.zeros((len(seg), 8, 8))
    M = np.zeros_like(K)
    G = np.zeros_like(K)
    flags = {(s.shear, s.rotary_inertia, s.gyroscopic) for s in seg}
    for fl in flags:
        sel = np.array([(s.shear, s.rotary_inertia, s.gyroscopic) == fl for s in seg])
        k, m, g = shaft_elements(
            arr["L"][sel], arr["idl"][sel], arr["odl"][sel], arr["idr"][sel], arr["odr"][sel],
            E[sel], Gs[sel], rho[sel], shear=fl[0], rotary_inertia=fl[1], gyroscopic=fl[2],
        )
        K[sel], M[sel], G[sel] = k, m, g
    nodes = np.array([s.n for s in seg])
    return _scatter(K, nodes, n_dof), _scatter(M, nodes, n_dof), _scatter(G, nodes, n_dof)


def _node_at(rotor: Rotor, z: float, what: str, tol: float = 1e-6) -> int:
    zn = np.asarray(rotor.nodes_z)
    i = int(np.argmin(np.abs(zn - z)))
    if abs(zn[i] - z) > tol * max(1.0, abs(zn[-1] - zn[0])):
        raise _err(rotor, f"{what}: z={z:.6g} m is not at a node (nearest node {i} at z={zn[i]:.6g} m)")
    return i


def thermal_shape(rotor: Rotor, K_R: sp.csr_matrix, seat: HotSpotSeat):
    """Thermal shape of a hot-spot seat: (T (n_rotor, 2), um_per_K (2,), node).

    A temperature difference dT across the seat bends it with curvature
    kappa = alpha_th dT / D. Its exact equivalent nodal load on each element in the
    seat is f = int (dP/dz)^T E I kappa dz, i.e. end moments +-E I kappa; the shape
    solves K_R x = f with zero deflection on the reference line (THEORY.md section 3)
    and T's columns are that shape scaled to unit deflection at the hot-spot node.
    """
    zn = np.asarray(rotor.nodes_z, float)
    n_rot = 4 * len(zn)
    i0 = _node_at(rotor, seat.z0, f"hot spot {seat.name!r} z0")
    i1 = _node_at(rotor, seat.z1, f"hot spot {seat.name!r} z1")
    if i1 <= i0:
        raise _err(rotor, f"hot spot {seat.name!r}: z1={seat.z1} m must be > z0={seat.z0} m")
    node = seat.node
    if node is None:
        node = int(np.argmin(np.abs(zn - 0.5 * (seat.z0 + seat.z1))))
    if not i0 < node < i1:
        raise _err(rotor, f"hot spot {seat.name!r}: node {node} must lie strictly inside the seat")
    if seat.reference == "seat":
        ref = (i0, i1)
    else:
        b_nodes = sorted({b.node for b in rotor.bearings if b.kind == "bearing"})
        left = [b for b in b_nodes if b < i0]
        right = [b for b in b_nodes if b > i1]
        if left and right:
            ref = (left[-1], right[0])
        elif len(left) + len(right) >= 2:
            outside = sorted(left + right, key=lambda b: abs(zn[b] - zn[node]))
            ref = tuple(sorted(outside[:2]))
        else:
            raise _err(
                rotor,
                f"hot spot {seat.name!r}: fewer than two bearings lie outside the seat "
                f"[{seat.z0}, {seat.z1}] m; set reference = \"seat\" to measure its "
                "deflection from the chord through the seat ends",
            )
    # exact equivalent nodal load of the curvature kappa = alpha_th / D per kelvin
    f = np.zeros((n_rot, 2))
    kappa = seat.alpha_th / seat.diameter
    for s in rotor.shaft:
        if i0 <= s.n < i1:
            fe = curvature_load(s.L, s.idl, s.odl, s.idr, s.odr, s.material.E, s.material.G_s)[0]
            f[4 * s.n : 4 * s.n + 8] += kappa * fe
    fixed = [4 * ref[0], 4 * ref[0] + 1, 4 * ref[1], 4 * ref[1] + 1]
    free = np.setdiff1d(np.arange(n_rot), fixed)
    Kff = K_R[free][:, free].tocsc()
    x = np.zeros((n_rot, 2))
    x[free] = splu(Kff).solve(f[free])
    d = np.array([x[4 * node, 0], x[4 * node + 1, 1]])
    if np.any(np.abs(d) < 1e-300):
        raise _err(rotor, f"hot spot {seat.name!r}: zero thermal deflection at its node")
    T = x / d[None, :]
    return T, np.abs(d) * 1e6, node


def _hermite_row(rotor: Rotor, z: float):
    """Interpolation row (n_rot,) for x at z and (n_rot,) for y (cubic Hermite in each span)."""
    zn = np.asarray(rotor.nodes_z, float)
    n_rot = 4 * len(zn)
    if not zn[0] - 1e-9 <= z <= zn[-1] + 1e-9:
        raise _err(rotor, f"position z={z:.6g} m lies outside the shaft [{zn[0]:.6g}, {zn[-1]:.6g}] m")
    e = int(np.clip(np.searchsorted(zn, z) - 1, 0, len(zn) - 2))
    L = zn[e + 1] - zn[e]
    t = (z - zn[e]) / L
    h = np.array([1 - 3 * t**2 + 2 * t**3, L * (t - 2 * t**2 + t**3), 3 * t**2 - 2 * t**3, L * (-(t**2) + t**3)])
    rx, ry = np.zeros(n_rot), np.zeros(n_rot)
    a, b = 4 * e, 4 * (e + 1)
    rx[[a, a + 3, b, b + 3]] = h  # x with beta = dx/dz
    ry[[a + 1, a + 2, b + 1, b + 2]] = h * np.array([1, -1, 1, -1])  # y with alpha = -dy/dz
    return rx, ry


def assemble(rotor: Rotor) -> RotorSystem:
    """Assemble the sparse system matrices of ``rotor``.

    Returns
    -------
    RotorSystem
        M, G, K_R from shaft elements and disks; K0, C0 with pedestal springs and
        dampers; one SpeedTable per bearing or seal; hot spots with T and S; probes.
    """
    nn = rotor.n_nodes
    n_rot = 4 * nn
    peds = [b for b in rotor.bearings if b.pedestal is not None]
    n = n_rot + 2 * len(peds)
    ped_dof = {b.tag: n_rot + 2 * i for i, b in enumerate(peds)}
    tags = [b.tag for b in rotor.bearings]
    dup = sorted({t for t in tags if tags.count(t) > 1})
    if dup:
        raise _err(rotor, f"bearing/seal tags must be unique; repeated: {dup}")
    for b in peds:
        p = b.pedestal
        for key in ("mx", "my", "kx", "ky", "cx", "cy"):
            if not (np.isfinite(getattr(p, key)) and getattr(p, key) >= 0):
                raise _err(rotor, f"pedestal of {b.tag!r}: {key}={getattr(p, key)} must be >= 0")
    K_R, M, G = _shaft_matrices(rotor, n)
    if rotor.disks:
        blocks_m, blocks_g = zip(*(disk_matrices(d.m, d.Id, d.Ip) for d in rotor.disks))
        nodes = np.array([d.node for d in rotor.disks])
        M = M + _scatter(np.array(blocks_m), nodes, n, 4)
        G = G + _scatter(np.array(blocks_g), nodes, n, 4)
    K0 = K_R.copy().tolil()
    C0 = sp.lil_matrix((n, n))
    M = M.tolil()
    tables = []
    labels = [f"n{i}.{d}" for i in range(nn) for d in ("x", "y", "alpha", "beta")]
    for b in peds:
        p, j = b.pedestal, ped_dof[b.tag]
        labels += [f"ped:{b.tag}.x", f"ped:{b.tag}.y"]
        M[j, j] += p.mx
        M[j + 1, j + 1] += p.my
        K0[j, j] += p.kx
        K0[j + 1, j + 1] += p.ky
        C0[j, j] += p.cx
        C0[j + 1, j + 1] += p.cy
    for b in rotor.bearings:
        if not 0 <= b.node < nn:
            raise _err(rotor, f"{b.kind} {b.tag!r}: node {b.node} does not exist (nodes 0..{nn - 1})")
        ns = len(b.speeds)
        blk = {k: np.asarray(b.coeffs.get(k, np.zeros(ns)), float) for k in COEFFS + MASS_COEFFS}
        Kb = np.stack([[blk["kxx"], blk["kxy"]], [blk["kyx"], blk["kyy"]]]).transpose(2, 0, 1)
        Cb = np.stack([[blk["cxx"], blk["cxy"]], [blk["cyx"], blk["cyy"]]]).transpose(2, 0, 1)
        Mb = np.stack([[blk["mxx"], blk["mxy"]], [blk["myx"], blk["myy"]]]).transpose(2, 0, 1)
        has_m = bool(np.any(Mb))
        shaft = [4 * b.node, 4 * b.node + 1]
        if b.pedestal is not None:
            j = ped_dof[b.tag]
            dofs = shaft + [j, j + 1]

            def link(B):
                return np.block([[B, -B], [-B, B]])

            Kb = np.array([link(k) for k in Kb])
            Cb = np.array([link(c) for c in Cb])
            Mb = np.array([link(m) for m in Mb])
        else:
            dofs = shaft
        tables.append(SpeedTable(b.tag, dofs, b.speeds, Kb, Cb, Mb if has_m else None))
    hot = []
    for seat in rotor.hotspots:
        T, um, node = thermal_shape(rotor, K_R[:n_rot, :n_rot], seat)
        Tn = np.zeros((n, 2))
        Tn[:n_rot] = T
        S = np.zeros((2, n))
        S[0, 4 * node], S[1, 4 * node + 1] = 1.0, 1.0
        if seat.motion == "relative":
            if seat.housing not in ped_dof:
                raise _err(
                    rotor,
                    f"hot spot {seat.name!r}: motion = \"relative\" needs housing = the tag of a bearing "
                    f"with a pedestal (got {seat.housing!r}; with pedestals: {sorted(ped_dof) or 'none'})",
                )
            j = ped_dof[seat.housing]
            S[0, j], S[1, j + 1] = -1.0, -1.0
        hot.append(HotSpotDofs(seat.name, node, Tn, S, um, z=float(rotor.nodes_z[node]), motion=seat.motion))
    probes = []
    for pr in rotor.probes:
        rx, ry = _hermite_row(rotor, pr.z)
        c = np.zeros(n)
        th = np.deg2rad(pr.angle_deg)
        ped = None
        if pr.kind == "relative" or pr.target == "pedestal":
            tag = pr.bearing
            if tag is None and rotor.bearings:  # the bearing nearest the probe
                tag = min(rotor.bearings, key=lambda b: abs(rotor.nodes_z[b.node] - pr.z)).tag
            if tag is not None and tag not in tags:
                raise _err(rotor, f"probe {pr.name!r}: bearing {tag!r} does not exist (bearings: {sorted(tags)})")
            ped = ped_dof.get(tag)  # None: a grounded bearing, shaft-relative = absolute
        if pr.target == "pedestal":
            if ped is None:
                raise _err(rotor, f"probe {pr.name!r}: pedestal probe needs a bearing with a pedestal")
            c[ped], c[ped + 1] = np.cos(th), np.sin(th)
        else:
            c[:n_rot] = np.cos(th) * rx + np.sin(th) * ry
            if pr.kind == "relative" and ped is not None:
                c[ped] -= np.cos(th)
                c[ped + 1] -= np.sin(th)
        probes.append(ProbeDofs(pr.name, c, float(pr.z), float(pr.angle_deg), pr.kind if pr.target == "shaft" else "pedestal"))
    return RotorSystem(
        name=rotor.name,
        M=M.tocsr(),
        G=G.tocsr(),
        K_R=K_R.tocsr(),
        K0=K0.tocsr(),
        C0=C0.tocsr(),
        tables=tuple(tables),
        hotspots=tuple(hot),
        probes=tuple(probes),
        dof_labels=tuple(labels),
        rotor_dofs=n_rot,
        nodes_z=np.asarray(rotor.nodes_z, float),
        bearing_nodes=tuple(b.node for b in rotor.bearings if b.kind == "bearing"),
        rated_speed=rotor.rated_speed,
        source=rotor.source,
    )
