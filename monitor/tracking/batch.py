"""Offline spiral estimation: separable nonlinear least squares (variable projection).

Model of a spiral on the probes j = 1..n of one machine section (THEORY.md section 7)::

    z_j(t) = c_j + b_j exp(lambda (t - t0)),      lambda = alpha + i omega

written in the equivalent *kinematic* form used internally, which stays regular where
the vector only drifts along a line (lambda -> 0, c and b -> infinity)::

    z_j(t) = p_j + v_j phi(lambda, tau),   phi(lambda, tau) = (exp(lambda tau) - 1) / lambda,
    tau = max(t - t_on, 0),   c_j = p_j - v_j / lambda,   b_j = v_j / lambda.

``t_on`` is the onset: before it the vector sits still at p_j (a steady vector that
starts to turn, as when brushes go in; the steady part then pins the start point), and
without an onset ``t_on`` is the first sample. For a given lambda the p_j, v_j are
linear least squares, probe by probe; lambda is found by Gauss-Newton on the projected
(variable-projection) residual, Kaufman's Jacobian. The model is holomorphic in lambda,
so the 2 x 2 normal matrix of (alpha, omega) is a multiple of the identity and a
Gauss-Newton step is one complex division::

    d_lambda = sum w conj(D_perp) r / sum w |D_perp|^2,    D = v dphi/dlambda

(Golub & Pereyra 2003; Kaufman 1975). The same property gives var(alpha) = var(omega).
Standard errors come from the full complex Fisher matrix M = J^H W J of
(p_j, v_j, lambda) (covariance M^-1, E|d lambda|^2 = var(alpha) + var(omega)), mapped
to (c_j, b_j) by the delta method (holomorphic maps).

Starting values: a grid over omega (both directions, spacing pi / (2 T)) and growth per
turn between halving and doubling, the best few refined by Gauss-Newton.

>>> import numpy as np
>>> t = np.arange(0.0, 3600.0, 10.0)
>>> z = 40 + 10 * np.exp((0.0 + 2j * np.pi / 1800) * t)
>>> fit = fit_spiral(t, z[:, None] + 0.1 * np.random.default_rng(1).standard_normal(t.size)[:, None])
>>> fit.direction, round(fit.period_s)
('forward', 1800)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import gammaincc

from spiralwatch_errors import ModelError

from .projection import _Problem, _clip, _fisher_cov, _gauss_newton, dphi, phi  # noqa: F401 (phi, dphi public here)

__all__ = ["BatchFit", "DriftFit", "WindowFit", "fit_drift", "fit_spiral", "fit_window", "lambda_grid",
           "noise_sigma", "phi", "dphi", "profile_onset", "refine_onset", "reframe", "screen"]

LN2 = math.log(2.0)
_SCREEN_CELLS = 16384  # lambdas x cells per rss_many call in screen


def _ro(a):
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------- noise


def noise_sigma(t, z) -> np.ndarray:
    """Robust complex noise standard deviation per probe from second differences, um.

    For three consecutive samples the residual of linear interpolation,
    e = z_k - (a z_{k-1} + b z_{k+1}) (a + b = 1), has variance sigma^2 (1 + a^2 + b^2)
    and is blind to a constant or a linear drift. For circular Gaussian noise |e|^2 /
    (1 + a^2 + b^2) is exponential with mean sigma^2, so sigma^2 = median / ln 2; the median
    ignores outliers and steps.

    Parameters
    ----------
    t : array (N,), s
    z : array (N,) or (N, n) complex, NaN where a probe has no sample

    Returns
    -------
    ndarray (n,), NaN where a probe has fewer than 3 samples.
    """
    t = np.asarray(t, float)
    Z = np.asarray(z, complex)
    if Z.ndim == 1:
        Z = Z[:, None]
    out = np.full(Z.shape[1], np.nan)
    for j in range(Z.shape[1]):
        ok = np.isfinite(Z[:, j])
        tj, zj = t[ok], Z[ok, j]
        if tj.size < 3:
            continue
        h1, h2 = tj[1:-1] - tj[:-2], tj[2:] - tj[1:-1]
        good = (h1 > 0) & (h2 > 0)
        a = np.where(good, h2 / np.where(good, h1 + h2, 1.0), 0.5)
        e = zj[1:-1] - (a * zj[:-2] + (1 - a) * zj[2:])
        u = np.abs(e[good]) ** 2 / (1 + a[good] ** 2 + (1 - a[good]) ** 2)
        if u.size:
            out[j] = math.sqrt(float(np.median(u)) / LN2)
    return out


# --------------------------------------------------------------------------- window fit (core)


@dataclass(frozen=True, eq=False)
class WindowFit:
    """Least-squares fit of the kinematic spiral model to cells (times x probes).

    Attributes
    ----------
    lam : complex
        alpha + i omega, 1/s.
    onset : float
        t_on, s.
    t_ref : float
        Time p and v refer to (the onset, or another time after :func:`reframe`), s.
    p, v : ndarray complex (n,)
        Position (um) and velocity (um/s) at t_ref; v = 0 for a probe without data after
        the onset (``active`` False).
    active : ndarray bool (n,)
    cov : ndarray complex (m, m)
        Complex covariance E[d theta d theta^H] of theta = (p_j, v_j for active j, lambda),
        after the inflation below; ``index`` maps it.
    rss : float
        Weighted residual sum of squares (sum w |r|^2, w = n / sigma^2).
    n_cells : int
    chi2_red : float
        rss / (n_cells - n_params), complex degrees of freedom.
    block_chi2_red : float
        The same for residual means over time blocks: large when the misfit is slow
        (a wandering vector, a line oscillation, an unmodelled event).
    inflation : float
        Factor applied to ``cov`` (>= 1: the significant one of the two chi2 above).
    misfit_ratio : float
        Slow misfit power over the mean rotating power |b exp(lambda tau)|^2.
    misfit_um2 : ndarray (n,)
        Slow misfit power per probe (block means, less their noise), um^2.
    d_x : ndarray complex (q, n) or None
        Coefficients of the nuisance columns X (a speed basis), um per unit of x_q.
    iterations : int
    converged : bool
    """

    lam: complex
    onset: float
    t_ref: float
    p: np.ndarray
    v: np.ndarray
    active: np.ndarray
    cov: np.ndarray
    index: dict
    rss: float
    n_cells: int
    chi2_red: float
    block_chi2_red: float
    inflation: float
    misfit_ratio: float
    misfit_um2: np.ndarray
    iterations: int
    converged: bool
    d_x: np.ndarray | None = None

    @property
    def var_lambda(self) -> float:
        """E|d lambda|^2 = var(alpha) + var(omega), 1/s^2."""
        return float(self.cov[-1, -1].real)

    @property
    def std_omega(self) -> float:
        return math.sqrt(max(self.var_lambda, 0.0) / 2.0)

    def centre_rotating(self):
        """(c, b, cov_c, cov_b): centre and rotating part at the onset, complex variances."""
        lam = self.lam
        n = self.p.size
        c = np.full(n, np.nan + 0j)
        b = np.full(n, np.nan + 0j)
        vc = np.full(n, np.inf)
        vb = np.full(n, np.inf)
        if lam == 0:
            return c, b, vc, vb
        il = self.index["lam"]
        for j in range(n):
            if j not in self.index["p"]:
                continue  # no data for this probe
            if not self.active[j]:
                c[j], vc[j] = self.p[j], self.cov[self.index["p"][j], self.index["p"][j]].real
                b[j], vb[j] = 0.0, 0.0
                continue
            ip, iv = self.index["p"][j], self.index["v"][j]
            b[j] = self.v[j] / lam
            c[j] = self.p[j] - b[j]
            g_b = np.zeros(self.cov.shape[0], complex)
            g_b[iv], g_b[il] = 1 / lam, -self.v[j] / lam**2
            g_c = -g_b
            g_c[ip] = 1.0
            vb[j] = float(np.real(g_b @ self.cov @ g_b.conj()))
            vc[j] = float(np.real(g_c @ self.cov @ g_c.conj()))
        return c, b, vc, vb


def lambda_grid(span_s, omega_max, omega_min=0.0, n_max=400):
    """Starting values of lambda for a window of ``span_s`` seconds.

    omega from -omega_max to omega_max with spacing pi / (2 span) (at most about n_max / 3
    values, always including 0 and the largest rates), alpha at each omega for growth per
    turn of 1/2, 1 and 2; at omega = 0, exponential drifts with time constants span / 3,
    span and -span.
    """
    span_s = max(float(span_s), 1e-9)
    d = math.pi / (2 * span_s)
    k = int(min(max(omega_max / d, 2), n_max // 6))
    om = np.linspace(omega_min if omega_min > 0 else omega_max / k, omega_max, k)
    out = [0j, complex(-3 / span_s, 0), complex(-1 / span_s, 0), complex(1 / span_s, 0)]
    for w in om:
        a = LN2 * w / (2 * math.pi)
        for s in (1.0, -1.0):
            out += [complex(0.0, s * w), complex(a, s * w), complex(-a, s * w)]
    return np.array(out)


def fit_window(T, Z, W, *, onset, starts, bounds, n_blocks=16, p_significant=0.01, max_iter=25, X=None) -> WindowFit:
    """Fit the kinematic spiral model to cells (rows = time bins, columns = probes).

    Parameters
    ----------
    T : ndarray (K, n)
        Cell times, s (any finite value where W = 0).
    Z : ndarray complex (K, n)
        Cell values, um (0 where W = 0).
    W : ndarray (K, n)
        Weights n_kj / sigma_j^2 (1/um^2), 0 for an empty cell.
    onset : float
        t_on, s.
    starts : sequence of complex
        Starting values of lambda; all are refined, the best kept.
    bounds : (alpha_min, alpha_max, omega_max) or (alpha_max, omega_max)
        Box for lambda, 1/s and rad/s (the 2-tuple is symmetric in alpha).
    X : ndarray (K, q) or None
        Real nuisance columns, one value per row (a speed basis,
        :mod:`monitor.tracking.speedterm`), profiled out exactly (:mod:`.projection`).

    Returns
    -------
    WindowFit
    """
    return _fit_candidate(T, Z, W, onset=onset, starts=starts, bounds=bounds, n_blocks=n_blocks,
                          p_significant=p_significant, max_iter=max_iter, X=X).fit()


def _fit_candidate(T, Z, W, *, onset, starts, bounds, n_blocks=16, p_significant=0.01, max_iter=25, X=None, base=None):
    """The Gauss-Newton part of :func:`fit_window`: a :class:`_Candidate` whose ``rss`` and
    ``lam`` are known, its adequacy (``inflation``) and the whole :class:`WindowFit`
    (``fit()``) computed when asked (an onset search compares many candidates by their RSS
    and keeps one). ``base``: a :class:`_Problem` of the same cells (and X) at another
    onset, to reuse."""
    pr = _Problem(T, Z, W, onset, X=X) if base is None else base.at_onset(onset)
    best = None
    total_it = 0
    for lam0 in starts:
        s, it, conv = _gauss_newton(pr, lam0, bounds, max_iter=max_iter)
        total_it += it
        if best is None or s["rss"] < best[0]["rss"]:
            best = (s, conv)
    return _Candidate(pr, best[0], best[1], total_it, T, W, onset, n_blocks, p_significant)


class _Candidate:
    """A window fit by its Gauss-Newton solve; the rest of :func:`fit_window` on demand,
    with exactly its arithmetic."""

    def __init__(self, pr, s, converged, iterations, T, W, onset, n_blocks, p_significant):
        self.pr, self.s, self.converged, self.iterations = pr, s, converged, iterations
        self.T, self.W, self.onset = T, W, float(onset)
        self.n_blocks, self.p_significant = n_blocks, p_significant
        self.rss, self.lam = s["rss"], complex(s["lam"])
        self._adq = None
        self._fit = None

    def _adequacy(self):
        """Cell chi2 and slow (block) chi2, and the inflation they give."""
        if self._adq is None:
            pr, s, W = self.pr, self.s, self.W
            rss = s["rss"]
            a, active = s["a"], s["active"]
            res = pr.residual(s)
            n_cells = int((W > 0).sum())
            has = a > 0  # the parameters of _fisher_cov: p_j for a probe with cells, v_j if active, lambda
            n_p = int(has.sum())
            m = n_p + int((has & active).sum()) + 1
            n_par = m + (0 if pr.X is None else pr.X.shape[1] * n_p)
            chi2_red = rss / max(n_cells - n_par, 1)
            bchi, nterm, rbar, Wb = block_chi2(self.T, res, W, self.n_blocks)
            b_dof = max(nterm - n_par, 1)
            block_red = bchi / b_dof
            inflation = 1.0
            if n_cells > n_par and gammaincc(max(n_cells - n_par, 1), rss) < self.p_significant:
                inflation = max(inflation, chi2_red)
            if gammaincc(b_dof, bchi) < self.p_significant:
                inflation = max(inflation, block_red)
            self._adq = (n_cells, m, chi2_red, rbar, Wb, block_red, inflation)
        return self._adq

    @property
    def inflation(self) -> float:
        return float(self._adequacy()[6])

    def fit(self) -> WindowFit:
        if self._fit is not None:
            return self._fit
        pr, s, W = self.pr, self.s, self.W
        tau = pr.tau
        lam, v, rss, active = s["lam"], s["v"], s["rss"], s["active"]
        p = s["p"] + pr.zc
        n = W.shape[1]
        cov, idx_p, idx_v, il, m = _fisher_cov(s, n)
        n_cells, _, chi2_red, rbar, Wb, block_red, inflation = self._adequacy()
        okb = Wb > 0
        cov = cov * inflation
        # slow misfit power (um^2) against the rotating power (um^2)
        with np.errstate(divide="ignore", invalid="ignore"):
            sig2 = np.where(okb, 1.0 / np.where(okb, Wb, 1.0), 0.0)  # variance of a block mean, um^2 x (1/n)
            mis = np.where(okb, np.maximum(np.abs(rbar) ** 2 - sig2, 0.0), 0.0)
            cnt = np.maximum(okb.sum(0), 1)
            mis_j = mis.sum(0) / cnt
            if lam != 0:
                rot = np.abs(v / lam) ** 2 * np.where(W > 0, np.abs(np.exp(2 * lam.real * tau)), 0.0)
                rot_j = rot.sum(0) / np.maximum((W > 0).sum(0), 1)
            else:
                rot_j = np.full(n, np.inf)
            ratio = float(mis_j[active].sum() / rot_j[active].sum()) if active.any() else math.inf
        if not math.isfinite(ratio):
            ratio = 0.0 if lam == 0 else math.inf
        self._fit = WindowFit(lam=complex(lam), onset=self.onset, t_ref=self.onset, p=p.astype(complex),
                              v=v.astype(complex), active=active.astype(bool), cov=cov,
                              index={"p": idx_p, "v": idx_v, "lam": il}, rss=rss, n_cells=n_cells,
                              chi2_red=float(chi2_red), block_chi2_red=float(block_red), inflation=float(inflation),
                              misfit_ratio=ratio, misfit_um2=mis_j, iterations=self.iterations,
                              converged=bool(self.converged), d_x=pr.nuisance(s))
        return self._fit


def reframe(T, Z, W, fit: WindowFit, t_ref: float, X=None) -> WindowFit:
    """The same fit with p, v and the covariance referred to ``t_ref`` (s).

    The Fisher matrix is rebuilt in the new parameters (p_j(t_ref), v_j(t_ref), lambda)
    instead of mapping the covariance from the onset: after many time constants the map
    exp(lambda (t_ref - t_on)) is huge and the mapped covariance would be cancellation.
    """
    shift = max(t_ref - fit.onset, 0.0)
    pr = _Problem(T, Z, W, fit.onset, shift=shift, X=X)
    s = pr.solve(fit.lam, grad=True)
    cov, idx_p, idx_v, il, m = _fisher_cov(s, Z.shape[1])
    return replace(fit, t_ref=float(fit.onset + shift), p=(s["p"] + pr.zc).astype(complex),
                   v=s["v"].astype(complex), active=s["active"].astype(bool), cov=cov * fit.inflation,
                   index={"p": idx_p, "v": idx_v, "lam": il})


def screen(grid, T, Z, W, onset, n_best=2, X=None, base=None):
    """The ``n_best`` values of ``grid`` with the lowest RSS of the linear solve (no iterations)."""
    pr = _Problem(T, Z, W, onset, X=X) if base is None else base.at_onset(onset)
    grid = np.asarray(grid)
    # a few lambdas at a time: rss_many's (lambdas x cells) temporaries then stay in the CPU
    # cache (twice as fast on long grids); every lambda's RSS is computed exactly as in one pass
    step = max(1, _SCREEN_CELLS // max(pr.W.size, 1))
    rss = np.concatenate([pr.rss_many(grid[i:i + step]) for i in range(0, len(grid), step)]) if len(grid) else \
        pr.rss_many(grid)
    return list(grid[np.argsort(rss)[:n_best]])


def profile_onset(T, Z, W, candidates, *, starts, bounds, grid=None, n_grid_best=2, refine=5, **kw) -> WindowFit:
    """Best onset among ``candidates`` (s), refined by golden-section search on the RSS.

    The first candidate is fitted from ``starts``, the others from the best lambda found
    so far; with a ``grid`` of lambdas each also from the grid's ``n_grid_best`` best
    values for its onset.
    """
    cand = np.unique(np.asarray(candidates, float))
    kw["base"] = _Problem(T, Z, W, float(cand[0]), X=kw.get("X"))  # the cells, set up once
    fits = []
    best = None
    for tc in cand:
        # the first candidate starts from all ``starts``; the others from the best lambda so far
        st = list(starts) if best is None else [best.lam]
        if grid is not None:
            st += screen(grid, T, Z, W, tc, n_grid_best, X=kw.get("X"), base=kw["base"])
        ft = _fit_candidate(T, Z, W, onset=tc, starts=st, bounds=bounds, **kw)
        fits.append(ft)
        if best is None or ft.rss < best.rss:
            best = ft
    i = int(np.argmin([f.rss for f in fits]))
    if refine and cand.size > 1:
        lo = cand[max(i - 1, 0)]
        hi = cand[min(i + 1, cand.size - 1)]
        g = (math.sqrt(5) - 1) / 2
        x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
        f1 = _fit_candidate(T, Z, W, onset=x1, starts=[best.lam], bounds=bounds, **kw)
        f2 = _fit_candidate(T, Z, W, onset=x2, starts=[best.lam], bounds=bounds, **kw)
        for _ in range(refine):
            if f1.rss < f2.rss:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - g * (hi - lo)
                f1 = _fit_candidate(T, Z, W, onset=x1, starts=[f2.lam], bounds=bounds, **kw)
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + g * (hi - lo)
                f2 = _fit_candidate(T, Z, W, onset=x2, starts=[f1.lam], bounds=bounds, **kw)
        for ft in (f1, f2):
            if ft.rss < best.rss:
                best = ft
    return best.fit()


def refine_onset(T, Z, W, onset, h, *, starts, bounds, lo, hi, h_min=0.0, **kw):
    """One parabolic step of the onset: fits at onset - h, onset, onset + h and at the
    vertex of the parabola through their RSS (kept within [lo, hi]).

    Returns (best fit, new step): the step halves when the centre stays best and follows
    the move otherwise, so that repeated calls (one per refit) converge on the onset.
    Below ``h_min`` only the onset itself is fitted and the step grows by 1.5 (the onset is
    checked again a few calls later, with more data).
    """
    if h < h_min:
        return fit_window(T, Z, W, onset=float(min(max(onset, lo), hi)), starts=starts, bounds=bounds, **kw), 1.5 * h
    pts = {}
    kw["base"] = _Problem(T, Z, W, float(onset), X=kw.get("X"))  # the cells, set up once

    def at(x):
        x = float(min(max(x, lo), hi))
        if x not in pts:
            st = list(starts) if not pts else [min(pts.values(), key=lambda f: f.rss).lam]
            pts[x] = _fit_candidate(T, Z, W, onset=x, starts=st, bounds=bounds, **kw)
        return pts[x]

    c = at(onset)
    m, p = at(onset - h), at(onset + h)
    r_m, r_c, r_p = m.rss, c.rss, p.rss
    curv = r_m - 2 * r_c + r_p
    if curv > 0:
        d = 0.5 * h * (r_m - r_p) / curv
        at(onset + max(min(d, 2 * h), -2 * h))
    best = min(pts.values(), key=lambda f: f.rss)
    move = abs(best.onset - onset)
    h_new = max(0.5 * h, move) if move > 0.05 * h else 0.5 * h
    return best.fit(), h_new


@dataclass(frozen=True, eq=False)
class DriftFit:
    """Straight-line drift z_j = p_j + v_j (t - t_ref) (lambda = 0), per probe.

    ``cov_pv`` (n, 2, 2) is the complex covariance of (p_j, v_j); ``p_motion`` the
    probability of a velocity this large without motion (chi2 of v over the probes);
    ``p_block`` that of the slow residual (time blocks) without curvature or wander.
    """

    t_ref: float
    p: np.ndarray
    v: np.ndarray
    cov_pv: np.ndarray
    active: np.ndarray
    p_motion: float
    p_block: float
    block_chi2_red: float


def block_chi2(T, res, W, n_blocks=16):
    """(chi2, n_terms, block means, block weights) of residual means over time blocks.

    Rows (time bins) are split into ``n_blocks`` contiguous blocks of equal counts; under
    the model each block mean of a probe, weighted, is CN(0, 1/sum w), so the sum of
    |mean|^2 sum w is Gamma(n_terms) less the fitted parameters.
    """
    K = T.shape[0]
    nb = max(1, min(n_blocks, K))
    starts = (np.arange(nb) * K) // nb
    Wb = np.add.reduceat(W, starts, axis=0)
    Rb = np.add.reduceat(W * res, starts, axis=0)
    okb = Wb > 0
    rbar = np.where(okb, Rb / np.where(okb, Wb, 1.0), 0.0)
    return float((np.abs(rbar) ** 2 * Wb)[okb].sum()), int(okb.sum()), rbar, Wb


def fit_drift(T, Z, W, t_ref, n_blocks=16) -> DriftFit:
    """Weighted straight-line fit per probe, with the motion and slow-misfit tests."""
    tau = np.where(W > 0, T - t_ref, 0.0)
    a = W.sum(0)
    b1 = (W * tau).sum(0)
    d = (W * tau * tau).sum(0)
    r1 = (W * Z).sum(0)
    r2 = (W * tau * Z).sum(0)
    det = a * d - b1 * b1
    active = (det > 1e-9 * np.maximum(a * d, 1e-300)) & (a > 0)
    sdet = np.where(active, det, 1.0)
    p = np.where(active, (d * r1 - b1 * r2) / sdet, r1 / np.where(a > 0, a, 1.0))
    v = np.where(active, (a * r2 - b1 * r1) / sdet, 0.0)
    n = Z.shape[1]
    cov = np.zeros((n, 2, 2))
    cov[:, 0, 0] = np.where(active, d / sdet, 1.0 / np.where(a > 0, a, 1e-300))
    cov[:, 0, 1] = cov[:, 1, 0] = np.where(active, -b1 / sdet, 0.0)
    cov[:, 1, 1] = np.where(active, a / sdet, np.inf)
    res = np.where(W > 0, Z - p - v * tau, 0.0)
    k = int(active.sum())
    chi_v = float((np.abs(v[active]) ** 2 / cov[active, 1, 1]).sum()) if k else 0.0
    p_motion = float(gammaincc(k, chi_v)) if k else 1.0
    bchi, nterm, _, _ = block_chi2(T, res, W, n_blocks)
    dof = max(nterm - 2 * k - (n - k), 1)
    return DriftFit(t_ref=float(t_ref), p=p.astype(complex), v=v.astype(complex), cov_pv=cov, active=active,
                    p_motion=p_motion, p_block=float(gammaincc(dof, bchi)), block_chi2_red=bchi / dof)


# --------------------------------------------------------------------------- public batch fit


@dataclass(frozen=True)
class BatchFit:
    """Spiral fitted to a whole recording (one steady-speed segment).

    z_j(t) = c_j + b_j exp((alpha + i omega)(t - t0)). Complex standard deviations are
    sqrt(E|d|^2) (both components together), um.

    Attributes
    ----------
    t0 : float
        Reference time of b (the onset when one was fitted), s.
    centre_um, b_um : ndarray complex (n,)
    centre_std_um, b_std_um : ndarray (n,)
    alpha_per_s, alpha_std : float
        1/s.
    omega_rad_s, omega_std : float
        rad/s; > 0 is a forward spiral (phase lag decreasing).
    period_s : float
        2 pi / |omega| (inf for omega = 0).
    period_interval_s : tuple
        95 % interval of the period from omega +- 1.96 std (inf where it includes 0).
    direction : str
        "forward" or "backward".
    growth_per_turn : float
        exp(2 pi alpha / |omega|).
    sigma_um : ndarray (n,)
        Noise per probe (robust second differences), um.
    residual_sigma_um : ndarray (n,)
        RMS residual per probe, um.
    n_samples : int
    chi2_red : float
        Residual chi2 per degree of freedom with ``sigma_um``.
    onset_s : float or None
        Fitted onset of a steady-then-turning record (``onset="auto"``), s.
    diagnostics : dict
        method, iterations, converged, starts, inflation, misfit_ratio, block_chi2_red.
    """

    t0: float
    centre_um: np.ndarray
    centre_std_um: np.ndarray
    b_um: np.ndarray
    b_std_um: np.ndarray
    alpha_per_s: float
    alpha_std: float
    omega_rad_s: float
    omega_std: float
    period_s: float
    period_interval_s: tuple
    direction: str
    growth_per_turn: float
    sigma_um: np.ndarray
    residual_sigma_um: np.ndarray
    n_samples: int
    chi2_red: float
    onset_s: float | None = None
    diagnostics: dict = field(default_factory=dict)

    def model(self, t) -> np.ndarray:
        """Fitted z (N, n) at times t (s); constant at the start point before an onset."""
        tau = np.asarray(t, float)[:, None] - self.t0
        if self.onset_s is not None:
            tau = np.maximum(tau, 0.0)
        return self.centre_um[None, :] + self.b_um[None, :] * np.exp(complex(self.alpha_per_s, self.omega_rad_s) * tau)

    def to_dict(self) -> dict:
        cx = lambda a: [[float(x.real), float(x.imag)] for x in a]  # noqa: E731
        return {"t0": self.t0, "centre_um": cx(self.centre_um), "centre_std_um": self.centre_std_um.tolist(),
                "b_um": cx(self.b_um), "b_std_um": self.b_std_um.tolist(), "alpha_per_s": self.alpha_per_s,
                "alpha_std": self.alpha_std, "omega_rad_s": self.omega_rad_s, "omega_std": self.omega_std,
                "period_s": self.period_s, "period_interval_s": list(self.period_interval_s),
                "direction": self.direction, "growth_per_turn": self.growth_per_turn,
                "sigma_um": self.sigma_um.tolist(), "residual_sigma_um": self.residual_sigma_um.tolist(),
                "n_samples": self.n_samples, "chi2_red": self.chi2_red, "onset_s": self.onset_s,
                "diagnostics": dict(self.diagnostics)}


def period_interval(omega, std, z=1.96):
    lo_w, hi_w = abs(omega) - z * std, abs(omega) + z * std
    lo = 2 * math.pi / hi_w if hi_w > 0 else math.inf
    hi = 2 * math.pi / lo_w if lo_w > 0 else math.inf
    return (lo, hi)


def fit_spiral(t, z, t0=None, *, sigma=None, onset=None, omega_max=None, alpha_max=None) -> BatchFit:
    """Fit z_j(t) = c_j + b_j exp((alpha + i omega)(t - t0)) to a whole recording.

    Parameters
    ----------
    t : array (N,)
        Sample times, s (any order; irregular spacing is fine).
    z : array (N,) or (N, n) complex
        1x phasors, um (:attr:`monitor.io.records.Sample.z`); NaN where a probe has no sample.
    t0 : float, optional
        Reference time of b (default: the first sample, or the onset).
    sigma : float or array (n,), optional
        Complex noise std per probe, um; default :func:`noise_sigma`.
    onset : None, float or "auto"
        None: the spiral runs through the whole record. A time: the vector is steady before
        it. "auto": fit that onset time too (profile over candidate times).
    omega_max : float, optional
        Largest |omega| searched, rad/s (default: 8 samples per turn of the median sample
        spacing, at most 2 pi / 300 s).
    alpha_max : float, optional
        Largest |alpha|, 1/s (default omega_max).

    Returns
    -------
    BatchFit
    """
    t = np.asarray(t, float)
    Z = np.asarray(z, complex)
    if Z.ndim == 1:
        Z = Z[:, None]
    if t.ndim != 1 or Z.shape[0] != t.size:
        raise ModelError(f"fit_spiral: t has shape {t.shape} and z {Z.shape}; z must be (len(t),) or (len(t), n)")
    order = np.argsort(t, kind="stable")
    t, Z = t[order], Z[order]
    ok = np.isfinite(Z)
    if ok.sum(0).min() < 3:
        raise ModelError(f"fit_spiral: every probe needs >= 3 samples, got {ok.sum(0).tolist()}")
    if sigma is None:
        sig = noise_sigma(t, np.where(ok, Z, np.nan))
        sig = np.where(np.isfinite(sig) & (sig > 0), sig, np.nanmax(np.append(sig, 1e-3)))
    else:
        sig = np.broadcast_to(np.asarray(sigma, float), (Z.shape[1],)).copy()
        if np.any(~(sig > 0)):
            raise ModelError(f"fit_spiral: sigma={sig.tolist()} um must be > 0")
    W = np.where(ok, 1.0 / sig[None, :] ** 2, 0.0)
    Zc = np.where(ok, Z, 0.0)
    T = np.broadcast_to(t[:, None], Z.shape).copy()
    span = float(t[-1] - t[0])
    if omega_max is None:
        dt_med = float(np.median(np.diff(t))) if t.size > 1 else 1.0
        omega_max = min(2 * math.pi / (8 * max(dt_med, 1e-9)), 2 * math.pi / 300.0)
    alpha_max = float(omega_max if alpha_max is None else alpha_max)
    bounds = (alpha_max, float(omega_max))
    # growing windows (1/32, 1/16, ... of the record): the grid of starting values is only
    # needed on the first, short window, where the RSS valley in omega is wide; each longer
    # window starts from the previous lambda (its error is far inside the narrower valley)
    n_stage = max(0, min(5, int(math.log2(max(t.size / 64, 1.0)))))
    lam_prev = None
    n_starts = 0
    for k in range(n_stage, -1, -1):
        sel = t <= t[0] + span / 2**k
        s_T, s_Z, s_W = T[sel], Zc[sel], W[sel]
        starts = [] if lam_prev is None else [lam_prev]
        if lam_prev is None or k == n_stage:
            grid = lambda_grid(max(span / 2**k, 1e-9), omega_max)
            starts += screen(grid, s_T, s_Z, s_W, float(t[0]), 4)
        n_starts += len(starts)
        if k > 0:
            lam_prev = fit_window(s_T, s_Z, s_W, onset=float(t[0]), starts=starts, bounds=bounds).lam
    if onset is None:
        fit = fit_window(T, Zc, W, onset=float(t[0]), starts=starts, bounds=bounds)
    elif isinstance(onset, str):
        if onset != "auto":
            raise ModelError(f"fit_spiral: onset={onset!r} must be None, a time in s or 'auto'")
        grid = lambda_grid(span, omega_max)
        starts = starts + screen(grid, T, Zc, W, float(t[0]), 3)
        cand = t[0] + span * np.linspace(0.0, 0.9, 19)
        fit = profile_onset(T, Zc, W, cand, starts=starts, bounds=bounds)
    else:
        fit = fit_window(T, Zc, W, onset=float(onset), starts=starts, bounds=bounds)
    c, b, vc, vb = fit.centre_rotating()
    ref = fit.onset if t0 is None else float(t0)
    shift = np.exp(fit.lam * (ref - fit.onset))  # b at the requested reference time
    b = b * shift
    vb = vb * abs(shift) ** 2
    sd = fit.std_omega
    lam = fit.lam
    res = np.where(ok, Z - (fit.p[None, :] + fit.v[None, :] * phi(lam, np.maximum(T - fit.onset, 0.0))), 0.0)
    rsig = np.sqrt((np.abs(res) ** 2).sum(0) / np.maximum(ok.sum(0), 1))
    om = lam.imag
    return BatchFit(
        t0=ref, centre_um=_ro(c), centre_std_um=_ro(np.sqrt(vc)), b_um=_ro(b), b_std_um=_ro(np.sqrt(vb)),
        alpha_per_s=float(lam.real), alpha_std=sd, omega_rad_s=float(om), omega_std=sd,
        period_s=2 * math.pi / abs(om) if om else math.inf, period_interval_s=period_interval(om, sd),
        direction="forward" if om > 0 else "backward",
        growth_per_turn=math.exp(2 * math.pi * lam.real / abs(om)) if om else math.nan,
        sigma_um=_ro(sig), residual_sigma_um=_ro(rsig), n_samples=int(ok.sum()), chi2_red=fit.chi2_red,
        onset_s=fit.onset if onset is not None else None,
        diagnostics={"method": "variable projection, Kaufman Gauss-Newton from a grid", "iterations": fit.iterations,
                     "converged": fit.converged, "starts": n_starts, "inflation": fit.inflation,
                     "misfit_ratio": fit.misfit_ratio, "block_chi2_red": fit.block_chi2_red})
