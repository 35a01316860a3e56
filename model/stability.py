"""Hot-spot stability chart: threshold heat ratio against speed (Eckert et al., Fig. 9).

With one heat ratio h and one q shared by the hot spots, the reduced problem reads

    F(lam; h) x_T = [(lam I + Q) - h q (lam / W)^k S H(lam) K_R T] x_T = 0

(h = p W/q, p W^2/q, p W^3/q for k = 0, 1, 2). A thermal mode is at its stability
threshold when lam = i nu is purely imaginary: two real unknowns (nu, h) solved by
Newton's method from the quasi-static estimate h* = 1 / Re G, nu - W = q Im G / Re G
(THEORY.md section 6). The direction at threshold is the sign of nu - W.
Modes are numbered per speed in order of rising threshold (mode 0 governs); modes
that stay stable up to ``h_max`` have no threshold (NaN).
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from .errors import ModelError, SolverError
from .system import RotorSystem
from .system import _readonly as _ro
from .series import expand, operators, tail_estimate
from .thermal import MECHANISMS, ReducedProblem, _Q, _small_eig, mechanism_name, mechanism_order


@dataclass(frozen=True)
class StabilityChart:
    """Thresholds h* per mechanism, speed and thermal mode.

    Attributes
    ----------
    speeds_rad_s : ndarray (ns,)
    mechanisms : tuple of str
    h_star : ndarray (n_mech, ns, m)
        Threshold heat ratio; NaN where the mode is stable for every h <= h_max.
    omega_rad_s : ndarray (n_mech, ns, m)
        Spiral rate nu - W at the threshold (rad/s): > 0 forward, < 0 backward.
    shapes : ndarray complex (n_mech, ns, m, 2 n_hot)
        Hot-spot shape x_T,HS at threshold (unit norm, largest entry real).
    hotspots : tuple of str
    q_per_s, h_max : float
    diagnostics : dict
    """

    speeds_rad_s: np.ndarray
    mechanisms: tuple
    h_star: np.ndarray
    omega_rad_s: np.ndarray
    shapes: np.ndarray
    hotspots: tuple
    q_per_s: float
    h_max: float
    machine: str = ""
    diagnostics: dict = field(default_factory=dict)

    @property
    def direction(self) -> np.ndarray:
        """+1 forward, -1 backward, 0 no threshold; shape of ``h_star``."""
        d = np.sign(self.omega_rad_s)
        d[~np.isfinite(self.h_star)] = 0
        return d.astype(int)

    def governing(self, mechanism: str) -> np.ndarray:
        """Lowest threshold per speed for ``mechanism`` (NaN where none)."""
        i = self.mechanisms.index(mechanism_name(mechanism))
        h = self.h_star[i]
        return np.where(np.all(np.isnan(h), axis=1), np.nan, np.nanmin(np.where(np.isnan(h), np.inf, h), axis=1))

    def to_frame(self):
        """The thresholds as a pandas DataFrame, one row per mechanism, speed and thermal
        mode: ``mechanism``, ``speed_rad_s``, ``speed_rpm``, ``mode``, ``h_star`` (NaN: no
        threshold up to h_max), ``omega_rad_s`` and ``direction`` (+1 forward, -1 backward,
        0 none) at the threshold."""
        import pandas as pd

        n_mech, ns, m = self.h_star.shape
        a, s, j = (x.ravel() for x in np.meshgrid(np.arange(n_mech), np.arange(ns), np.arange(m), indexing="ij"))
        w = np.asarray(self.speeds_rad_s)[s]
        return pd.DataFrame({"mechanism": np.asarray(self.mechanisms, object)[a], "speed_rad_s": w,
                             "speed_rpm": w * 30.0 / np.pi, "mode": j, "h_star": self.h_star.ravel(),
                             "omega_rad_s": self.omega_rad_s.ravel(), "direction": self.direction.ravel()})

    def to_dict(self) -> dict:
        out = []
        for a, mech in enumerate(self.mechanisms):
            for s, w in enumerate(self.speeds_rad_s):
                for j in range(self.h_star.shape[2]):
                    h = self.h_star[a, s, j]
                    ok = bool(np.isfinite(h))
                    out.append(
                        {
                            "mechanism": mech,
                            "speed_rad_s": float(w),
                            "speed_rpm": float(w * 30 / np.pi),
                            "mode": j,
                            "h_star": float(h) if ok else None,
                            "omega_rad_s": float(self.omega_rad_s[a, s, j]) if ok else None,
                            "direction": ("forward" if self.omega_rad_s[a, s, j] > 0 else "backward") if ok else None,
                            "hotspot_shape": [[float(v.real), float(v.imag)] for v in self.shapes[a, s, j]] if ok else None,
                        }
                    )
        return {
            "machine": self.machine,
            "hotspots": list(self.hotspots),
            "q_per_s": self.q_per_s,
            "h_max": self.h_max,
            "thresholds": out,
        }

    def to_pandas(self):
        import pandas as pd

        rows = self.to_dict()["thresholds"]
        for r in rows:
            r.pop("hotspot_shape")
        return pd.DataFrame(rows)


def _threshold_newton(prob: ReducedProblem, k, q, nu0, h0, x0, maxit=40, model=None):
    """Newton in (nu, h) for F(i nu; h) x = 0 with nu, h real.

    With ``model`` (a cheap lam -> (E, E') approximation) the iteration first converges
    on the model, then continues on the exact E; usually one exact step confirms it.
    """
    W = prob.speed
    m2 = len(prob.names) * 2
    Q = _Q(W, np.full(m2, q))
    I = np.eye(m2)
    nu, h, x = float(nu0), float(h0), x0
    exact = model is None
    step = np.array([np.inf, np.inf])
    for it in range(1, maxit + 1):
        lam = 1j * nu
        E, dE = prob.E(lam)[:2] if exact else model(lam)
        lk = (lam / W) ** k
        dlk = k * lam ** (k - 1) / W**k if k > 0 else 0.0
        F = lam * I + Q - h * q * lk * E
        mu, y, x = _small_eig(F, x)
        yx = y.conj() @ x
        dF_dlam = I - h * q * (dlk * E + lk * dE)
        d_nu = 1j * (y.conj() @ dF_dlam @ x) / yx
        d_h = (y.conj() @ (-q * lk * E) @ x) / yx
        J = np.array([[d_nu.real, d_h.real], [d_nu.imag, d_h.imag]])
        try:
            step = np.linalg.solve(J, -np.array([mu.real, mu.imag]))
        except np.linalg.LinAlgError:
            return None
        # keep nu near W: a thermal mode never leaves the neighbourhood of iW by more than W/2
        scale = 1.0
        while abs(nu + scale * step[0] - W) > 0.5 * W and scale > 1e-6:
            scale *= 0.5
        nu += scale * step[0]
        h += scale * step[1]
        if abs(step[0]) < 1e-12 * W and abs(step[1]) < 1e-9 * max(1.0, abs(h)):
            if exact:
                return nu, h, x, it
            exact = True  # converged on the model: polish on the exact problem
    # round-off floor: accept a stalled exact iteration whose steps are already tiny
    if exact and abs(step[0]) < 1e-9 * W and abs(step[1]) < 1e-8 * max(1.0, abs(h)):
        return nu, h, x, maxit
    return None


def thresholds_at(prob: ReducedProblem, mechanism: str, q: float = 1e-3, h_max: float = 1e4, taylor=True):
    """Stability thresholds of every thermal mode at one speed.

    Returns
    -------
    h_star, omega, shapes : ndarrays (m,), (m,), (m, 2 n_hot), sorted by h_star
        (NaN for modes without a threshold up to ``h_max``), and a dict of diagnostics.
    """
    k = mechanism_order(mechanism)
    W = prob.speed
    m2 = 2 * len(prob.names)
    m = m2 // 2
    E0 = prob.E(1j * W)[0]
    model = prob.taylor() if taylor else None
    Q = _Q(W, np.full(m2, q))
    # quasi-static: (iW I + Q) x = h q i^k E0 x  -> h eigenvalues, gamma = 1/h
    hs, vs = sla.eig(1j * W * np.eye(m2) + Q, q * (1j**k) * E0)
    fin = np.isfinite(hs) & (np.abs(hs) > 0)
    idx = np.flatnonzero(fin)[np.argsort(np.abs(hs[fin]))][:m]
    res_h, res_o, res_x, notes = [], [], [], []
    for i in idx:
        g = 1.0 / hs[i]
        if g.real <= 0 or 1.0 / g.real > 10 * h_max:
            notes.append("no quasi-static threshold")
            continue
        out = _threshold_newton(prob, k, q, W + q * g.imag / g.real, 1.0 / g.real, vs[:, i], model=model)
        if out is None:
            notes.append("newton failed")
            continue
        nu, h, x, it = out
        if not (0 < h <= h_max):
            continue
        res_h.append(h), res_o.append(nu - W), res_x.append(_unit_shapes(x[None])[0])
    h_arr, o_arr, x_arr = _one_per_mode(res_h, res_o, res_x, m, W)
    return h_arr, o_arr, x_arr, notes


def _unit_shapes(x):
    """Rows of ``x`` scaled to unit norm with their largest entry real and positive."""
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    big = x[np.arange(len(x)), np.argmax(np.abs(x), axis=1)]
    return x * np.exp(-1j * np.angle(big))[:, None]


def _one_per_mode(res_h, res_o, res_x, m, W):
    """Thresholds sorted by h, duplicates (two Newton runs on one root) dropped, NaN-padded to m."""
    order = np.argsort(res_h)
    h_out, o_out, x_out = [], [], []
    for j in order:
        if any(abs(res_h[j] - hh) < 1e-8 * hh and abs(res_o[j] - oo) < 1e-9 * W for hh, oo in zip(h_out, o_out)):
            continue
        h_out.append(res_h[j]), o_out.append(res_o[j]), x_out.append(res_x[j])
    h_arr = np.full(m, np.nan)
    o_arr = np.full(m, np.nan)
    x_arr = np.zeros((m, 2 * m), complex)
    n = min(m, len(h_out))
    h_arr[:n], o_arr[:n] = h_out[:n], o_out[:n]
    if n:
        x_arr[:n] = np.array(x_out[:n])
    return h_arr, o_arr, x_arr


# ------------------------------------------------------------------ fast chart (series)

SERIES_ORDER = 4
SERIES_TOL = 1e-13  # accepted truncation error of E, relative to |E| (2-norm)


def _threshold_newton_batch(ser_E, lam0, W, k, q, nu, h, x, maxit=40):
    """Bordered Newton in (x, nu, h) for F(i nu; h) x = 0, c^H x = 1, many problems at once.

    ``ser_E`` (P, J+1, m2, m2): series coefficients of E about ``lam0`` (P,) per problem;
    W, k (P,); nu, h (P,) real starts, x (P, m2) complex starts (c = x / |x|^2).
    F = lam I + Q - h q (lam/W)^k E(lam). Returns nu, h, x, converged (P,) bool.
    """
    P, m2 = x.shape
    I = np.eye(m2)
    Q = np.zeros((P, m2, m2), complex)
    idx = np.arange(0, m2, 2)
    Q[:, idx, idx] = Q[:, idx + 1, idx + 1] = q
    Q[:, idx, idx + 1] = W[:, None]
    Q[:, idx + 1, idx] = -W[:, None]
    c = x / np.sum(np.abs(x) ** 2, axis=1, keepdims=True)
    done = np.zeros(P, bool)
    act = np.arange(P)
    for _ in range(maxit):
        if not len(act):
            break
        lam = 1j * nu[act]
        d = (lam - lam0[act])[:, None, None]
        C = ser_E[act]
        E = C[:, -1].copy()
        dE = np.zeros_like(E)
        for j in range(C.shape[1] - 2, -1, -1):
            dE = dE * d + E
            E = E * d + C[:, j]
        kk, Wa, ha = k[act], W[act], h[act]
        lk = ((lam / Wa) ** kk)[:, None, None]
        dlk = np.where(kk > 0, kk * lam ** np.maximum(kk - 1, 0) / Wa**kk, 0)[:, None, None]
        F = lam[:, None, None] * I + Q[act] - ha[:, None, None] * q * lk * E
        Fnu = 1j * (I - ha[:, None, None] * q * (dlk * E + lk * dE))
        Fh = -q * lk * E
        xa = x[act]
        r = np.einsum("pij,pj->pi", F, xa)
        a = np.einsum("pij,pj->pi", Fnu, xa)
        b = np.einsum("pij,pj->pi", Fh, xa)
        ch = c[act].conj()
        g = np.sum(ch * xa, axis=1) - 1
        n = len(act)
        Jr = np.zeros((n, 2 * m2 + 2, 2 * m2 + 2))
        Jr[:, :m2, :m2], Jr[:, :m2, m2:2 * m2] = F.real, -F.imag
        Jr[:, m2:2 * m2, :m2], Jr[:, m2:2 * m2, m2:2 * m2] = F.imag, F.real
        Jr[:, :m2, -2], Jr[:, m2:2 * m2, -2] = a.real, a.imag
        Jr[:, :m2, -1], Jr[:, m2:2 * m2, -1] = b.real, b.imag
        Jr[:, -2, :m2], Jr[:, -2, m2:2 * m2] = ch.real, -ch.imag
        Jr[:, -1, :m2], Jr[:, -1, m2:2 * m2] = ch.imag, ch.real
        rhs = -np.concatenate([r.real, r.imag, g.real[:, None], g.imag[:, None]], axis=1)
        try:
            u = np.linalg.solve(Jr, rhs[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular Jacobian somewhere: solve one by one
            u = np.full_like(rhs, np.nan)
            for i in range(n):
                try:
                    u[i] = np.linalg.solve(Jr[i], rhs[i])
                except np.linalg.LinAlgError:
                    pass
        dx, dnu, dh = u[:, :m2] + 1j * u[:, m2:2 * m2], u[:, -2], u[:, -1]
        bad = ~np.isfinite(u).all(axis=1)
        # keep nu near W: a thermal mode never leaves the neighbourhood of iW by more than W/2
        scale = np.ones(n)
        far = np.abs(nu[act] + dnu - Wa) > 0.5 * Wa
        while np.any(far & ~bad):
            scale[far] *= 0.5
            far = (np.abs(nu[act] + scale * dnu - Wa) > 0.5 * Wa) & (scale > 1e-6)
        nu[act] += scale * dnu
        h[act] += scale * dh
        x[act] += scale[:, None] * dx
        conv = (np.abs(dnu) < 1e-12 * Wa) & (np.abs(dh) < 1e-9 * np.maximum(1.0, np.abs(h[act])))
        conv &= np.linalg.norm(dx, axis=1) < 1e-8 * np.linalg.norm(x[act], axis=1)
        done[act[conv]] = True
        act = act[~conv & ~bad]
    return nu, h, x, done


def _fast_chart_rows(system, speeds, mechs, names, q, h_max, progress=None):
    """Like :func:`_chart_rows`, with one series expansion of E(lam) about iW per speed.

    Every threshold is found by Newton's method on the series (order ``SERIES_ORDER``)
    and accepted when the estimated truncation error at the root is below
    ``SERIES_TOL`` |E|; otherwise the series is re-expanded about the root once, and
    if that is not enough either, that speed and mechanism go to the exact solver
    (:func:`thresholds_at`, one LU per evaluation).
    """
    m = len(names)
    m2 = 2 * m
    ns, na = len(speeds), len(mechs)
    H = np.full((ns, na, m), np.nan)
    O = np.full_like(H, np.nan)
    X = np.zeros(H.shape + (m2,), complex)
    notes = {}
    hs = [system.hotspot(nm) for nm in names]
    T = np.hstack([h.T for h in hs])
    S = np.vstack([h.S for h in hs])
    B = np.asarray(system.K_R @ T, complex)
    ops = operators(system)
    tabs = ops.table_values(speeds)
    coef = np.zeros((ns, SERIES_ORDER + 1, m2, m2), complex)
    ok = np.ones(ns, bool)
    nfact = 0
    for s, W in enumerate(speeds):
        try:
            coef[s] = expand(ops, W, 1j * W, B, S, SERIES_ORDER, [t[s] for t in tabs]).E
            nfact += 1
        except SolverError:
            ok[s] = False
        if progress is not None:
            progress(s + 1, ns)
    exact = {(s, a) for s in np.flatnonzero(~ok) for a in range(na)}
    # quasi-static start per speed and mechanism: gamma = 1/h from (iW I + Q)^-1 q i^k E0
    ks = np.array([mechanism_order(mc) for mc in mechs])
    good = np.flatnonzero(ok)
    A0 = np.zeros((len(good), m2, m2), complex)
    for j in range(0, m2, 2):
        A0[:, j, j] = A0[:, j + 1, j + 1] = 1j * speeds[good] + q
        A0[:, j, j + 1], A0[:, j + 1, j] = speeds[good], -speeds[good]
    prob_s, prob_a, nu0, h0, x0 = [], [], [], [], []
    for a, k in enumerate(ks):
        gam, vec = np.linalg.eig(np.linalg.solve(A0, q * (1j**k) * coef[good, 0]))
        top = np.argsort(-np.where(np.isfinite(gam) & (gam != 0), np.abs(gam), -1.0), axis=1)[:, :m]
        for r, s in enumerate(good):
            for i in top[r]:
                g = gam[r, i]
                if not np.isfinite(g) or g == 0 or g.real <= 0 or 1.0 / g.real > 10 * h_max:
                    continue
                prob_s.append(s), prob_a.append(a)
                nu0.append(speeds[s] + q * g.imag / g.real), h0.append(1.0 / g.real), x0.append(vec[r, :, i])
    ps, pa = np.array(prob_s, int), np.array(prob_a, int)
    nu, h, x = np.array(nu0, float), np.array(h0, float), np.array(x0, complex).reshape(-1, m2)
    Wp, kp = speeds[ps], ks[pa]
    ser, lam0 = coef[ps], 1j * Wp
    accepted = np.zeros(len(ps), bool)
    for attempt in range(2):
        todo = np.flatnonzero(~accepted)
        if not len(todo):
            break
        if attempt:  # re-expand about the (unconverged or inaccurate) roots
            keep = []
            for i in todo:
                try:
                    ser[i] = expand(ops, Wp[i], 1j * nu[i], B, S, SERIES_ORDER, [t[ps[i]] for t in tabs]).E
                    lam0[i] = 1j * nu[i]
                    nfact += 1
                    keep.append(i)
                except SolverError:
                    exact.add((ps[i], pa[i]))
            todo = np.array(keep, int)
            if not len(todo):
                break
        n1, h1, x1, conv = _threshold_newton_batch(ser[todo], lam0[todo], Wp[todo], kp[todo], q,
                                                   nu[todo].copy(), h[todo].copy(), x[todo].copy())
        tail, _ = tail_estimate(ser[todo], lam0[todo], 1j * n1)
        nu[todo], h[todo], x[todo] = n1, h1, x1
        accepted[todo] = conv & (tail < SERIES_TOL)
    exact |= {(ps[i], pa[i]) for i in np.flatnonzero(~accepted)}
    x = _unit_shapes(x)
    groups: dict = {}
    for i in np.flatnonzero(accepted & (h > 0) & (h <= h_max)).tolist():
        key = (int(ps[i]), int(pa[i]))
        if key not in exact:
            groups.setdefault(key, []).append(i)
    for (s, a), rows in groups.items():
        rows = sorted(rows, key=lambda i: h[i])
        if len(rows) > 1:
            H[s, a], O[s, a], X[s, a] = _one_per_mode(h[rows], nu[rows] - Wp[rows], x[rows], m, speeds[s])
        else:
            H[s, a, 0], O[s, a, 0], X[s, a, 0] = h[rows[0]], nu[rows[0]] - Wp[rows[0]], x[rows[0]]
    for s in sorted({s for s, _ in exact}):
        W = speeds[s]
        try:
            prob = ReducedProblem(system, W, names)
        except SolverError as err:
            notes[f"@{W:.6g}"] = str(err)
            continue
        for a in sorted(a for ss, a in exact if ss == s):
            try:
                H[s, a], O[s, a], X[s, a], _ = thresholds_at(prob, mechs[a], q, h_max)
            except SolverError as err:
                notes[f"{mechs[a]}@{W:.6g}"] = str(err)
        nfact += prob.factorizations
    return H.swapaxes(0, 1), O.swapaxes(0, 1), X.swapaxes(0, 1), nfact, notes, len(exact)


def _chart_rows(system, speeds, mechs, names, q, h_max, progress=None):
    m = len(names)
    H = np.full((len(speeds), len(mechs), m), np.nan)
    O = np.full_like(H, np.nan)
    X = np.zeros(H.shape + (2 * m,), complex)
    nfact, notes = 0, {}
    for s, W in enumerate(speeds):
        try:
            prob = ReducedProblem(system, W, names)
        except SolverError as err:
            notes[f"@{W:.6g}"] = str(err)
            continue
        for a, mech in enumerate(mechs):
            try:
                H[s, a], O[s, a], X[s, a], _ = thresholds_at(prob, mech, q, h_max)
            except SolverError as err:
                notes[f"{mech}@{W:.6g}"] = str(err)
        nfact += prob.factorizations
        if progress is not None:
            progress(s + 1, len(speeds))
    # (speed, mech, ...) -> (mech, speed, ...)
    return H.swapaxes(0, 1), O.swapaxes(0, 1), X.swapaxes(0, 1), nfact, notes, len(speeds) * len(mechs)


def stability_chart(
    system: RotorSystem,
    speeds,
    mechanisms=tuple(MECHANISMS),
    q: float = 1e-3,
    h_max: float = 1e4,
    hotspots=None,
    progress=None,
    workers: int = 1,
    method: str = "series",
) -> StabilityChart:
    """Threshold heat ratio h* against speed for each mechanism and thermal mode.

    Parameters
    ----------
    system : RotorSystem
    speeds : array_like
        Spin speeds, rad/s (> 0).
    mechanisms : sequence of str
        Any of "displacement", "velocity", "acceleration".
    q : float
        Shared dissipation rate, 1/s (thresholds depend on it only weakly).
    h_max : float
        Largest heat ratio searched; above it a mode counts as stable.
    hotspots : sequence of str, optional
        Active hot spots (default: all the machine declares).
    progress : callable(done, total), optional
    workers : int
        Processes to spread the speeds over (fork start method; 1 = in process).
    method : {"series", "exact"}
        "series" (default): one LU per speed, thresholds found on the series of E(lam)
        about iW (model/series.py) and accepted only where its estimated truncation
        error is below 1e-13 |E|, else found by the exact solver; "exact": the exact
        reduced solver throughout (one LU per evaluation). Both give the same
        thresholds to the Newton tolerances (nu to 1e-12 W, h to 1e-9 relative).

    Returns
    -------
    StabilityChart
    """
    speeds = np.atleast_1d(np.asarray(speeds, float))
    if np.any(~np.isfinite(speeds)) or np.any(speeds <= 0):
        bad = speeds[~np.isfinite(speeds) | (speeds <= 0)][0]
        raise ModelError(f"stability chart speed {bad} rad/s must be finite and > 0")
    mechs = tuple(mechanism_name(m) for m in mechanisms)
    names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
    m = len(names)
    if m == 0:
        raise ModelError(f"machine {system.name!r} declares no hot spots: no stability chart")
    rows = {"series": _fast_chart_rows, "exact": _chart_rows}.get(method)
    if rows is None:
        raise ModelError(f"unknown stability chart method {method!r}; use 'series' or 'exact'")
    workers = max(1, min(int(workers), len(speeds)))
    if workers > 1 and "fork" in mp.get_all_start_methods():
        chunks = np.array_split(np.arange(len(speeds)), workers)
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
            futs = [pool.submit(rows, system, speeds[c], mechs, names, q, h_max) for c in chunks]
            parts = []
            for f in futs:
                parts.append(f.result())
                if progress is not None:
                    progress(sum(p[0].shape[1] for p in parts), len(speeds))
        H, O, X = (np.concatenate([p[i] for p in parts], axis=1) for i in range(3))
    else:
        parts = [rows(system, speeds, mechs, names, q, h_max, progress)]
        H, O, X = parts[0][:3]
    return StabilityChart(
        speeds_rad_s=_ro(speeds),
        mechanisms=mechs,
        h_star=_ro(H),
        omega_rad_s=_ro(O),
        shapes=_ro(X),
        hotspots=tuple(names),
        q_per_s=float(q),
        h_max=float(h_max),
        machine=system.name,
        diagnostics={"method": f"reduced-newton-{method}", "factorizations": sum(p[3] for p in parts),
                     "failures": {k: v for p in parts for k, v in p[4].items()},
                     "exact_cases": sum(p[5] for p in parts)},
    )
