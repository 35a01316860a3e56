"""Hot-spot thermal eigenvalues: the dense reference and the fast reduced solver.

Thermal equation per hot spot j in stationary coordinates (Eckert et al., Eq. 6/7;
THEORY.md section 4)::

    x_T,j' - p_j W s_j + Q_j x_T,j = 0,    Q_j = [[q_j, W], [-W, q_j]]

with s_j the hot-spot translation (mechanism a: displacement, b: velocity,
c: acceleration). Coupled to the rotor (Eq. 2) this gives the augmented first-order
system of Eq. 8 (2N + 2m states). Its *thermal* eigenvalues lambda_T = alpha + i nu lie
near +-iW; the spiral turns at omega = nu - W (forward if > 0) with period
2 pi / |omega| and grows if alpha > 0 (Eqs. 9-12).

Two independent solvers:

* ``method="dense"``: all eigenvalues of Eq. 8 (scipy.linalg.eig, left and right
  vectors), thermal modes selected by their participation in the thermal states
  (scale invariant; exactly 1 at p = 0), never by distance to iW.
* ``method="reduced"``: the exact 2m x 2m nonlinear eigenproblem obtained by
  eliminating the rotor DOFs (THEORY.md section 6)::

      F(lam) x_T = [(lam I + Q) - diag(p_j W lam^k_j) S H(lam) K_R T] x_T = 0,
      H(lam) = (lam^2 M + lam (D + W G) + K)^-1

  solved by Newton's method for nonlinear eigenproblems, H applied by banded LU, from
  the roots of the problem linearised at iW. Where two starts reach one root (several
  hot spots with nearly one eigenvalue, h <~ 1e-8; a start spoiled by a rotor mode next
  to iW) the roots there come from the problem linearised at that root, or from Newton
  on det F with the roots found divided out; failing both, from the dense reference at
  that speed, reported in ``diagnostics["fallback"]`` (:func:`_resolve_clusters`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla

from .errors import ModelError, SolverError
from .system import RotorSystem, check_dense_order, equilibrate
from .system import _readonly as _ro

from .mechanisms import DIRECTION_RTOL, MECHANISMS, mechanism_name, mechanism_order, spiral_direction  # noqa: F401 (re-exported)


@dataclass(frozen=True)
class HeatInput:
    """Heat input at one hot spot: dx~_T/dt = p W s~ - q x~_T (rotor-fixed axes).

    Attributes
    ----------
    hotspot : str
    mechanism : str
        "displacement", "velocity" or "acceleration".
    q : float
        Dissipation rate, 1/s.
    p : float
        Heat-input factor; units make p W^(k+1) / q dimensionless (k = 0, 1, 2).
    """

    hotspot: str
    mechanism: str
    q: float
    p: float

    def heat_ratio(self, speed: float) -> float:
        """h = p W^(k+1) / q at spin speed ``speed`` (rad/s)."""
        return self.p * speed ** (mechanism_order(self.mechanism) + 1) / self.q


def shared_heat_ratio(system: RotorSystem, speed: float, mechanism: str, h: float, q: float = 1e-3, hotspots=None):
    """Heat inputs with one heat ratio h and one q for all (or the named) hot spots.

    p = h q / W^(k+1), so that h = p W/q, p W^2/q or p W^3/q (Eckert et al., Fig. 9).
    """
    k = mechanism_order(mechanism)
    if speed <= 0:
        raise ModelError(f"speed={speed} rad/s must be > 0 for a heat ratio")
    if q <= 0:
        raise ModelError(f"q={q} 1/s must be > 0")
    names = [hs.name for hs in system.hotspots] if hotspots is None else list(hotspots)
    if not names:
        raise ModelError(f"machine {system.name!r} declares no hot spots")
    for nm in names:
        system.hotspot(nm)
    p = h * q / speed ** (k + 1)
    return tuple(HeatInput(nm, mechanism_name(mechanism), q, p) for nm in names)



@dataclass(frozen=True)
class ThermalModes:
    """Thermal eigenvalues at one speed (one entry per hot-spot mode, Im > 0).

    Attributes
    ----------
    speed_rad_s : float
    eigenvalues : ndarray complex (m,)
        lambda_T = alpha + i nu, 1/s.
    alpha_per_s, omega_rad_s : ndarray (m,)
        Growth rate and spiral rate nu - W (rad/s; > 0 forward).
    period_s : ndarray (m,)
        2 pi / |omega| (inf when omega = 0).
    direction : tuple of str
        "forward", "backward", or "none" when |omega| <= 1e-10 max(1, W) (round-off;
        :func:`spiral_direction`).
    hotspot_shape : ndarray complex (m, 2 * n_hot)
        x_T,HS of each mode (h, v per hot spot), normalised to unit norm with its
        largest entry real.
    probe_phasors : ndarray complex (m, n_probes)
        1x phasors z = c^T x of the mode's rotor response at the probes (THEORY.md
        section 7 convention, z = (A_pp/2) exp(-i phase_lag)), scaled so the largest is 1.
    hotspots, probes : tuple of str
    loop_gain : ndarray complex (m,)
        Quasi-static loop gain G_k of each mode (THEORY.md section 6): with one
        mechanism and one q for all active hot spots, lambda_T - iW ~ q (-1 + h G_k),
        G_k = 1 / h_j from (iW I + Q) x = h q i^k S H(iW) K_R T x. Threshold
        ~ 1 / Re G_k, forward where Im G_k > 0. NaN when mechanisms or q differ.
    diagnostics : dict
        method, iterations, residual, factorisations, selection measure; for the reduced
        solver ``cluster_modes``/``deflated_modes`` when starts met (see
        :func:`_resolve_clusters`) and ``fallback`` when the dense reference answered.
    """

    speed_rad_s: float
    eigenvalues: np.ndarray
    alpha_per_s: np.ndarray
    omega_rad_s: np.ndarray
    period_s: np.ndarray
    direction: tuple
    hotspot_shape: np.ndarray
    probe_phasors: np.ndarray
    hotspots: tuple
    probes: tuple
    inputs: tuple
    loop_gain: np.ndarray | None = None
    diagnostics: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "speed_rad_s": self.speed_rad_s,
            "speed_rpm": self.speed_rad_s * 30 / np.pi,
            "modes": [
                {
                    "alpha_per_s": float(self.alpha_per_s[i]),
                    "omega_rad_s": float(self.omega_rad_s[i]),
                    "nu_rad_s": float(self.eigenvalues[i].imag),
                    "period_s": float(self.period_s[i]) if np.isfinite(self.period_s[i]) else None,
                    "direction": self.direction[i],
                    "growing": bool(self.alpha_per_s[i] > 0),
                    "loop_gain": None if self.loop_gain is None or not np.isfinite(self.loop_gain[i])
                    else [float(self.loop_gain[i].real), float(self.loop_gain[i].imag)],
                    "hotspot_shape": [[float(v.real), float(v.imag)] for v in self.hotspot_shape[i]],
                    "probe_phasors": {
                        p: [float(v.real), float(v.imag)] for p, v in zip(self.probes, self.probe_phasors[i])
                    },
                }
                for i in range(len(self.eigenvalues))
            ],
            "hotspots": list(self.hotspots),
            "inputs": [vars(h) for h in self.inputs],
            "diagnostics": {k: v for k, v in self.diagnostics.items() if isinstance(v, (int, float, str, bool))},
        }


def _prepare(system: RotorSystem, inputs):
    if not inputs:
        raise ModelError("no heat inputs given: at least one hot spot must be active")
    hs = [system.hotspot(h.hotspot) for h in inputs]
    names = [h.hotspot for h in inputs]
    if len(set(names)) != len(names):
        raise ModelError(f"hot spot listed twice in the heat inputs: {names}")
    for h in inputs:
        if not (np.isfinite(h.q) and h.q > 0):
            raise ModelError(f"hot spot {h.hotspot!r}: q={h.q} 1/s must be > 0")
        if not (np.isfinite(h.p) and h.p >= 0):
            raise ModelError(f"hot spot {h.hotspot!r}: p={h.p} must be >= 0")
    T = np.hstack([h.T for h in hs])  # (n, 2m)
    S = np.vstack([h.S for h in hs])  # (2m, n)
    q = np.repeat([h.q for h in inputs], 2)
    p = np.repeat([h.p for h in inputs], 2)
    k = np.repeat([mechanism_order(h.mechanism) for h in inputs], 2)
    return hs, T, S, q, p, k


def _Q(speed, q):
    m2 = len(q)
    Q = np.diag(q).astype(complex)
    for j in range(0, m2, 2):
        Q[j, j + 1], Q[j + 1, j] = speed, -speed
    return Q


def _mode_loop_gains(system, speed, inputs, xT, prob=None):
    """Quasi-static G_k per mode, matched to the modes by their hot-spot shapes (``prob``: the
    ReducedProblem of these hot spots at this speed, whose LU cache already holds E(iW))."""
    mechs = {mechanism_order(h.mechanism) for h in inputs}
    qs = {h.q for h in inputs}
    if len(mechs) != 1 or len(qs) != 1 or speed <= 0:
        return np.full(len(xT), np.nan + 0j)
    k, q = mechs.pop(), qs.pop()
    names = [h.hotspot for h in inputs]
    if prob is None or prob.names != names or prob.speed != float(speed):
        prob = ReducedProblem(system, speed, names)
    E0 = prob.E(1j * speed, derivative=False)[0]
    m2 = E0.shape[0]
    hs, vs = sla.eig(1j * speed * np.eye(m2) + _Q(speed, np.full(m2, q)), q * (1j**k) * E0)
    with np.errstate(divide="ignore", invalid="ignore"):
        gam = np.where(np.isfinite(hs) & (hs != 0), 1.0 / hs, 0.0)
    out = np.full(len(xT), np.nan + 0j)
    for i, x in enumerate(xT):
        score = np.abs(vs.conj().T @ x) / (np.linalg.norm(vs, axis=0) * np.linalg.norm(x))
        score[gam == 0] = -1
        out[i] = gam[int(np.argmax(score))]
    return out


def _finish(system, speed, lam, xT, x_rotor, inputs, diagnostics, prob=None):
    order = np.argsort(-lam.real)
    lam, xT, x_rotor = lam[order], xT[order], x_rotor[order]
    omega = lam.imag - speed
    with np.errstate(divide="ignore"):
        period = np.where(omega != 0, 2 * np.pi / np.abs(omega), np.inf)
    shapes = []
    for v in xT:
        v = v / np.linalg.norm(v)
        v = v * np.exp(-1j * np.angle(v[np.argmax(np.abs(v))]))
        shapes.append(v)
    C = np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))
    ph = x_rotor @ C.T if len(C) else np.zeros((len(lam), 0), complex)
    for i in range(len(ph)):
        big = np.max(np.abs(ph[i])) if ph.shape[1] else 0
        if big > 0:
            ph[i] = ph[i] / ph[i][np.argmax(np.abs(ph[i]))]
    return ThermalModes(
        speed_rad_s=float(speed),
        eigenvalues=_ro(lam),
        alpha_per_s=_ro(lam.real),
        omega_rad_s=_ro(omega),
        period_s=_ro(period),
        direction=tuple(spiral_direction(o, speed) for o in omega),
        hotspot_shape=_ro(np.array(shapes)),
        probe_phasors=_ro(ph),
        hotspots=tuple(h.hotspot for h in inputs),
        probes=tuple(p.name for p in system.probes),
        inputs=tuple(inputs),
        loop_gain=_ro(_mode_loop_gains(system, speed, inputs, xT, prob)),
        diagnostics=diagnostics,
    )


# ----------------------------------------------------------------------------- dense


def augmented_matrices(system: RotorSystem, speed: float, inputs):
    """Dense first-order matrices (F, E) of Eq. 8 with E z' = F z, z = (x, x', x_T).

    Mechanism a puts P in the stiffness row, b in the damping row, c in the mass row
    (Eckert et al., section 3.3).
    """
    hs, T, S, q, p, k = _prepare(system, inputs)
    M, D, K = (a.toarray() for a in system.matrices(speed))
    C = D + speed * system.G.toarray()
    KRT = system.K_R @ T
    n, m2 = system.n, T.shape[1]
    N = 2 * n + m2
    F = np.zeros((N, N))
    E = np.eye(N)
    E[n : 2 * n, n : 2 * n] = M
    F[:n, n : 2 * n] = np.eye(n)
    F[n : 2 * n, :n] = -K
    F[n : 2 * n, n : 2 * n] = -C
    F[n : 2 * n, 2 * n :] = KRT
    F[2 * n :, 2 * n :] = -_Q(speed, q).real
    PS = (p * speed)[:, None] * S  # x_T' = +p W s - Q x_T
    for j in range(m2):
        if k[j] == 0:
            F[2 * n + j, :n] += PS[j]
        elif k[j] == 1:
            F[2 * n + j, n : 2 * n] += PS[j]
        else:  # x_T' - p W x_HS'' = -Q x_T  ->  mass-row coupling
            E[2 * n + j, n : 2 * n] -= PS[j]
    return F, E


def _thermal_dense(system, speed, inputs):
    hs, T, S, q, p, k = _prepare(system, inputs)
    check_dense_order(2 * system.n + T.shape[1], system.name, "method='reduced' (exact, the default)")
    F, E = augmented_matrices(system, speed, inputs)
    n, m2 = system.n, T.shape[1]
    r, c = equilibrate(F, E)
    Fs, Es = r[:, None] * F * c[None, :], r[:, None] * E * c[None, :]
    w, vl, vs = sla.eig(Fs, Es, left=True, right=True)
    vr = c[:, None] * vs
    finite = np.isfinite(w)
    contrib = np.abs(np.conj(vl) * (Es @ vs))  # |l_i (E r)_i| per state, scale invariant
    total = contrib.sum(axis=0)
    part = np.where(total > 0, contrib[2 * n :].sum(axis=0) / np.where(total > 0, total, 1), 0)
    cand = np.flatnonzero(finite & (w.imag > 0))
    pick = cand[np.argsort(-part[cand])][: m2 // 2]
    others = np.setdiff1d(cand, pick)
    lam = w[pick]
    xT = vr[2 * n :, pick].T
    x_rot = vr[:n, pick].T
    return _finish(
        system,
        speed,
        lam,
        xT,
        x_rot,
        inputs,
        {
            "method": "dense",
            "states": int(F.shape[0]),
            "min_thermal_participation": float(part[pick].min()),
            "max_other_participation": float(np.max(part[others], initial=0.0)),
        },
    )


# ----------------------------------------------------------------------------- reduced


class ReducedProblem:
    """The exact reduced nonlinear eigenproblem at one speed (THEORY.md section 6).

    E(lam) = S H(lam) K_R T (2m x 2m) and its derivative are evaluated with one banded
    LU of A(lam) = lam^2 M + lam (D + W G) + K per lam; results are cached, so the
    stability chart and several heat inputs at one speed share factorisations.
    """

    def __init__(self, system: RotorSystem, speed: float, hotspots=None):
        if not np.isfinite(speed) or speed <= 0:
            raise ModelError(f"speed={speed} rad/s must be finite and > 0 for thermal eigenvalues")
        self.system = system
        self.speed = float(speed)
        names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
        hs = [system.hotspot(nm) for nm in names]
        if not hs:
            raise ModelError(f"machine {system.name!r} declares no hot spots")
        self.names = names
        self.T = np.hstack([h.T for h in hs])
        self.S = np.vstack([h.S for h in hs])
        self.B = np.asarray(system.K_R @ self.T, complex)
        self.A = system.dynamic_stiffness(speed)
        self._cache: dict = {}
        self._taylor = None
        self.factorizations = 0

    def E(self, lam: complex, derivative: bool = True):
        """(E(lam), E'(lam), Y = H(lam) K_R T)."""
        key = complex(lam)
        hit = self._cache.get(key)
        if hit is not None and (hit[1] is not None or not derivative):
            return hit
        Y = self.A.solve(lam, self.B)
        self.factorizations += 1
        E = self.S @ Y
        dE = None
        if derivative:
            Z = self.A.solve(lam, self.A.derivative_apply(lam, Y))
            dE = -(self.S @ Z)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = (E, dE, Y)
        return E, dE, Y

    def taylor(self):
        """Second-order model of E about lam0 = iW from the LU at lam0.

        E(lam) ~ E0 + d E1 + d^2 E2 / 2, d = lam - lam0, with
        H' = -H A' H and H'' = 2 H A' H A' H - 2 H M H. Returns a callable
        lam -> (E, E') that costs no factorisation; callers polish its roots with an
        exact evaluation.
        """
        if self._taylor is not None:
            return self._taylor
        lam0 = 1j * self.speed
        E0, E1, Y = self.E(lam0)
        Z = self.A.solve(lam0, self.A.derivative_apply(lam0, Y))
        E2 = 2.0 * (self.S @ self.A.solve(lam0, self.A.derivative_apply(lam0, Z) - self.A.mass_apply(Y)))

        def model(lam):
            d = lam - lam0
            return E0 + d * E1 + 0.5 * d * d * E2, E1 + d * E2

        self._taylor = model
        return model

    def F(self, lam, q, pw, k):
        """F(lam) and F'(lam) for per-DOF arrays q, pw = p W, k."""
        E, dE, _ = self.E(lam)
        W = self.speed
        Q = _Q(W, q)
        lk = lam ** k
        dlk = np.where(k > 0, k * lam ** np.maximum(k - 1, 0), 0)
        F = lam * np.eye(len(q)) + Q - (pw * lk)[:, None] * E
        dF = np.eye(len(q)) - (pw * dlk)[:, None] * E - (pw * lk)[:, None] * dE
        return F, dF


def _small_eig(F, target=None):
    """Eigenvalue of F closest to 0 (or to the direction ``target``), with left/right vectors.

    The left vector y is returned conjugated-transposed-ready: y.conj() @ x = 1, taken
    from the rows of V^-1 (F is 2m x 2m with distinct eigenvalues near a root).
    """
    mu, vr = np.linalg.eig(F)
    if target is None:
        i = int(np.argmin(np.abs(mu)))
    else:
        mac = np.abs(vr.conj().T @ target) / (np.linalg.norm(vr, axis=0) * np.linalg.norm(target))
        score = np.abs(mu) / (np.abs(mu).min() + 1e-300) - 10 * mac
        i = int(np.argmin(score))
    e = np.zeros(len(mu))
    e[i] = 1.0
    y = np.linalg.solve(vr.T, e).conj()  # row i of V^-1, as a vector with y^H x = 1
    return mu[i], y, vr[:, i]


def _newton_eig(prob: ReducedProblem, lam0, q, pw, k, x0=None, tol=None, maxit=30):
    """Newton for F(lam) x = 0 from (lam0, x0): (lam, x, iterations, |mu| residual, last step)."""
    W = prob.speed
    tol = tol if tol is not None else 1e-12 * max(1.0, W)
    lam, x = complex(lam0), x0
    for it in range(1, maxit + 1):
        F, dF = prob.F(lam, q, pw, k)
        mu, y, x = _small_eig(F, x)
        d = (y.conj() @ dF @ x) / (y.conj() @ x)
        step = mu / d
        lam -= step
        if abs(step) < tol:
            return lam, x, it, abs(mu), abs(step)
    if abs(step) < 1e3 * tol:  # stalled at the round-off floor
        return lam, x, maxit, abs(mu), abs(step)
    raise SolverError(
        f"thermal eigenvalue did not converge at W={W:.6g} rad/s after {maxit} Newton steps "
        f"(last step {abs(step):.3g} 1/s, machine {prob.system.name!r})"
    )


def _initial_guesses(prob: ReducedProblem, q, pw, k):
    """Eigenvalues of the problem linearised at lam = iW (one factorisation)."""
    W = prob.speed
    l0 = 1j * W
    E0, E1, _ = prob.E(l0)
    Dp0 = pw * l0**k
    Dp1 = pw * np.where(k > 0, k * l0 ** np.maximum(k - 1, 0), 0)
    X = Dp1[:, None] * E0 + Dp0[:, None] * E1
    Q = _Q(W, q)
    A = -(Q - Dp0[:, None] * E0 + l0 * X)
    Bm = np.eye(len(q)) - X
    w, v = sla.eig(A, Bm)
    m = len(q) // 2
    ok = np.isfinite(w)
    idx = np.flatnonzero(ok)[np.argsort(np.abs(w[ok] - l0))][:m]
    return w[idx], v[:, idx]


def _thermal_reduced(system, speed, inputs, prob=None):
    hs, T, S, q, p, k = _prepare(system, inputs)
    names = [h.hotspot for h in inputs]
    if prob is None or prob.names != names:
        prob = ReducedProblem(system, speed, names)
    pw = p * speed
    f0 = prob.factorizations
    if not np.any(pw):  # p = 0: the bow decays turning with the rotor, lambda = -q + iW exactly
        m2 = len(q)
        lams = -q[::2] + 1j * speed
        xs = np.zeros((m2 // 2, m2), complex)
        for j in range(m2 // 2):
            xs[j, 2 * j : 2 * j + 2] = np.array([1, -1j]) / np.sqrt(2)
        x_rot = np.array([prob.E(l, derivative=False)[2] @ x for l, x in zip(lams, xs)])
        return _finish(system, speed, lams, xs, x_rot, inputs, {"method": "reduced", "exact": "p = 0"}, prob)
    guesses, vecs = _initial_guesses(prob, q, pw, k)
    try:
        out = [_newton_eig(prob, g, q, pw, k, x0=v) for g, v in zip(guesses, vecs.T)]
    except SolverError as err:
        return _dense_fallback(system, speed, inputs, str(err))
    lams, X = np.array([o[0] for o in out]), np.array([o[1] for o in out])
    its, res, steps = ([o[i] for o in out] for i in (2, 3, 4))
    diag = {"method": "reduced"}
    groups = _duplicates(lams, X, steps, speed)
    if groups:
        try:
            lams, X, steps, info = _resolve_clusters(prob, lams, X, steps, groups, guesses, q, pw, k)
            diag.update(info)
        except SolverError as err:
            found = "; ".join(f"{lams[g[0]]:.9g}" for g in groups)
            why = (f"{sum(map(len, groups))} starts converged to {found} 1/s and neither the linearised "
                   f"problem there nor deflated Newton separated them ({err})")
            return _dense_fallback(system, speed, inputs, why)
    x_rot = np.array([prob.E(l)[2] @ x for l, x in zip(lams, X)])
    diag.update({
        "newton_iterations": int(max(its)),
        "residual": float(max(res)),
        "factorizations": int(prob.factorizations - f0),
    })
    return _finish(system, speed, lams, X, x_rot, inputs, diag, prob)


def _duplicates(lams, X, steps, speed):
    """Groups (index lists, >= 2) of modes that are one root found more than once: eigenvalues
    that differ by no more than twice their last Newton steps (their error bound) plus
    1e-13 max(1, W), with parallel eigenvectors. Distinct roots, however close, differ by
    more; a multiple eigenvalue has independent vectors (its partners join the cluster in
    :func:`_resolve_clusters`)."""
    steps = np.asarray(steps, float)
    bound = 2 * (steps[:, None] + steps[None, :]) + 1e-13 * max(1.0, speed)
    close = np.abs(lams[:, None] - lams[None, :]) <= bound
    if np.count_nonzero(close) == len(lams):  # only the diagonal: the common case
        return []
    U = X / np.linalg.norm(X, axis=1, keepdims=True)
    same = close & (np.abs(U.conj() @ U.T) > 0.99)
    groups, seen = [], set()
    for i in range(len(lams)):
        if i in seen:
            continue
        g = [j for j in range(len(lams)) if same[i, j] and j not in seen]
        seen.update(g)
        if len(g) > 1:
            groups.append(g)
    return groups


def _resolve_clusters(prob, lams, X, steps, groups, guesses, q, pw, k):
    """Replace the modes of each duplicate group by the roots of F linearised at the group.

    Several hot spots with (nearly) the same thermal eigenvalue (a heat ratio far below
    any threshold, h <~ 1e-8, or hot spots with equal loop gains) give a cluster of c
    roots whose eigenvectors F(lam) does not separate in double precision, so Newton from
    every start picks the same one. The cluster's c roots are the c eigenvalues mu nearest
    0 of the linearised problem (F(s) + mu F'(s)) x = 0 at the cluster centre s (exact up
    to |F''| max |lam_i - s|^2; :func:`_linearised_roots`), accepted when every root's
    error estimate |F(lam_i) x_i| / |F'(lam_i) x_i| is at most Newton's tolerance
    1e-12 max(1, W). c counts the group and the other modes within 1e-9 max(1, W) of it
    (a multiple root's independent vectors); roots found from other starts are skipped.
    When the linearisation is not that accurate (no tight cluster: two starts went to one
    simple root, e.g. a start spoiled by a rotor mode next to iW), the group's other modes
    are found by Newton on det F with the roots already found divided out
    (:func:`_deflated_newton`) from their own starts ``guesses``, else from the roots of
    the problem linearised at the group's root.

    Returns
    -------
    lams, X, steps, info
        The modes with each cluster replaced, their error estimates; info:
        ``cluster_modes`` (replaced), ``cluster_error`` (largest accepted error estimate,
        1/s), ``deflated_modes`` (found by deflated Newton).
    """
    W = prob.speed
    lams, X, steps = lams.copy(), X.copy(), np.array(steps, float)
    tol = 1e-12 * max(1.0, W)  # as _newton_eig's step
    info = {"cluster_modes": 0, "cluster_error": 0.0, "deflated_modes": 0}
    for g in groups:
        c = [i for i in range(len(lams)) if np.min(np.abs(lams[i] - lams[g])) < 1e-9 * max(1.0, W)]
        out = [i for i in range(len(lams)) if i not in c]
        got = _linearised_roots(prob, complex(np.mean(lams[c])), len(c), lams[out], X[out], q, pw, k, tol)
        if got is not None:
            lams[c], X[c], steps[c] = got
            info["cluster_modes"] += len(c)
            info["cluster_error"] = max(info["cluster_error"], float(max(got[2])))
            continue
        F, dF = prob.F(lams[g[0]], q, pw, k)
        mu = sla.eigvals(F, -dF)
        near = lams[g[0]] + mu[np.argsort(np.where(np.isfinite(mu), np.abs(mu), np.inf))]
        for n, j in enumerate(g[1:], 1):
            known = np.delete(lams, g[n:])  # the group's root once, and every other mode
            lams[j], X[j], steps[j] = _deflated_newton(prob, [guesses[j], *near], known, q, pw, k, tol)
            info["deflated_modes"] += 1
    return lams, X, steps, info


def _linearised_roots(prob, s, c, others, Xo, q, pw, k, tol):
    """The c roots of F nearest s from (F(s) + mu F'(s)) x = 0, each verified by its error
    estimate |F(lam) x| / |F'(lam) x| <= tol, skipping the roots ``others`` found already
    (within 1e-9 max(1, W), parallel vectors). None if a candidate fails."""
    F, dF = prob.F(s, q, pw, k)
    mu, V = sla.eig(F, -dF)
    order = np.argsort(np.where(np.isfinite(mu), np.abs(mu), np.inf))
    Uo = Xo / np.linalg.norm(Xo, axis=1, keepdims=True) if len(Xo) else Xo
    lams, vecs, errs = [], [], []
    for i in order[: c + len(others)]:
        lam, v = s + mu[i], V[:, i] / np.linalg.norm(V[:, i])
        Fr, dFr = prob.F(lam, q, pw, k)
        err = np.linalg.norm(Fr @ v) / np.linalg.norm(dFr @ v)
        if not err <= tol:
            return None
        known = (np.abs(others - lam) < 1e-9 * max(1.0, prob.speed)) & (np.abs(Uo.conj() @ v) > 0.99)
        if not np.any(known):
            lams.append(lam), vecs.append(v), errs.append(err)
            if len(lams) == c:
                return np.array(lams), np.array(vecs), np.array(errs)
    return None


def _deflated_newton(prob, starts, known, q, pw, k, tol, maxit=40):
    """A root of det F(lam) other than ``known``: Newton on f(lam) = det F(lam) / prod (lam - r),
    r in ``known``, whose step is 1 / (tr(F^-1 F') - sum 1 / (lam - r)), from the first of
    ``starts`` that is 1e-9 max(1, W) or more from every known root (nearer, the two terms
    cancel) and converges. Returns (lam, x, last step), x the right singular vector of
    F(lam)'s smallest singular value."""
    far = 1e-9 * max(1.0, prob.speed)
    tried = []
    for lam0 in starts:
        if not np.isfinite(lam0) or np.min(np.abs(lam0 - known), initial=np.inf) < far or len(tried) == 3:
            continue
        tried.append(lam0)
        lam = complex(lam0)
        for _ in range(maxit):
            F, dF = prob.F(lam, q, pw, k)
            try:
                step = 1.0 / (np.trace(np.linalg.solve(F, dF)) - np.sum(1.0 / (lam - known)))
            except np.linalg.LinAlgError:  # F(lam) exactly singular: lam is a root
                step = 0.0
            lam -= step
            if not np.isfinite(lam) or abs(step) < tol:
                break
        if np.isfinite(lam) and abs(step) < tol and np.min(np.abs(lam - known), initial=np.inf) >= far:
            x = np.linalg.svd(prob.F(lam, q, pw, k)[0])[2][-1].conj()
            return lam, x, abs(step)
    raise SolverError(f"deflated Newton from {', '.join(f'{l:.9g}' for l in tried) or 'no start'} 1/s did not "
                      f"converge to a root other than {', '.join(f'{l:.9g}' for l in known)} 1/s")


def _dense_fallback(system, speed, inputs, why):
    """The dense Eq. 8 reference at this speed when the reduced iteration cannot separate
    the thermal roots (reported: diagnostics ``fallback``); SolverError when the machine is
    too large for it."""
    try:
        out = _thermal_dense(system, speed, inputs)
    except ModelError as err:
        raise SolverError(
            f"thermal modes of hot spots {[h.hotspot for h in inputs]} at W={speed:.6g} rad/s "
            f"(machine {system.name!r}): {why}; the dense fallback is not possible: {err}"
        ) from err
    return replace(out, diagnostics={**out.diagnostics, "fallback": f"dense: {why}"})


def thermal_modes(system: RotorSystem, speed: float, inputs, method: str = "reduced") -> ThermalModes:
    """Thermal eigenvalues of the hot-spot system at spin speed ``speed`` (rad/s).

    Parameters
    ----------
    system : RotorSystem
    speed : float
        Spin speed W, rad/s (> 0).
    inputs : sequence of HeatInput
        Active hot spots with their mechanism, p and q (see :func:`shared_heat_ratio`).
    method : {"reduced", "dense"}
        Fast exact reduced solver, or dense eigenvalues of Eq. 8 (reference).

    Returns
    -------
    ThermalModes
        One mode per active hot spot, eigenvalue with Im > 0, sorted by growth rate.

    Examples
    --------
    With p = 0 every thermal eigenvalue is exactly -q + iW:

    >>> modes = thermal_modes(system, 300.0, shared_heat_ratio(system, 300.0, "velocity", 0.0))
    >>> modes.eigenvalues  # doctest: +SKIP
    array([-0.001+300.j])
    """
    if method == "reduced":
        return _thermal_reduced(system, speed, tuple(inputs))
    if method == "dense":
        if speed < 0 or not np.isfinite(speed):
            raise ModelError(f"speed={speed} rad/s must be finite and >= 0")
        return _thermal_dense(system, speed, tuple(inputs))
    raise ModelError(f"unknown method {method!r}; use 'reduced' or 'dense'")


def loop_gains(system: RotorSystem, speed: float, mechanism: str, hotspots=None):
    """Quasi-static loop gains G_k = i^k g of each hot spot alone (THEORY.md section 6).

    g = (1/2) [1, i] S H(iW) K_R T [1, -i]^T is the forward-to-forward receptance of
    the thermal bow at its own hot spot; lambda_T - iW ~ q (-1 + h G_k), so the
    quasi-static threshold is h* = 1 / Re G_k where Re G_k > 0, and the spiral turns
    forward where Im G_k > 0.

    Returns
    -------
    dict name -> complex G_k
    """
    k = mechanism_order(mechanism)
    prob = ReducedProblem(system, speed, hotspots)
    E0 = prob.E(1j * speed, derivative=False)[0]
    fwd = np.array([1, -1j])
    left = 0.5 * np.array([1, 1j])
    return {
        nm: complex((1j**k) * (left @ E0[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] @ fwd))
        for j, nm in enumerate(prob.names)
    }
