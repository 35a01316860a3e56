"""Damped natural frequencies, mode tracking and the Campbell diagram.

Rotor modes solve (lam^2 M + lam (D + W G) + K) x = 0 with lam = -zeta wn + i wd
(rad/s). Only underdamped modes (wd > 0) are reported, sorted by wd.

Whirl of a mode: with complex amplitudes X, Y of the x and y translations at each node,
the forward part is |X + i Y| / 2 and the backward part |X - i Y| / 2 (spin from +x to
+y). A mode is "forward" or "backward" when every node whirls that way, else "mixed";
``forward_fraction`` is the energy share of the forward parts (> 0.5: forward dominant).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla
from scipy.optimize import linear_sum_assignment

from .errors import ModelError, SolverError
from .series import BandedA, operators
from .system import RotorSystem, check_dense_order, equilibrate
from .system import _readonly as _ro



@dataclass(frozen=True)
class Modes:
    """Damped modes at one speed (sorted by wd).

    Attributes
    ----------
    speed_rad_s : float
    eigenvalues : ndarray complex (k,)   1/s
    wd_rad_s, wn_rad_s, damping_ratio : ndarray (k,)
    whirl : tuple of str            "forward", "backward" or "mixed"
    forward_fraction : ndarray (k,)  energy share of forward whirl
    horizontal_fraction : ndarray (k,)  energy share of x translations
    shapes : ndarray complex (k, n)  eigenvectors (unit norm over translations)
    """

    speed_rad_s: float
    eigenvalues: np.ndarray
    wd_rad_s: np.ndarray
    wn_rad_s: np.ndarray
    damping_ratio: np.ndarray
    whirl: tuple
    forward_fraction: np.ndarray
    horizontal_fraction: np.ndarray
    shapes: np.ndarray
    diagnostics: dict = field(default_factory=dict)

    @property
    def wd_hz(self):
        return self.wd_rad_s / (2 * np.pi)

    def to_dict(self) -> dict:
        return {
            "speed_rad_s": self.speed_rad_s,
            "speed_rpm": self.speed_rad_s * 30 / np.pi,
            "modes": [
                {
                    "wd_rad_s": float(self.wd_rad_s[i]),
                    "wd_hz": float(self.wd_rad_s[i] / (2 * np.pi)),
                    "wn_rad_s": float(self.wn_rad_s[i]),
                    "damping_ratio": float(self.damping_ratio[i]),
                    "whirl": self.whirl[i],
                    "forward_fraction": float(self.forward_fraction[i]),
                    "horizontal_fraction": float(self.horizontal_fraction[i]),
                }
                for i in range(len(self.wd_rad_s))
            ],
        }


def _translation_index(system: RotorSystem):
    nr = system.rotor_dofs or system.n
    nodes = nr // 4
    return 4 * np.arange(nodes), 4 * np.arange(nodes) + 1


def whirl_measures(system: RotorSystem, shapes):
    """(whirl labels, forward fraction, horizontal fraction) of mode shapes (k, n)."""
    ix, iy = _translation_index(system)
    X, Y = shapes[:, ix], shapes[:, iy]
    f = np.abs(X + 1j * Y) ** 2
    b = np.abs(X - 1j * Y) ** 2
    tot = f.sum(1) + b.sum(1)
    ff = np.where(tot > 0, f.sum(1) / np.where(tot > 0, tot, 1), 0.5)
    hx = np.abs(X) ** 2
    hy = np.abs(Y) ** 2
    hf = hx.sum(1) / np.maximum(hx.sum(1) + hy.sum(1), 1e-300)
    # nodes that move at all decide the label
    big = (f + b) > 1e-6 * (f + b).max(axis=1, keepdims=True)
    labels = []
    for i in range(len(shapes)):
        fw = f[i, big[i]] >= b[i, big[i]]
        labels.append("forward" if fw.all() else "backward" if not fw.any() else "mixed")
    return tuple(labels), ff, hf


def _oscillatory(lam):
    """Underdamped eigenvalues: finite, Im > 0 and damping ratio below 0.99.

    Real (overdamped) eigenvalues come out of the solvers with round-off imaginary
    parts; a damping ratio of 0.99 or more is treated as non-oscillatory.
    """
    fin = np.isfinite(lam)
    out = np.zeros(len(lam), bool)
    out[fin] = (lam[fin].imag > 0) & (-lam[fin].real < 0.99 * np.abs(lam[fin]))
    return out


def _dense_eigs(system, speed):
    check_dense_order(2 * system.n, system.name, "method='projected' or 'sparse'")
    M, D, K = (a.toarray() for a in system.matrices(speed))
    C = D + speed * system.G.toarray()
    n = system.n
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-K, -C]])
    B = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), M]])
    r, c = equilibrate(A, B)
    w, v = sla.eig(r[:, None] * A * c[None, :], r[:, None] * B * c[None, :])
    return w, c[:n, None] * v[:n]


def _sparse_eigs(system, speed, k, dyn=None):
    dyn = dyn or BandedA(operators(system), speed)
    n = system.n
    sigma = 0.0
    try:
        dyn.factor(sigma)
    except SolverError:  # free-free rotor: shift off the rigid-body modes
        sigma = -1e-3 * np.sqrt(abs(system.K_R.diagonal()).max() / max(abs(system.M.diagonal()).max(), 1e-300))
        dyn.factor(sigma)
    def op(w):
        w1, w2 = w[:n], w[n:]
        a = -dyn.solve(sigma, dyn.mass_apply(w2 + sigma * w1) + dyn.damping_apply(w1))
        return np.concatenate([a, w1 + sigma * a])

    L = spla.LinearOperator((2 * n, 2 * n), matvec=op, dtype=complex)
    k = min(k, 2 * n - 2)
    theta, v = spla.eigs(L, k=k, which="LM", ncv=min(2 * n - 1, max(2 * k + 1, 20)), tol=1e-12)
    lam = sigma + 1.0 / theta
    return lam, v[:n]


def modal_basis(system: RotorSystem, speed: float, size: int):
    """Real basis of ``size`` undamped modes of (sym K(W), M) at ``speed``."""
    M, _, K = system.matrices(speed)
    Ks = 0.5 * (K + K.T)
    size = min(size, system.n)
    try:
        if system.n <= 1500:
            _, V = sla.eigh(Ks.toarray(), M.toarray(), subset_by_index=[0, size - 1])
        else:
            _, V = spla.eigsh(Ks.tocsc(), k=size, M=M.tocsc(), sigma=0.0)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise SolverError(f"no modal basis for {system.name!r}: {err} (is a mass zero?)") from err
    return V


BACKWARD_TOL = 1e-14
"""Target normwise backward error of a refined eigenpair (:meth:`BandedA.backward_error`):
about 50 eps, round-off level, and above the ~1e-17 the residual reaches at convergence."""


def _refine(dyn, lam, x, btol=BACKWARD_TOL, maxit=10):
    """Newton / nonlinear inverse iteration on A(lam) x = 0 with c^H x = 1 (Ruhe 1973).

    Stops as soon as the pair's backward error (:meth:`BandedA.backward_error`, one
    residual from sparse products) is at most ``btol``, checked before the first step
    too. The stopping rule is on the backward error, not on the step: Newton's error after
    a step s is about s^2 / gap (gap = distance to the nearest other eigenvalue), so a
    small step leaves a large error next to a close eigenvalue (a forward/backward pair
    split by slight asymmetry). Returns (lam, x, steps), steps = -1 when ``maxit`` steps
    did not reach ``btol``.
    """
    c = x / np.vdot(x, x)
    for it in range(maxit + 1):
        mx, cx, _ = products = dyn.products(x)  # the residual's products serve A'(lam) x too
        if dyn.backward_error(lam, x, products) <= btol:
            return lam, x, it
        if it == maxit:
            break
        z = dyn.solve(lam, cx + (2 * lam) * mx)
        step = np.vdot(c, x) / np.vdot(c, z)
        lam = lam - step
        x = z / np.vdot(c, z)
    return lam, x, -1


def _polish(dyn, lam, vec, idx):
    """Eigenpairs ``lam[idx]``, ``vec[:, idx]`` (Arnoldi's) refined by :func:`_refine`
    where their backward error is above :data:`BACKWARD_TOL`. A refinement is kept when
    it converged and moved lam by less than half the distance to the nearest other entry
    of ``lam`` (so it cannot jump to a neighbour). Returns copies of lam, vec and the
    counts (refined, left unrefined)."""
    lam, vec = lam.copy(), vec.copy()
    refined = failed = 0
    for i in idx:
        new, x, it = _refine(dyn, lam[i], vec[:, i])
        if it == 0:
            continue
        near = np.min(np.abs(np.delete(lam, i) - lam[i]), initial=np.inf)
        if it > 0 and abs(new - lam[i]) < 0.5 * near:
            lam[i], vec[:, i] = new, x
            refined += 1
        else:
            failed += 1
    return lam, vec, refined, failed


def _projected_eigs(system, speed, k, basis, dyn=None):
    """Lowest ``k`` oscillatory eigenpairs from the projected problem, refined on the full one.

    The projected frequencies are only estimates (for an undamped rotor they are Ritz upper
    bounds), so their order need not be the true order: a mode projected above the k-th can
    refine below it. Candidates are therefore refined in projected order until the next one
    lies above the k-th refined frequency by more than twice the largest relative move a
    refinement has made (plus 5 %). None when two candidates refine to the same eigenvalue
    or a refinement fails (the caller falls back to the sparse solver).
    """
    dyn = dyn or BandedA(operators(system), speed)
    V = basis
    Mr = V.T @ dyn.mass_apply(V).real
    Cr = V.T @ dyn.damping_apply(V).real
    Kr = V.T @ dyn.stiffness_apply(V).real
    nb = V.shape[1]
    try:
        Mi = np.linalg.inv(Mr)
    except np.linalg.LinAlgError:
        return None
    A = np.block([[np.zeros((nb, nb)), np.eye(nb)], [-Mi @ Kr, -Mi @ Cr]])
    w, y = np.linalg.eig(A)
    osc = np.flatnonzero(_oscillatory(w))
    osc = osc[np.argsort(w[osc].imag)]
    lams, vecs, its = [], [], []
    move = 0.0
    for i in osc:
        if len(lams) >= k:
            kth = np.sort(np.array(lams).imag)[k - 1]
            if w[i].imag > kth * (1.05 + 2.0 * move):
                break
        lam, x, it = _refine(dyn, w[i], V @ y[:nb, i])
        lams.append(lam), vecs.append(x), its.append(it)
        move = max(move, abs(lam - w[i]) / abs(lam))
    lams = np.array(lams)
    if len(lams) > 1:
        gap = np.abs(lams[:, None] - lams[None, :])
        np.fill_diagonal(gap, np.inf)
        if np.any(gap < 1e-8 * np.abs(lams)[:, None]) or min(its) < 0:
            return None
    keep = np.argsort(lams.imag)[:k]
    return lams[keep], np.array(vecs)[keep].T, max(its)


def modes(system: RotorSystem, speed: float, n_modes: int = 12, method: str = "auto", basis=None,
          dynamic=None) -> Modes:
    """Lowest ``n_modes`` underdamped modes at spin speed ``speed`` (rad/s).

    ``method``: "dense" (all eigenvalues of the 2n first-order pencil), "sparse"
    (shift-invert Arnoldi about lam = 0 with banded LU; modes are complete up to
    |lam| = the largest found, so modes with damping ratio above about 0.85 beyond the
    window can be missed; a reported pair whose backward error is above
    :data:`BACKWARD_TOL` is refined by Newton's method, counted in the diagnostics as
    ``refined``, or ``unrefined`` if that fails), "projected" (the quadratic problem
    projected on a basis of undamped modes, then every eigenpair refined by Newton's
    method on the full banded problem to a backward error of :data:`BACKWARD_TOL`;
    falls back to "sparse" if refinement is ambiguous), or
    "auto" (dense below 60 DOFs, else projected). Modes with a damping ratio of 0.99
    or more count as overdamped and are not reported. ``dynamic``: a prebuilt
    :class:`model.series.BandedA` at ``speed`` (campbell_diagram passes one).
    """
    if not np.isfinite(speed) or speed < 0:
        raise ModelError(f"speed={speed} rad/s must be finite and >= 0")
    if n_modes < 1:
        raise ModelError(f"n_modes={n_modes} must be >= 1")
    if method == "auto":
        method = "dense" if system.n < 60 else "projected"
    diag = {}
    if method in ("projected", "sparse"):
        dynamic = dynamic or BandedA(operators(system), speed)
    if method == "projected":
        if basis is None:
            basis = modal_basis(system, speed, max(3 * n_modes, n_modes + 20))
        out = _projected_eigs(system, speed, n_modes, basis, dynamic)
        if out is None or len(out[0]) < n_modes:
            method, diag = "sparse", {"fallback": "projected refinement ambiguous"}
        else:
            lam, vec, its = out
            diag = {"method": "projected", "basis": int(basis.shape[1]), "newton_iterations": int(its)}
    if method == "dense":
        lam, vec = _dense_eigs(system, speed)
        diag = {"method": "dense"}
    elif method == "sparse":
        k = 2 * n_modes + 8
        while True:
            lam, vec = _sparse_eigs(system, speed, k, dynamic)
            wd = np.sort(lam[_oscillatory(lam)].imag)
            if len(wd) >= n_modes and wd[n_modes - 1] <= 0.5 * np.abs(lam).max() or k >= 2 * system.n - 2:
                break
            k = min(2 * k, 2 * system.n - 2)
        osc = np.flatnonzero(_oscillatory(lam))
        # one more than kept, so that a refinement reordering the last two still keeps refined pairs
        lam, vec, refined, unrefined = _polish(dynamic, lam, vec, osc[np.argsort(lam[osc].imag)][: n_modes + 1])
        diag.update({"method": "sparse", "k": int(k), "radius": float(np.abs(lam).max()), "refined": refined,
                     "unrefined": unrefined})
    elif method != "projected":
        raise ModelError(f"unknown method {method!r}; use auto, dense, sparse or projected")
    keep = np.flatnonzero(_oscillatory(lam))
    keep = keep[np.argsort(lam[keep].imag)][:n_modes]
    lam, vec = lam[keep], vec[:, keep].T
    ix, iy = _translation_index(system)
    nrm = np.sqrt(np.sum(np.abs(vec[:, ix]) ** 2 + np.abs(vec[:, iy]) ** 2, axis=1))
    vec = vec / np.where(nrm > 0, nrm, 1)[:, None]
    whirl, ff, hf = whirl_measures(system, vec)
    wn = np.abs(lam)
    return Modes(
        speed_rad_s=float(speed),
        eigenvalues=_ro(lam),
        wd_rad_s=_ro(lam.imag),
        wn_rad_s=_ro(wn),
        damping_ratio=_ro(-lam.real / wn),
        whirl=whirl,
        forward_fraction=_ro(ff),
        horizontal_fraction=_ro(hf),
        shapes=_ro(vec),
        diagnostics=diag,
    )


def mac(a, b):
    """Modal assurance criterion |a^H b|^2 / (|a|^2 |b|^2) between rows of a and b."""
    num = np.abs(np.conj(a) @ b.T) ** 2
    den = np.outer(np.sum(np.abs(a) ** 2, 1), np.sum(np.abs(b) ** 2, 1))
    return num / np.where(den > 0, den, 1)


def track_modes(mode_list, ix=None, max_cost=0.6):
    """Link modes across consecutive speeds into branches (column j = one physical mode).

    Consecutive speeds are matched by the Hungarian assignment on 1 - MAC of the
    translational shapes plus a small penalty on the relative frequency jump, so modes
    keep their identity through crossings (where MAC tells them apart) and veerings. A
    mode with no partner (cost above ``max_cost``) starts a new branch, so modes that
    enter the frequency window at higher speed (heavily damped seal modes, say) are
    kept rather than dropped; a branch that loses its partner ends.

    Returns
    -------
    ndarray int (n_speeds, n_branches)
        ``perm[s, j]`` is the index in ``mode_list[s]`` of branch j, or -1.
    """
    ns = len(mode_list)
    cols = [[i] for i in range(len(mode_list[0].wd_rad_s))]  # branch -> per-speed index
    active = list(range(len(cols)))
    for s in range(1, ns):
        prev, cur = mode_list[s - 1], mode_list[s]
        prev_idx = [cols[j][s - 1] for j in active]
        a, b = prev.shapes[prev_idx], cur.shapes
        if ix is not None:
            a, b = a[:, ix], b[:, ix]
        fa = prev.wd_rad_s[prev_idx][:, None]
        cost = 1.0 - mac(a, b) + 0.2 * np.abs(cur.wd_rad_s[None, :] - fa) / np.maximum(np.abs(fa), 1e-12)
        r, c = linear_sum_assignment(cost)
        ok = cost[r, c] <= max_cost
        for col in cols:
            col.append(-1)
        new_active = []
        for jr, jc in zip(r[ok], c[ok]):
            cols[active[jr]][s] = jc
            new_active.append(active[jr])
        for jc in sorted(set(range(len(cur.wd_rad_s))) - set(c[ok])):
            cols.append([-1] * s + [jc])
            new_active.append(len(cols) - 1)
        active = new_active
    perm = np.array(cols, int).T if cols else np.zeros((ns, 0), int)
    return perm


@dataclass(frozen=True)
class Campbell:
    """Campbell diagram: tracked damped modes against speed.

    Attributes
    ----------
    speeds_rad_s : ndarray (ns,)
    wd_rad_s, damping_ratio, forward_fraction, horizontal_fraction : ndarray (ns, k)
        Column j is one tracked mode (a branch); NaN where it is not among the modes
        computed at that speed. Branches are kept when they are among the ``n_modes``
        lowest at some speed.
    whirl : ndarray of str (ns, k)
    critical_speeds : tuple of dict
        Intersections of each tracked mode with the 1x line (speed_rad_s, speed_rpm,
        mode, wd_rad_s, damping_ratio, whirl), linearly interpolated between speeds.
    """

    speeds_rad_s: np.ndarray
    wd_rad_s: np.ndarray
    damping_ratio: np.ndarray
    forward_fraction: np.ndarray
    horizontal_fraction: np.ndarray
    whirl: np.ndarray
    critical_speeds: tuple
    machine: str = ""
    diagnostics: dict = field(default_factory=dict)

    def to_frame(self):
        """The diagram as a pandas DataFrame, one row per speed and tracked mode:
        ``speed_rad_s``, ``speed_rpm``, ``mode``, ``wd_rad_s``, ``frequency_cpm``,
        ``damping_ratio``, ``whirl``, ``forward_fraction``, ``horizontal_fraction``."""
        import pandas as pd

        ns, k = self.wd_rad_s.shape
        s, j = (x.ravel() for x in np.meshgrid(np.arange(ns), np.arange(k), indexing="ij"))
        w = np.asarray(self.speeds_rad_s)[s]
        return pd.DataFrame({"speed_rad_s": w, "speed_rpm": w * 30.0 / np.pi, "mode": j,
                             "wd_rad_s": self.wd_rad_s.ravel(), "frequency_cpm": self.wd_rad_s.ravel() * 30.0 / np.pi,
                             "damping_ratio": self.damping_ratio.ravel(), "whirl": self.whirl.ravel(),
                             "forward_fraction": self.forward_fraction.ravel(),
                             "horizontal_fraction": self.horizontal_fraction.ravel()})

    def to_dict(self) -> dict:
        ns, k = self.wd_rad_s.shape
        return {
            "machine": self.machine,
            "speeds_rad_s": self.speeds_rad_s.tolist(),
            "speeds_rpm": (self.speeds_rad_s * 30 / np.pi).tolist(),
            "modes": [
                {
                    "mode": j,
                    "wd_rad_s": self.wd_rad_s[:, j].tolist(),
                    "damping_ratio": self.damping_ratio[:, j].tolist(),
                    "whirl": [w or None for w in self.whirl[:, j].tolist()],
                    "forward_fraction": self.forward_fraction[:, j].tolist(),
                    "horizontal_fraction": self.horizontal_fraction[:, j].tolist(),
                }
                for j in range(k)
            ],
            "critical_speeds": list(self.critical_speeds),
        }


def campbell_diagram(
    system: RotorSystem, speeds, n_modes: int = 8, method: str = "auto", harmonic: float = 1.0, progress=None
) -> Campbell:
    """Campbell diagram over ``speeds`` (rad/s) with modes tracked by MAC.

    Parameters
    ----------
    n_modes : int
        Modes reported; a few more are computed and tracked so that modes moving into
        the window keep their identity.
    harmonic : float
        Excitation order for the critical speeds (1 = synchronous).
    """
    speeds = np.atleast_1d(np.asarray(speeds, float))
    if np.any(np.diff(speeds) <= 0):
        raise ModelError("Campbell speeds must be strictly increasing")
    extra = max(4, n_modes // 2)
    nm = n_modes + extra
    basis = None
    if method in ("auto", "projected") and (method == "projected" or system.n >= 60):
        basis = basis0 = modal_basis(system, float(np.median(speeds)), nm + 8)
    mlist = []
    ops = operators(system)
    tables = ops.table_values(speeds)
    for i, W in enumerate(speeds):
        dyn = BandedA(ops, W, [t[i] for t in tables])
        mlist.append(modes(system, W, nm, method, basis=basis, dynamic=dyn))
        if basis is not None:  # continuation: add the modes just found to the basis
            X = mlist[-1].shapes.T
            basis = np.linalg.qr(np.hstack([basis0, X.real, X.imag]))[0]
        if progress is not None:
            progress(i + 1, len(speeds))
    ix = np.concatenate(_translation_index(system))
    perm = track_modes(mlist, ix)
    # keep the branches that are among the n_modes lowest at some speed
    ns = len(speeds)
    low = [j for j in range(perm.shape[1]) if np.any((perm[:, j] >= 0) & (perm[:, j] < n_modes))]
    perm = perm[:, low]
    k = perm.shape[1]

    def gather(attr, fill=np.nan, dtype=float):
        out = np.full((ns, k), fill, dtype=dtype)
        for s in range(ns):
            for j in range(k):
                p = perm[s, j]
                if p >= 0:
                    out[s, j] = getattr(mlist[s], attr)[p]
        return out

    wd = gather("wd_rad_s")
    zeta = gather("damping_ratio")
    ff = gather("forward_fraction")
    hf = gather("horizontal_fraction")
    whirl = gather("whirl", "", object)
    crit = []
    for j in range(k):
        g = wd[:, j] - harmonic * speeds
        for s in range(ns - 1):
            if np.isfinite(g[s]) and np.isfinite(g[s + 1]) and g[s] * g[s + 1] <= 0 and g[s] != g[s + 1]:
                t = g[s] / (g[s] - g[s + 1])
                W = speeds[s] + t * (speeds[s + 1] - speeds[s])
                crit.append(
                    {
                        "mode": j,
                        "speed_rad_s": float(W),
                        "speed_rpm": float(W * 30 / np.pi),
                        "wd_rad_s": float(wd[s, j] + t * (wd[s + 1, j] - wd[s, j])),
                        "damping_ratio": float(zeta[s, j] + t * (zeta[s + 1, j] - zeta[s, j])),
                        "whirl": whirl[s if t < 0.5 else s + 1, j],
                    }
                )
    crit.sort(key=lambda c: c["speed_rad_s"])
    return Campbell(
        speeds_rad_s=_ro(speeds),
        wd_rad_s=_ro(wd),
        damping_ratio=_ro(zeta),
        forward_fraction=_ro(ff),
        horizontal_fraction=_ro(hf),
        whirl=_ro(whirl),
        critical_speeds=tuple(crit),
        machine=system.name,
        diagnostics={"method": mlist[0].diagnostics.get("method"), "tracked": int(perm.shape[1])},
    )


campbell = campbell_diagram  # short alias; ``model.campbell`` stays the module
