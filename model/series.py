"""Power series of the reduced thermal operator E(lam) about one point, from one LU.

E(lam) = S H(lam) K_R T with H(lam) = A(lam)^-1, A(lam) = lam^2 M + lam (D + W G) + K
(THEORY.md section 6). About lam0, with d = lam - lam0, A = A0 + d A1 + d^2 M
(A1 = 2 lam0 M + D + W G), so Y(d) = H(lam) K_R T = sum_j d^j Y_j with

    A0 Y_0 = K_R T,   A0 Y_j = -(A1 Y_{j-1} + M Y_{j-2})

and E_j = S Y_j. The coefficient after the last right solve comes from the left solution
U0 = A0^-T S^T at no extra factorisation: E_{J+1} = -U0^T (A1 Y_J + M Y_{J-1}), the exact
projected residual of the series truncated after Y_J. The series converges for |d| below
the distance r from lam0 to the nearest rotor eigenvalue; :func:`tail_estimate` estimates
the truncation error from the ratios of the last coefficients (root test), so callers can
tell when one expansion serves and when to re-expand or use the exact solver.

One expansion costs one banded LU and ``order + 1`` banded solves with 2m right-hand
sides (2m = twice the number of hot spots), against one LU and one solve per evaluation
for the exact reduced solver.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import PchipInterpolator
from scipy.linalg import lapack

from .errors import SolverError
from .system import RotorSystem

_OPS: "weakref.WeakKeyDictionary[RotorSystem, _Operators]" = weakref.WeakKeyDictionary()


class _Operators:
    """Per-system band and CSR storage (permuted DOFs) of M, C0, G, K0 and the tables.

    Tables are interpolated with the same rule as :class:`model.system.SpeedTable`
    (PCHIP inside, linear for two points, held outside), vectorised over speeds.
    """

    def __init__(self, system: RotorSystem):
        n = self.n = system.n
        mats = {"M": system.M, "C0": system.C0, "G": system.G, "K0": system.K0}
        pattern = sum(abs(m) for m in mats.values()) + abs(system.K_R)
        rc = []
        for t in system.tables:
            r, c = np.repeat(t.dofs, len(t.dofs)), np.tile(t.dofs, len(t.dofs))
            rc.append((r, c))
            pattern = pattern + sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
        pc = sp.coo_matrix(pattern + pattern.T)
        perm, bw = system.band_layout()  # the narrowest of natural, attach, RCM
        self.perm, self.kl, self.ku = perm, bw, bw
        inv = np.empty_like(perm)
        inv[perm] = np.arange(n)
        # one sparsity pattern, in the natural order (data arrays live here) and permuted
        nat = sp.csr_matrix((np.ones(pc.nnz), (pc.row, pc.col)), shape=(n, n))
        nat.sum_duplicates()
        nat.sort_indices()
        rows = np.repeat(np.arange(n), np.diff(nat.indptr))
        keys = rows.astype(np.int64) * n + nat.indices
        pkeys = inv[rows].astype(np.int64) * n + inv[nat.indices]
        self.to_perm = np.argsort(pkeys)
        pk = pkeys[self.to_perm]
        pindptr = np.searchsorted(pk // n, np.arange(n + 1))
        self._pattern = {"natural": (nat.indices, nat.indptr), "permuted": ((pk % n).astype(nat.indices.dtype), pindptr)}
        self._pairs = {k: _pair_pattern(*v, n) for k, v in self._pattern.items()}
        self._prepared = {}
        nb = 2 * bw + bw + 1  # LAPACK band storage with room for the LU fill-in

        def csr_pos(r, c):
            return np.searchsorted(keys, r.astype(np.int64) * n + c)

        def band_pos(r, c):
            i, j = inv[r], inv[c]
            return np.ravel_multi_index((2 * bw + i - j, j), (nb, n))

        self.data, self.bands = {}, {}
        for name, m in mats.items():
            mc = sp.coo_matrix(m)
            d = np.zeros(len(keys))
            np.add.at(d, csr_pos(mc.row, mc.col), mc.data)
            self.data[name] = d
            ab = np.zeros(nb * n)
            np.add.at(ab, band_pos(mc.row, mc.col), mc.data)
            self.bands[name] = ab.reshape(nb, n)
        self.table_pos = [csr_pos(r, c) for r, c in rc]
        self.band_pos = [band_pos(r, c) for r, c in rc]
        self._interp = []
        for t in system.tables:
            stack = np.stack([a for a in (t.K, t.C, t.M) if a is not None], axis=1)
            pchip = PchipInterpolator(t.speeds, stack, axis=0) if len(t.speeds) > 2 else None
            self._interp.append((t.speeds, stack, pchip))

    def csr(self, data, order="natural"):
        """A real CSR matrix with ``data`` (natural pattern order) in the natural or permuted DOF order."""
        idx, ptr = self._pattern[order]
        if order == "permuted":
            data = data[self.to_perm]
        return sp.csr_matrix((data, idx, ptr), shape=(self.n, self.n))

    def pair(self, d1, d2, order="natural"):
        """The real CSR operator [A1 | A2] (n, 2n) from natural-order data ``d1``, ``d2``."""
        idx, ptr, gather = self._pairs[order]
        if order == "permuted":
            d1, d2 = d1[self.to_perm], d2[self.to_perm]
        return sp.csr_matrix((np.concatenate([d1, d2])[gather], idx, ptr), shape=(self.n, 2 * self.n))

    def prepare(self, B, S):
        """Permuted B, S's nonzero columns and block, S^T (contiguous), cached per (B, S)."""
        key = (id(B), id(S))
        hit = self._prepared.get(key)
        if hit is None or hit[0] is not B or hit[1] is not S:
            Sp = np.asarray(S, complex)[:, self.perm]
            cols = np.flatnonzero(np.any(Sp != 0, axis=0))
            val = (np.asarray(B, complex)[self.perm], cols, Sp[:, cols], np.ascontiguousarray(Sp.T))
            hit = (B, S, val)
            self._prepared = {key: hit}
        return hit[2]

    def table_values(self, speeds):
        """Per table an array (ns, 2 or 3, nd, nd) of (K, C[, M]) blocks at ``speeds``."""
        out = []
        for s, stack, pchip in self._interp:
            if len(s) == 1:
                out.append(np.broadcast_to(stack[0], (len(speeds),) + stack.shape[1:]))
                continue
            w = np.clip(speeds, s[0], s[-1])
            if len(s) == 2:
                t = ((w - s[0]) / (s[1] - s[0]))[:, None, None, None]
                out.append((1 - t) * stack[0] + t * stack[1])
                continue
            v = pchip(w)
            i = np.searchsorted(s, w)
            hit = (i < len(s)) & (s[np.minimum(i, len(s) - 1)] == w)
            v[hit] = stack[i[hit]]
            out.append(v)
        return out


def _pair_pattern(indices, indptr, n):
    """Pattern of [A1 | A2] for A1, A2 on one CSR pattern, and the gather of their data."""
    nnz = len(indices)
    idx2 = np.empty(2 * nnz, indices.dtype)
    gather = np.empty(2 * nnz, np.int64)
    for r in range(n):  # row r: A1's columns, then A2's shifted by n
        a, b = indptr[r], indptr[r + 1]
        idx2[2 * a : a + b], gather[2 * a : a + b] = indices[a:b], np.arange(a, b)
        idx2[a + b : 2 * b], gather[a + b : 2 * b] = indices[a:b] + n, np.arange(a, b) + nnz
    return idx2, np.asarray(indptr) * 2, gather


def operators(system: RotorSystem) -> _Operators:
    ops = _OPS.get(system)
    if ops is None:
        ops = _OPS[system] = _Operators(system)
    return ops


@dataclass
class Series:
    """E(lam0 + d) ~ sum_j d^j E[j] (j = 0 .. order), E[j] of shape (2m, 2m)."""

    lam0: complex
    E: np.ndarray

    def __call__(self, lam):
        """(E(lam), E'(lam)) for a scalar or an array of lam (then stacked on axis 0)."""
        d = np.asarray(lam) - self.lam0
        J = len(self.E) - 1
        E = np.zeros(d.shape + self.E.shape[1:], complex) + self.E[J]
        dE = np.zeros_like(E)
        dd = d[..., None, None]
        for j in range(J - 1, -1, -1):  # Horner for E and its derivative
            dE = dE * dd + E
            E = E * dd + self.E[j]
        return E, dE


def tail_estimate(coef, lam0, lam):
    """Estimated truncation error of series, relative to |E_0|, and the ratio |d| / r.

    ``coef`` (P, J+1, 2m, 2m) are the coefficients of P series about ``lam0`` (P,),
    evaluated at ``lam`` (P,). r, the convergence radius, is estimated from the larger
    of the last two coefficient ratios (root test); the tail is the geometric sum of
    the omitted terms, inf where |d| / r >= 0.5 (the series is not trusted there).
    """
    nrm = np.linalg.norm(coef, axis=(2, 3))
    d = np.abs(np.asarray(lam) - np.asarray(lam0))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_r = np.maximum(nrm[:, -1] / nrm[:, -2], nrm[:, -2] / nrm[:, -3])
        rho = d * inv_r
        tail = nrm[:, -1] * d ** (nrm.shape[1] - 1) * rho / (1 - rho) / nrm[:, 0]
    ok = np.isfinite(rho) & (rho < 0.5) & np.isfinite(tail)
    return np.where(ok, tail, np.inf), rho


class BandedA:
    """A(lam) = lam^2 M + lam (D(W) + W G) + K(W) at one speed: banded LU per lam, real CSR products.

    The same interface as :class:`model.system.BandedDynamicStiffness` (``factor``,
    ``solve``, ``mass_apply``, ``damping_apply``, ``stiffness_apply``,
    ``derivative_apply``), built from the per-system :class:`_Operators` with plain array
    arithmetic, on the DOF order of :meth:`model.system.RotorSystem.band_layout`.
    """

    def __init__(self, ops: _Operators, speed: float, tables=None):
        self.ops, self.speed = ops, float(speed)
        if tables is None:
            tables = [v[0] for v in ops.table_values(np.array([speed]))]
        b = ops.bands
        bM, bC, bK = b["M"].copy(), b["C0"] + speed * b["G"], b["K0"].copy()
        dM, dC, dK = ops.data["M"].copy(), ops.data["C0"] + speed * ops.data["G"], ops.data["K0"].copy()
        for v, bpos, cpos in zip(tables, ops.band_pos, ops.table_pos):
            Kb, Cb = v[0].ravel(), v[1].ravel()
            bK.flat[bpos] += Kb
            bC.flat[bpos] += Cb
            dK[cpos] += Kb
            dC[cpos] += Cb
            if len(v) > 2:
                bM.flat[bpos] += v[2].ravel()
                dM[cpos] += v[2].ravel()
        self.bands = (bM, bC, bK)
        self.data = {"M": dM, "C": dC, "K": dK}
        self._ops: dict = {}
        self._lu: dict = {}
        self._norms = None

    def factor(self, lam: complex):
        """(lub, piv) of A(lam) in the permuted order, cached for the last few lam."""
        key = complex(lam)
        lu = self._lu.get(key)
        if lu is None:
            bM, bC, bK = self.bands
            lub, piv, info = lapack.zgbtrf((lam * lam) * bM + lam * bC + bK, self.ops.kl, self.ops.ku)
            if info > 0:
                raise SolverError(
                    f"dynamic stiffness is singular at lambda={lam:.6g} 1/s, W={self.speed:.6g} rad/s: "
                    "a rotor eigenvalue sits exactly there"
                )
            if len(self._lu) > 8:
                self._lu.clear()
            lu = self._lu[key] = (lub, piv)
        return lu

    def solve_permuted(self, lam, rhs, trans=0):
        lub, piv = self.factor(lam)
        x, info = lapack.zgbtrs(lub, self.ops.kl, self.ops.ku, rhs, piv, trans=trans)
        if info != 0:
            raise SolverError(f"banded solve failed (info={info}) at lambda={lam}, W={self.speed:.6g} rad/s")
        return x

    def solve(self, lam: complex, rhs, trans: int = 0):
        """x = A(lam)^-1 rhs (trans=0) or A(lam)^-T rhs (trans=1); rhs (n,) or (n, k)."""
        perm = self.ops.perm
        x = self.solve_permuted(lam, np.asarray(rhs, complex)[perm], trans)
        out = np.empty_like(x)
        out[perm] = x
        return out

    def _apply(self, name, x):
        op = self._ops.get(name)
        if op is None:
            op = self._ops[name] = self.ops.csr(self.data[name])
        x = np.asarray(x)
        if not np.iscomplexobj(x):
            return op @ x
        flat = x.ndim == 1
        y = (op @ np.ascontiguousarray(x.reshape(len(x), -1)).view(float)).view(complex)
        return y[:, 0] if flat else y

    def mass_apply(self, x):
        """M(W) x."""
        return self._apply("M", x)

    def damping_apply(self, x):
        """(D(W) + W G) x."""
        return self._apply("C", x)

    def stiffness_apply(self, x):
        """K(W) x."""
        return self._apply("K", x)

    def products(self, x):
        """(M x, (D + W G) x, K x) for one vector x (n,), from one stacked sparse product."""
        op = self._ops.get("stack")
        if op is None:
            idx, ptr = self.ops._pattern["natural"]
            nnz, n = len(idx), self.ops.n
            data = np.concatenate([self.data["M"], self.data["C"], self.data["K"]])
            ptr3 = np.concatenate([ptr[:-1], ptr[:-1] + nnz, ptr + 2 * nnz])
            op = self._ops["stack"] = sp.csr_matrix((data, np.tile(idx, 3), ptr3), shape=(3 * n, n))
        x = np.ascontiguousarray(x, complex)
        y = (op @ x.reshape(-1, 1).view(float)).view(complex)[:, 0]
        n = len(x)
        return y[:n], y[n : 2 * n], y[2 * n :]

    def backward_error(self, lam: complex, x, products=None) -> float:
        """Normwise backward error of the pair (lam, x) of A(lam) x = 0 (Tisseur 2000):

            eta = |A(lam) x| / ((|lam|^2 |M| + |lam| |D + W G| + |K|) |x|)   (2-norms),

        with the 2-norms the smallest relative perturbation of M, D + W G and K that makes
        (lam, x) exact. Here the matrix norms are the largest column 2-norms (cheap, each a
        lower bound of the 2-norm, at least it / sqrt(n)), so ``eta`` is at least that, and
        at least the eigenvalue's own backward error sigma_min(A(lam)) / (...) with 2-norms;
        inf when the denominator is zero (x = 0). ``products``: :meth:`products` of x when
        the caller has them.
        """
        norms = self._norms
        if norms is None:  # from the band storage: columns hold the same entries
            norms = self._norms = tuple(float(np.sqrt(np.max(np.sum(b * b, axis=0), initial=0.0))) for b in self.bands)
        Mx, Cx, Kx = self.products(x) if products is None else products
        r = (lam * lam) * Mx + lam * Cx + Kx
        a = abs(lam)
        den = (a * a * norms[0] + a * norms[1] + norms[2]) * np.sqrt(np.vdot(x, x).real)
        return float(np.sqrt(np.vdot(r, r).real) / den) if den > 0 else np.inf

    def derivative_apply(self, lam: complex, x):
        """A'(lam) x = (2 lam M + D + W G) x = [D + W G | M] [x; 2 lam x]."""
        op = self._ops.get("pair")
        if op is None:
            op = self._ops["pair"] = self.ops.pair(self.data["C"], self.data["M"])
        x = np.asarray(x, complex)
        flat = x.ndim == 1
        x = x.reshape(len(x), -1)
        z = np.concatenate([x, (2 * lam) * x])
        y = (op @ z.view(float)).view(complex)
        return y[:, 0] if flat else y


def expand(ops: _Operators, speed: float, lam0: complex, B, S, order: int = 4, tables=None) -> Series:
    """Series of E(lam) about ``lam0`` at spin speed ``speed`` (rad/s), ``order`` >= 2.

    ``B`` = K_R T (n, 2m) and ``S`` (2m, n) in the natural DOF order; ``tables`` are the
    table blocks at ``speed`` from :meth:`_Operators.table_values` (one row each), or
    None to interpolate them here.

    Raises
    ------
    SolverError
        When A(lam0) is singular (a rotor eigenvalue exactly at lam0).
    """
    Bp, cols, Sc, SpT = ops.prepare(B, S)
    A = BandedA(ops, speed, tables)
    A.factor(lam0)
    # A1 Y_j + M Y_j-1 = (D + W G) Y_j + M (2 lam0 Y_j + Y_j-1): the real operator [D + W G | M]
    # on complex columns seen as pairs of real ones
    op = ops.pair(A.data["C"], A.data["M"], "permuted")
    n, m2 = Bp.shape

    z = np.empty((2 * n, m2), complex)

    def step(y, prev):
        z[:n] = y
        z[n:] = 2 * lam0 * y + prev
        return (op @ z.view(float)).view(complex)

    def solve(rhs, trans=0):
        return A.solve_permuted(lam0, rhs, trans)

    Y = [solve(Bp)]
    prev = np.zeros_like(Y[0])
    for _ in range(1, order):
        Y.append(-solve(step(Y[-1], prev)))
        prev = Y[-2]
    U0 = solve(SpT, trans=1)
    E = [Sc @ y[cols] for y in Y]
    E.append(-(U0.T @ step(Y[-1], Y[-2])))
    return Series(complex(lam0), np.array(E))
