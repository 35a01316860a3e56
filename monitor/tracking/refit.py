"""Stage: the refit scheduler (when to refit the regime's rows, the refit, the filter's restart).

An EKF is a one-pass Gauss-Newton: errors made while it was linearised at a poor early
estimate stay in the estimate. The tracker therefore keeps the bins of the current regime
(:mod:`monitor.tracking.window`) and refits them with separable least squares
(:mod:`monitor.tracking.batch`, onset profiled) on a geometric schedule of the regime's
bins, at departures and when a confirmed spiral's end becomes decidable, then restarts
the EKF from the fit (:func:`restart_from_fit`, :func:`restart_from_drift`).
docs/tracker.md ("Refits") gives the rules.
"""

from __future__ import annotations

import bisect
import cmath
import math

import numpy as np

from .batch import fit_drift, fit_window, lambda_grid, profile_onset, refine_onset, reframe, screen
from .ekf import _dphi1, _phi1, _psd, _real_cov
from .speedterm import SpeedTerm
from .states import CONFIRMED, STEADY, SUSPECTED

_TINY_VAR = 1e-30  # variance of a frozen lambda (a steady vector): lambda is not estimated


class RefitScheduler:
    """Decides when the regime's rows are refitted, refits them and restarts the filter from the fit.

    :meth:`refit_due` decides from the regime record's schedule (rows at the last refit,
    the onset, the time of the last refit), the window's row times, the regime's bins and
    the state machine's state and confirmed period. :meth:`refit` fits the rows
    (straight-line drift; the spiral model H1 and its omega = 0 twin H0 with the onset
    profiled), writes the result into the regime record (motion, lambda, onset, misfit,
    the likelihood-ratio z, the slow misfit that widens the gate), restarts the filter from
    the fit, and asks the change test to check the probes' directions; a vector that came
    to rest starts a new regime (:meth:`settled`).

    Parameters
    ----------
    config : TrackerConfig
    regimes : :class:`~monitor.tracking.regime.Regimes`
        The regime record, its rows (:meth:`~monitor.tracking.regime.Regimes.window_arrays`,
        ``speed_columns``) and new regimes.
    window : :class:`~monitor.tracking.window.Window`
        Row times (read only).
    filt : :class:`~monitor.tracking.filtering.Filter`
        Bin count, lambda of the running filter; its x and P are restarted from the fit
        (:meth:`~monitor.tracking.filtering.Filter.restart`).
    states : :class:`~monitor.tracking.states.StateMachine`
        State, thresholds and confirmed period (read only).
    change : :class:`~monitor.tracking.change.ChangeTest`
        The probes' directions after a moving refit.
    sigma2 : callable j -> float
        Complex noise variance of probe j, um^2.
    noise_ready : callable () -> bool
        Whether the tests may run (the noise is known).
    count : callable name -> None
        Increments a tracker counter (``refits``).

    State: ``spd``, the speed term of the last refit
    (:class:`~monitor.tracking.speedterm.SpeedTerm`, checkpointed), and within one bin the
    last moving refit's (fit, T, Z, W, X) in ``fit_cache`` (transient, handed to the change
    test by :meth:`take_fit`). The schedule itself (``rows_at_refit``, ``refit_bin``,
    ``refit_t``, ``post_at_refit``, ``search``, ``hints``, the onset steps) is kept in the
    regime record, since it starts afresh with each regime.
    """

    def __init__(self, config, regimes, window, filt, states, change, sigma2, noise_ready, count):
        self.config = config
        self.regimes = regimes
        self.win = window
        self.filt = filt
        self.sm = states
        self.change = change
        self.sigma2 = sigma2
        self.noise_ready = noise_ready
        self.count = count
        self.bin_s = config.bin
        self.spd = SpeedTerm()  # the vector's dependence on the speed (last refit), per segment
        self.fit_cache = None  # (fit, T, Z, W, X) of the last moving refit; transient, used within one bin
        self.last_fit = None  # the same for the state machine's circularity test (not taken); transient

    def hint(self, t):
        """A candidate onset at t (s), a machine event's time: the next moving refit searches
        the onset widely, with t among its candidates (the last 32 hints are kept)."""
        reg = self.regimes.reg
        if reg is not None:
            reg["hints"] = (reg["hints"] + [float(t)])[-32:]
            reg["search"] = True

    def take_fit(self):
        """The last moving refit's (fit, T, Z, W, X), or None; forgotten once taken."""
        fc, self.fit_cache = self.fit_cache, None
        return fc

    def refit_due(self):
        """Geometric schedule: refit when the rows since the onset (moving regime) or since the
        regime start (steady) have grown by ``refit_growth`` (a third of that while a rotation
        is suspected), and at least every tenth of the window."""
        reg = self.regimes.reg
        n_rows = len(self.win.t)
        if n_rows - bisect.bisect_left(self.win.t, reg["t_start"] - 1e-9) < 6:
            return False
        K = self.regimes.regime_bins()
        sm = self.sm
        if sm.state == CONFIRMED and sm.confirmed_period:
            # the end of a confirmed spiral becomes decidable when the regime has seen a quarter
            # of the period (the hysteresis in _detect): look then, not at the next geometric refit
            t_end = max(reg["t_start"], self.regimes.last_gap_end()) + 0.25 * sm.confirmed_period
            if reg.get("refit_t", math.inf) < t_end <= self.win.t[-1]:
                return True
        last = reg["rows_at_refit"]
        if last == 0 or K - last >= max(16, int(0.1 * self.regimes.window_s() / self.bin_s)):
            return True
        g = self.config.refit_growth
        if sm.state == SUSPECTED:
            g = 1.0 + (g - 1.0) / 3  # denser while a decision is near
        if reg["moving"]:
            post = n_rows - bisect.bisect_left(self.win.t, reg["onset"])
            return post >= reg.get("post_at_refit", 0) * g + 1
        return K >= last * g

    def refit(self, reason=""):
        """Refit the regime's bins; restart the filter from the fit; update the tests.

        1. straight-line drift (lambda = 0): is there motion at all (velocity or slow misfit
           significant at ``motion_probability``)? If not, the regime is steady.
        2. the spiral model with the onset profiled (H1) and the same with omega = 0 (H0: the
           vector moves along a line, exponentially or linearly), both by variable
           projection. The signed root of the likelihood ratio, sqrt(2 (RSS0 - RSS1) /
           inflation), is the rotation statistic (N(0, 1) without rotation).
        """
        flt = self.filt
        cfg = self.config
        reg = self.regimes.reg
        self.fit_cache = self.last_fit = None
        n_rows = len(self.win.t)
        K_all = n_rows - bisect.bisect_left(self.win.t, reg["t_start"] - 1e-9)
        reg["rows_at_refit"] = self.regimes.regime_bins()
        reg["refit_bin"] = flt.nbins
        reg["refit_t"] = self.win.t[-1] if n_rows else reg["t_start"]
        reg["post_at_refit"] = n_rows - bisect.bisect_left(self.win.t, reg["onset"])
        if K_all < 6:
            return False
        self.count("refits")
        t_end = self.win.t[-1]
        wide = reg["search"] or not reg["moving"] or reg["lam"] is None
        t_from = reg["t_start"]
        if not wide:
            # the steady stretch before the onset only pins the start point: twice the moving
            # stretch is plenty, and keeps refits cheap after a long steady time
            t_from = max(t_from, reg["onset"] - max(2.0 * (t_end - reg["onset"]), 0.25 * cfg.min_period_s))
        T, Z, W, K = self.regimes.window_arrays(t_from)
        des = self.regimes.speed_columns(t_from)
        X = des[0] if des is not None else None
        drift = fit_drift(T, Z, W, t_ref=t_from)
        moving = drift.p_motion < cfg.motion_probability or drift.p_block < cfg.motion_probability
        if not self.noise_ready():
            moving = False  # the tests need the noise level: until it is known, the vector is steady
        if not moving:
            restart_from_drift(flt, drift)
            self.spd = SpeedTerm()  # a straight line through the raw data
            reg.update(moving=False, lam=None, lam0=None, search=True, misfit=0.0, adequate=False, z_lr=0.0,
                       misfit_um2=[], q_walk=[])
            return True
        bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
        bounds0 = (-cfg.alpha_max, cfg.alpha_grow_max, 0.0)  # H0 is H1 with omega = 0 (nested)
        starts = []
        if reg["lam"] is not None:
            starts.append(complex(*reg["lam"]))
        if not flt.frozen:
            lam_x = complex(flt.ekf.x[-2], flt.ekf.x[-1])
            if not starts or abs(lam_x - starts[0]) > 1e-3 * abs(starts[0]):
                starts.append(lam_x)
        last = t_end - 3 * self.bin_s
        if wide or not starts:
            span = t_end - reg["t_start"]
            grid = lambda_grid(max(span, self.bin_s), cfg.omega_max, n_max=60)
            u = np.array([1.0, 0.6, 0.36, 0.22, 0.13, 0.08])
            cand = list(t_end - u * span) + [h for h in reg["hints"] if reg["t_start"] <= h < t_end]
            cand = [c for c in cand if c <= last] or [reg["t_start"]]
            fit = profile_onset(T, Z, W, cand, starts=starts, bounds=bounds, grid=grid, n_grid_best=2, X=X)
            st0 = [complex(fit.lam.real, 0.0), 0j, complex(-1.0 / max(span, 1.0), 0.0), complex(-4.0 / max(span, 1.0))]
            fit0 = profile_onset(T, Z, W, cand, starts=st0, bounds=bounds0, X=X)
            reg["search"] = False
            reg["hints"] = []
            h = max(0.02 * (t_end - fit.onset), self.bin_s)
            reg["onset_h"], reg["onset0_h"] = h, h
        else:
            lo = t_from
            on = min(max(reg["onset"], lo), last)
            if self.sm.state == STEADY:  # not yet locked on: also try the best of a coarse grid
                starts += screen(lambda_grid(max(t_end - on, self.bin_s), cfg.omega_max, n_max=60), T, Z, W, on, 2, X=X)
            fit, reg["onset_h"] = refine_onset(T, Z, W, on, reg.get("onset_h") or self.bin_s, starts=starts,
                                               bounds=bounds, lo=lo, hi=last, h_min=0.1 * self.bin_s, X=X)
            z_wald = abs(fit.lam.imag) / max(fit.std_omega, 1e-300)
            if z_wald > 3 * self.sm.thresholds[1] and fit.inflation == 1.0:
                # far beyond the confirmation threshold with a good fit: the Wald statistic
                # |omega| / std equals the likelihood ratio to a few percent, H0 is not refitted
                self.set_fit(fit, z_wald, None, T, Z, W, des)
                return True
            if z_wald < 1.0:
                # far below any threshold: no H0 fit (reporting the smaller Wald value can only
                # delay a detection, never make one)
                self.set_fit(fit, z_wald, None, T, Z, W, des)
                self.settled(fit, z_wald, t_end)
                return True
            on0 = min(max(reg.get("onset0") or on, lo), last)
            st0 = [complex(*reg["lam0"])] if reg.get("lam0") else [complex(fit.lam.real, 0.0), 0j]
            fit0, reg["onset0_h"] = refine_onset(T, Z, W, on0, reg.get("onset0_h") or self.bin_s, starts=st0,
                                                 bounds=bounds0, lo=lo, hi=last, h_min=0.1 * self.bin_s, X=X)
        infl = max(fit.inflation, 1.0)
        z_lr = math.sqrt(max(2.0 * (fit0.rss - fit.rss), 0.0) / infl)
        if z_lr >= 0.75 * self.sm.thresholds[0]:
            # H0 is H1 with omega = 0: its best fit is at least as good as H0 at H1's onset,
            # started from H1's alpha. H0's own profile follows its previous lambda and can sit
            # in a worse local minimum, which inflates z (a probe coming back after an outage
            # made z 13 of a 2.3): checked wherever z can raise or hold a suspicion
            alt = fit_window(T, Z, W, onset=fit.onset, starts=[complex(fit.lam.real, 0.0), 0j], bounds=bounds0, X=X)
            if alt.rss < fit0.rss:
                fit0 = alt
                z_lr = math.sqrt(max(2.0 * (fit0.rss - fit.rss), 0.0) / infl)
        self.set_fit(fit, z_lr, fit0, T, Z, W, des)
        self.settled(fit, z_lr, t_end)
        return True

    def settled(self, fit, z, t_end):
        """A vector that moved along a line and has come to rest (exponential approach done)
        starts a new steady regime where the remaining motion is below half the noise."""
        if self.sm.state != STEADY or z >= self.sm.thresholds[0] or fit.lam.real >= 0:
            return
        a = -fit.lam.real
        t_set = fit.onset
        for j in range(fit.v.size):
            if fit.active[j]:
                d = abs(fit.v[j]) / a  # displacement still to come at the onset, um
                s = 0.5 * math.sqrt(self.sigma2(j))
                if d > s:
                    t_set = max(t_set, fit.onset + math.log(d / s) / a)
        if t_set > fit.onset and t_end - t_set >= 8 * self.bin_s:
            self.regimes.new_regime_at(t_set, reason="settled")
            self.refit("settled")

    def set_fit(self, fit, z, fit0, T, Z, W, des=None):
        flt = self.filt
        reg = self.regimes.reg
        X = des[0] if des is not None else None
        self.fit_cache = self.last_fit = (fit, T, Z, W, X)
        self.spd = SpeedTerm.from_fit(des[1], des[2], fit.d_x) if des is not None else SpeedTerm()
        reg["prev_sign"] = reg.get("sign", 0)
        reg["sign"] = 1 if fit.lam.imag > 0 else -1
        reg["post_at_refit"] = len(self.win.t) - bisect.bisect_left(self.win.t, fit.onset)
        reg["misfit_um2"] = [float(m) if math.isfinite(m) else 0.0 for m in fit.misfit_um2]
        reg["inflated"] = bool(fit.inflation > 1.0)  # the model misfits significantly
        span = max(self.win.t[-1] - self.win.t[max(0, bisect.bisect_left(self.win.t, reg["t_start"]))], 1.0)
        t_blk = span / 16.0
        reg["q_walk"] = [m / t_blk if reg["inflated"] else 0.0 for m in reg["misfit_um2"]]  # um^2/s
        reg.update(moving=True, lam=[fit.lam.real, fit.lam.imag], onset=fit.onset, misfit=fit.misfit_ratio,
                   adequate=fit.misfit_ratio <= self.config.max_misfit, z_lr=z)
        if fit0 is not None:
            reg.update(lam0=[fit0.lam.real, 0.0], onset0=fit0.onset)
        restart_from_fit(flt, reframe(T, Z, W, fit, flt.t_x, X=X), self.config.omega_max)
        self.change.check_directions(fit, T, Z, W, X, self.win.t[-1], flt.t_x, z=z)

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"speed_term": self.spd.to_dict()}

    @classmethod
    def from_dict(cls, d: dict, *args) -> "RefitScheduler":
        """Restore; ``args`` as for the constructor."""
        s = cls(*args)
        s.spd = SpeedTerm.from_dict(d.get("speed_term"))
        return s


def restart_from_drift(flt, drift):
    """Restart the filter ``flt`` (:class:`~monitor.tracking.filtering.Filter`) from a
    straight-line fit ``drift`` (:func:`~monitor.tracking.batch.fit_drift`): positions and
    velocities at ``flt.t_x`` with their covariance, lambda frozen at 0."""
    x, P = flt.ekf.x, flt.ekf.P
    n = flt.ekf.n
    tx = flt.t_x
    xn = x.copy()
    Pn = np.zeros_like(P)
    for j in range(n):
        i = 4 * j
        if j < drift.p.size and drift.active[j]:
            tau = tx - drift.t_ref
            G = np.array([[1.0, tau], [0.0, 1.0]])
            C = G @ drift.cov_pv[j] @ G.T  # complex variances of (p(t_x), v)
            p = drift.p[j] + drift.v[j] * tau
            xn[i : i + 4] = p.real, p.imag, drift.v[j].real, drift.v[j].imag
            Pn[i : i + 4, i : i + 4] = _real_cov(C.astype(complex))
        else:
            Pn[i : i + 4, i : i + 4] = P[i : i + 4, i : i + 4]
            Pn[i + 2, i + 2] = Pn[i + 3, i + 3] = flt.v_prior()
            xn[i + 2 : i + 4] = 0.0
    xn[-2:] = 0.0
    Pn[-2, -2] = Pn[-1, -1] = _TINY_VAR
    flt.restart(xn, _psd(Pn), frozen=True)


def restart_from_fit(flt, fit, omega_max):
    """Restart the filter ``flt`` from a window fit (:func:`~monitor.tracking.batch.reframe`d
    to ``flt.t_x``): state and covariance at the last bin, by the delta method; the
    variance of an unidentified lambda is capped at ``omega_max``^2 (rad/s)^2."""
    x, P = flt.ekf.x, flt.ekf.P
    n = flt.ekf.n
    lam = fit.lam
    tau = max(flt.t_x - fit.t_ref, 0.0)  # 0 after reframe(): the fit is already at t_x
    E = cmath.exp(lam * tau)
    F1 = _phi1(lam, tau)
    F2 = _dphi1(lam, tau)
    m = fit.cov.shape[0]
    il = fit.index["lam"]
    # complex Jacobian G of u = (p_1(t), v_1(t), ..., lambda) w.r.t. theta = (p_j, v_j, lambda)
    G = np.zeros((2 * n + 1, m), complex)
    u = np.zeros(2 * n + 1, complex)
    keep = []
    for j in range(n):
        if j >= fit.p.size or j not in fit.index["p"]:
            keep.append(j)
            continue
        ip = fit.index["p"][j]
        u[2 * j] = fit.p[j] + F1 * fit.v[j]
        u[2 * j + 1] = E * fit.v[j]
        G[2 * j, ip] = 1.0
        if fit.active[j]:
            iv = fit.index["v"][j]
            G[2 * j, iv] = F1
            G[2 * j, il] = fit.v[j] * F2
            G[2 * j + 1, iv] = E
            G[2 * j + 1, il] = fit.v[j] * tau * E
        else:
            keep.append(j)
    u[2 * n] = lam
    G[2 * n, il] = 1.0
    cov = fit.cov
    cap = omega_max**2  # lambda unidentified (no motion): its spread is the search box
    if not cov[il, il].real <= cap:
        s = math.sqrt(cap / cov[il, il].real) if cov[il, il].real > 0 else 0.0
        D = np.ones(m)
        D[il] = s
        cov = cov * np.outer(D, D)  # D C D stays positive semi-definite
    C = G @ cov @ G.conj().T
    xn = np.empty_like(x)
    xn[0::2] = u.real
    xn[1::2] = u.imag
    Pn = _real_cov(C)
    for j in keep:  # probes without data in the window (or without motion data): keep, uncoupled
        i = 4 * j
        Pn[i : i + 4, :] = 0.0
        Pn[:, i : i + 4] = 0.0
        if j >= fit.p.size or j not in fit.index["p"]:
            xn[i : i + 2] = x[i : i + 2]
            Pn[i : i + 2, i : i + 2] = P[i : i + 2, i : i + 2] + np.eye(2) * 1e2
        else:
            Pn[i : i + 2, i : i + 2] = np.eye(2) * C[2 * j, 2 * j].real / 2
        xn[i + 2 : i + 4] = 0.0
        Pn[i + 2, i + 2] = Pn[i + 3, i + 3] = flt.v_prior()
    flt.restart(xn, _psd(Pn), frozen=False)
