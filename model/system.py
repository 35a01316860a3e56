"""The assembled linear rotor-bearing system and its fast banded solves.

A :class:`RotorSystem` is what every analysis works on, however the machine was given
(machine TOML, ROSS TOML, exported matrices):

    M(W) x'' + (D(W) + W G) x' + K(W) x - K_R x_T = f          (Eckert et al., Eq. 2)

Speed-independent parts are stored as sparse matrices; bearings, seals and exported
per-speed matrices are :class:`SpeedTable` blocks interpolated over the spin speed W
(rad/s): shape-preserving cubic (PCHIP) inside the table, linear for two points, held
constant outside the table (``SpeedTable.extrapolated`` tells when that happened).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import PchipInterpolator
from scipy.linalg import lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee

from .errors import ModelError, SolverError

MAX_NODES = 5000
"""Most shaft nodes a machine may have (4 DOFs each: 20,000 shaft DOFs, plus 2 per pedestal).

Machine files, ROSS files and matrix files beyond it are refused before anything is
allocated; the banded solvers would cope, but no lateral rotor model needs that many.
"""

MAX_LENGTH = 1000.0
"""Largest magnitude of a length, axial position or diameter in a machine or ROSS file (m)."""

MAX_DENSE_ORDER = 4000
"""Largest pencil the dense reference eigensolvers accept (states). QZ costs O(N^3): the
tg450 pencil (820 states) takes about 3 s, one of 4000 states minutes and gigabytes."""


def check_dense_order(order: int, system_name: str, fast: str) -> None:
    """ModelError when a dense eigenproblem of ``order`` states exceeds MAX_DENSE_ORDER.

    ``fast`` names the solver to use instead (in the message).
    """
    if order > MAX_DENSE_ORDER:
        raise ModelError(
            f"the dense reference solver would factor a {order}-state pencil for machine "
            f"{system_name!r}, more than the {MAX_DENSE_ORDER} it accepts (O(N^3) time, "
            f"{16 * order * order * 6 / 1e9:.1f} GB): use {fast}"
        )


def _readonly(a):
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def equilibrate(F, E, sweeps=10):
    """Row and column scalings (powers of two) that balance the pencil (F, E).

    Returns Dr, Dc with Dr F Dc and Dr E Dc of comparable row and column norms; the
    eigenvalues are unchanged and right eigenvectors map back as v = Dc v_s. QZ is
    backward stable for the scaled pencil, which matters here: bearing stiffness
    (1e9 N/m), masses (kg) and the thermal coupling K_R T span 20 decades.
    """
    A = np.abs(F) + np.abs(E)
    r = np.ones(len(A))
    c = np.ones(len(A))
    for _ in range(sweeps):
        rows = np.max(A * c[None, :], axis=1) * r
        r = r / np.where(rows > 0, rows, 1.0)
        cols = np.max(A * r[:, None], axis=0) * c
        c = c / np.where(cols > 0, cols, 1.0)
    r = 2.0 ** np.round(np.log2(r))
    c = 2.0 ** np.round(np.log2(c))
    return r, c


@dataclass(frozen=True, eq=False)
class SpeedTable:
    """Coefficient blocks tabulated over speed, scattered into global DOFs.

    ``K[s]``, ``C[s]``, ``M[s]`` are (nd, nd) blocks at ``speeds[s]`` (rad/s), acting on
    the global DOFs ``dofs`` (length nd). A bearing between shaft and ground has
    nd = 2; one between shaft and pedestal has nd = 4 with blocks [[B, -B], [-B, B]].
    """

    name: str
    dofs: np.ndarray
    speeds: np.ndarray
    K: np.ndarray
    C: np.ndarray
    M: np.ndarray | None = None

    def __post_init__(self):
        speeds = np.asarray(self.speeds, float)
        if speeds.ndim != 1 or len(speeds) == 0 or not np.all(np.isfinite(speeds)):
            raise ModelError(f"speed table {self.name!r}: speeds {speeds} must be a finite 1-D list")
        if np.any(np.diff(speeds) <= 0):
            raise ModelError(f"speed table {self.name!r}: speeds {speeds.tolist()} rad/s must strictly increase")
        for attr in ("K", "C", "M"):
            val = getattr(self, attr)
            if val is not None:
                val = np.asarray(val, float)
                if val.shape != (len(speeds), len(self.dofs), len(self.dofs)):
                    raise ModelError(f"speed table {self.name!r}: {attr} has shape {val.shape}, "
                                     f"expected {(len(speeds), len(self.dofs), len(self.dofs))}")
                object.__setattr__(self, attr, _readonly(val))
        object.__setattr__(self, "speeds", _readonly(speeds))
        object.__setattr__(self, "dofs", _readonly(np.asarray(self.dofs, int)))
        stack = np.stack([t for t in (self.K, self.C, self.M) if t is not None], axis=1)
        object.__setattr__(self, "_stack", stack)
        pchip = PchipInterpolator(speeds, stack, axis=0) if len(speeds) > 2 else None
        object.__setattr__(self, "_pchip", pchip)

    def _interp_all(self, speed):
        s, table = self.speeds, self._stack
        if len(s) == 1:
            return table[0]
        w = float(np.clip(speed, s[0], s[-1]))
        if len(s) == 2:
            t = (w - s[0]) / (s[1] - s[0])
            return (1 - t) * table[0] + t * table[1]
        i = np.searchsorted(s, w)
        if i < len(s) and s[i] == w:
            return table[i]
        return self._pchip(w)

    def extrapolated(self, speed: float) -> bool:
        """True if ``speed`` lies outside the tabulated range (values are held)."""
        return len(self.speeds) > 1 and not (self.speeds[0] <= speed <= self.speeds[-1])

    def at(self, speed: float):
        """(K, C, M) blocks at ``speed`` in rad/s (M is None when not tabulated)."""
        v = self._interp_all(speed)
        return v[0], v[1], (v[2] if self.M is not None else None)


@dataclass(frozen=True, eq=False)
class HotSpotDofs:
    """A hot spot as the thermal analysis sees it.

    ``T`` (n, 2): thermal shape per unit deflection at the hot-spot node, columns for a
    horizontal and a vertical gradient (THEORY.md section 3). ``S`` (2, n): picks the
    translation that drives the heat input (absolute, or shaft minus housing).
    ``um_per_K`` (2,): thermal deflection per kelvin, h and v.
    """

    name: str
    node: int
    T: np.ndarray
    S: np.ndarray
    um_per_K: np.ndarray
    z: float = float("nan")
    motion: str = "absolute"

    def __post_init__(self):
        object.__setattr__(self, "T", _readonly(self.T))
        object.__setattr__(self, "S", _readonly(self.S))
        object.__setattr__(self, "um_per_K", _readonly(self.um_per_K))


@dataclass(frozen=True, eq=False)
class ProbeDofs:
    """A displacement probe: signal = ``c`` @ x (m), ``c`` of length n."""

    name: str
    c: np.ndarray
    z: float
    angle_deg: float
    kind: str  # "relative" (shaft minus pedestal), "absolute" (shaft) or "pedestal"

    def __post_init__(self):
        object.__setattr__(self, "c", _readonly(self.c))


@dataclass(frozen=True, eq=False)
class RotorSystem:
    """Assembled lateral rotor-bearing model (SI units, W in rad/s).

    Attributes
    ----------
    M, G, K_R, K0, C0 : scipy.sparse matrices (n, n)
        Mass, gyroscopic (multiplies W), rotor-alone stiffness, and the
        speed-independent stiffness and damping of the whole system (K_R plus pedestals).
    tables : tuple of SpeedTable
        Speed-dependent blocks (bearings, seals, exported K and D).
    hotspots, probes : tuples
    dof_labels : tuple of str
        e.g. ``"n12.x"``, ``"ped:NDE.y"``.
    rotor_dofs : int
        Number of shaft DOFs (4 per node); pedestal DOFs follow.
    """

    name: str
    M: sp.csr_matrix
    G: sp.csr_matrix
    K_R: sp.csr_matrix
    K0: sp.csr_matrix
    C0: sp.csr_matrix
    tables: tuple = ()
    hotspots: tuple = ()
    probes: tuple = ()
    dof_labels: tuple = ()
    rotor_dofs: int = 0
    nodes_z: np.ndarray | None = None
    bearing_nodes: tuple = ()
    rated_speed: float | None = None
    source: str = ""
    _banded: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        bad = [nm for nm in ("M", "G", "K_R", "K0", "C0") if not np.all(np.isfinite(getattr(self, nm).data))]
        bad += [f"table {t.name!r}" for t in self.tables if not np.all(np.isfinite(t._stack))]
        if bad:
            raise ModelError(
                f"machine {self.name!r}: {', '.join(bad)} overflowed to non-finite values; are the "
                f"material constants, dimensions and coefficients in SI units? ({self.source or self.name})"
            )

    @property
    def n(self) -> int:
        return self.M.shape[0]

    def hotspot(self, name: str) -> HotSpotDofs:
        for h in self.hotspots:
            if h.name == name:
                return h
        raise ModelError(
            f"unknown hot spot {name!r} in machine {self.name!r}; known: "
            f"{', '.join(h.name for h in self.hotspots) or 'none'}"
        )

    def probe(self, name: str) -> ProbeDofs:
        for p in self.probes:
            if p.name == name:
                return p
        raise ModelError(
            f"unknown probe {name!r} in machine {self.name!r}; known: "
            f"{', '.join(p.name for p in self.probes) or 'none'}"
        )

    def matrices(self, speed: float):
        """(M, D, K) sparse at spin speed ``speed`` (rad/s); D excludes W G."""
        M = self.M.tocoo()
        rows_m, cols_m, vals_m = [M.row], [M.col], [M.data]
        K0, C0 = self.K0.tocoo(), self.C0.tocoo()
        rows_k, cols_k, vals_k = [K0.row], [K0.col], [K0.data]
        rows_c, cols_c, vals_c = [C0.row], [C0.col], [C0.data]
        for t in self.tables:
            Kb, Cb, Mb = t.at(speed)
            r = np.repeat(t.dofs, len(t.dofs))
            c = np.tile(t.dofs, len(t.dofs))
            rows_k.append(r), cols_k.append(c), vals_k.append(Kb.ravel())
            rows_c.append(r), cols_c.append(c), vals_c.append(Cb.ravel())
            if Mb is not None:
                rows_m.append(r), cols_m.append(c), vals_m.append(Mb.ravel())
        n = self.n

        def build(rows, cols, vals):
            return sp.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
            )

        return build(rows_m, cols_m, vals_m), build(rows_c, cols_c, vals_c), build(rows_k, cols_k, vals_k)

    def extrapolated_tables(self, speed: float) -> list[str]:
        """Names of speed tables that ``speed`` lies outside of."""
        return [t.name for t in self.tables if t.extrapolated(speed)]

    def dynamic_stiffness(self, speed: float):
        """A :class:`BandedDynamicStiffness` for A(lam) = lam^2 M + lam (D + W G) + K."""
        return BandedDynamicStiffness(self, speed)

    def _band_cache(self):
        """Band storage of the constant matrices and band positions of each table."""
        if "bands" not in self._banded:
            perm, bw = self.band_layout()
            inv = np.empty_like(perm)
            inv[perm] = np.arange(len(perm))
            kl = ku = bw
            n = self.n
            rows = 2 * kl + ku + 1

            def band(mat):
                coo = mat.tocoo()
                i, j = inv[coo.row], inv[coo.col]
                if coo.nnz and np.max(np.abs(i - j)) > bw:  # band_layout covers every stored entry
                    raise SolverError(f"{self.name}: a matrix entry lies outside the band layout")
                ab = np.zeros((rows, n), complex)
                np.add.at(ab, (kl + ku + i - j, j), coo.data)
                return ab

            pos = []
            for t in self.tables:
                r = inv[np.repeat(t.dofs, len(t.dofs))]
                c = inv[np.tile(t.dofs, len(t.dofs))]
                pos.append(np.ravel_multi_index((kl + ku + r - c, c), (rows, n)))
            rc = (
                np.concatenate([np.repeat(t.dofs, len(t.dofs)) for t in self.tables]) if self.tables else np.zeros(0, int),
                np.concatenate([np.tile(t.dofs, len(t.dofs)) for t in self.tables]) if self.tables else np.zeros(0, int),
            )
            self._banded["bands"] = {
                "perm": perm, "kl": kl, "ku": ku, "pos": pos, "table_rc": rc,
                "M": band(self.M), "C0": band(self.C0), "G": band(self.G), "K0": band(self.K0),
                "M_sp": self.M.tocsr(), "C0_sp": self.C0.tocsr(), "G_sp": self.G.tocsr(),
                "K0_sp": self.K0.tocsr(),
            }
        return self._banded["bands"]

    def sparsity_pattern(self) -> sp.csr_matrix:
        """Symmetric 0/1 pattern of every entry any system matrix stores or a table adds.

        Built from the stored positions, not the values: an entry that is stored but
        happens to be zero (equal neighbouring elements cancel exactly in K) still needs
        a place in the band, and a table block holds a zero at one speed and not at the
        next.
        """
        rows, cols = [], []
        for mat in (self.M, self.G, self.K0, self.C0, self.K_R):
            coo = mat.tocoo()
            rows.append(coo.row), cols.append(coo.col)
        for t in self.tables:
            rows.append(np.repeat(t.dofs, len(t.dofs))), cols.append(np.tile(t.dofs, len(t.dofs)))
        r = np.concatenate(rows + cols + [np.arange(self.n)])
        c = np.concatenate(cols + rows + [np.arange(self.n)])
        pattern = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(self.n, self.n))
        pattern.data[:] = 1.0
        return pattern

    def band_layout(self):
        """Cached (permutation, bandwidth) that makes every system matrix banded.

        ``perm[k]`` is the DOF stored at banded position k; every stored entry (i, j) of
        M, G, K0, C0, K_R and every table block satisfies |inv[i] - inv[j]| <= bandwidth
        (inv the inverse permutation). The narrowest of three orders on
        :meth:`sparsity_pattern`: natural; "attach" (shaft DOFs in node order, each other
        DOF, i.e. a pedestal's, right after the highest shaft DOF it couples to, so a
        pedestal widens the band by its own DOFs only: tg450 9 instead of 13); reverse
        Cuthill-McKee.
        """
        if "perm" not in self._banded:
            coo = self.sparsity_pattern().tocoo()
            n, nr = self.n, self.rotor_dofs or self.n
            key = np.arange(n, dtype=float)
            for i in range(nr, n):
                nb = coo.col[(coo.row == i) & (coo.col < nr)]
                if len(nb):
                    key[i] = nb.max() + 0.5
            cands = [np.arange(n), np.argsort(key, kind="stable"),
                     np.asarray(reverse_cuthill_mckee(self.sparsity_pattern(), symmetric_mode=True))]
            best = None
            for perm in cands:
                inv = np.empty_like(perm)
                inv[perm] = np.arange(n)
                bw = int(np.max(np.abs(inv[coo.row] - inv[coo.col]), initial=0))
                if best is None or bw < best[1]:
                    best = (perm, bw)
            self._banded["perm"] = best
        return self._banded["perm"]


class BandedDynamicStiffness:
    """A(lam) = lam^2 M + lam (D(W) + W G) + K(W) at fixed W, factorised per lam.

    Uses LAPACK's banded complex LU (zgbtrf / zgbtrs) on a bandwidth-reducing DOF
    permutation, so one factorisation of a 400-DOF rotor costs tens of microseconds.
    """

    def __init__(self, system: RotorSystem, speed: float):
        self.system = system
        self.speed = float(speed)
        lay = system._band_cache()
        self.perm, self.kl, self.ku, self._n = lay["perm"], lay["kl"], lay["ku"], system.n
        bM, bC, bK = lay["M"].copy(), lay["C0"] + speed * lay["G"], lay["K0"].copy()
        vals = {"K": [], "C": [], "M": []}
        for t, pos in zip(system.tables, lay["pos"]):
            Kb, Cb, Mb = t.at(speed)
            bK.flat[pos] += Kb.ravel()
            bC.flat[pos] += Cb.ravel()
            vals["K"].append(Kb.ravel()), vals["C"].append(Cb.ravel())
            if Mb is not None:
                bM.flat[pos] += Mb.ravel()
            vals["M"].append(Mb.ravel() if Mb is not None else np.zeros(Kb.size))
        self._bands = {"M": bM, "C": bC, "K": bK}
        self._lay = lay
        # sparse operators M(W), D(W) + W G, K(W) for products with A'(lam)
        r, c = lay["table_rc"]
        n = self._n

        def op(const, v):
            if not len(r):
                return const
            return const + sp.csr_matrix((np.concatenate(v), (r, c)), shape=(n, n))

        self._ops = {
            "M": op(lay["M_sp"], vals["M"]),
            "C": op(lay["C0_sp"] + speed * lay["G_sp"], vals["C"]),
            "K": op(lay["K0_sp"], vals["K"]),
        }
        self._lu_cache: dict = {}

    def mass_apply(self, x):
        """M(W) x."""
        return self._ops["M"] @ x

    def damping_apply(self, x):
        """(D(W) + W G) x."""
        return self._ops["C"] @ x

    def stiffness_apply(self, x):
        """K(W) x."""
        return self._ops["K"] @ x

    def factor(self, lam: complex):
        """LU of A(lam), cached for the most recent few lam values."""
        key = complex(lam)
        lu = self._lu_cache.get(key)
        if lu is None:
            b = self._bands
            ab = (lam * lam) * b["M"] + lam * b["C"] + b["K"]
            lub, piv, info = lapack.zgbtrf(ab, self.kl, self.ku)
            if info > 0:
                raise SolverError(
                    f"dynamic stiffness is singular at lambda={lam:.6g} 1/s, W={self.speed:.6g} rad/s "
                    f"({self.system.name}): a rotor eigenvalue sits exactly there"
                )
            lu = (lub, piv)
            if len(self._lu_cache) > 8:
                self._lu_cache.clear()
            self._lu_cache[key] = lu
        return lu

    def solve(self, lam: complex, rhs, trans: int = 0):
        """x = A(lam)^-1 rhs (trans=0) or A(lam)^-T rhs (trans=1); rhs (n,) or (n, k)."""
        lub, piv = self.factor(lam)
        rhs = np.asarray(rhs, complex)
        b = rhs[self.perm] if trans == 0 else rhs[self.perm]
        x, info = lapack.zgbtrs(lub, self.kl, self.ku, b, piv, trans=trans)
        if info != 0:
            raise SolverError(f"banded solve failed (info={info}) at lambda={lam}")
        out = np.empty_like(x)
        out[self.perm] = x
        return out

    def derivative_apply(self, lam: complex, x):
        """A'(lam) x = (2 lam M + D + W G) x."""
        return 2 * lam * self.mass_apply(x) + self.damping_apply(x)
