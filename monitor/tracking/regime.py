"""Stages: regimes, refits and the change test (the refit scheduler).

An EKF is a one-pass Gauss-Newton: errors made while it was linearised at a poor early
estimate stay in the estimate. The tracker therefore keeps the bins of the current regime
(:mod:`monitor.tracking.window`) and refits them with separable least squares
(:func:`monitor.tracking.batch.fit_window`, onset profiled) on a geometric schedule of
the regime's bins, at departures and when a confirmed spiral's end becomes decidable,
then restarts the EKF from the fit. docs/tracker.md gives the rules; the change test
(:meth:`Regime._split_time`) dates a change inside a regime.
"""

from __future__ import annotations

import bisect
import cmath
import math

import numpy as np

from .checkpoint import copy_json
from .batch import _fit_candidate, fit_drift, lambda_grid, phi, profile_onset, refine_onset, reframe, screen
from .ekf import _dphi1, _phi1, _psd, _real_cov
from .quality import opposite_probes
from .speedterm import SpeedTerm, speed_design
from .states import CONFIRMED, STEADY, SUSPECTED

_TINY_VAR = 1e-30  # variance of a frozen lambda (a steady vector): lambda is not estimated


def new_regime(t_start, nbins, k0=0, fresh=True):
    """A fresh regime record from t_start (s); ``nbins`` the bin count now, ``k0`` the
    window rows it starts with."""
    return {
        "t_start": float(t_start),  # first bin time of the regime
        "moving": False,  # a refit found motion
        "onset": float(t_start),  # fitted onset (start of motion), s
        "lam": None,  # [re, im] of the last refit
        "rows_at_refit": 0,  # bins of the regime at the last refit (0: refit at the next bin)
        "born": int(nbins),  # bin count when the regime started
        "k0": int(k0),  # window rows it started with
        "gaps": [],  # dropouts inside the regime: [t_from, t_to]
        "search": True,  # next moving refit profiles the onset widely
        "hints": [],  # candidate onset times (departures, events)
        "misfit": 0.0,
        "adequate": False,
        "fresh": bool(fresh),
        "limit_alarm": False,
        "refit_bin": -1,  # bin count of the last refit
        "z_lr": 0.0,  # signed-root likelihood ratio of omega != 0 (last refit)
        "lam0": None,  # lambda of the omega = 0 fit
        "onset0": None,
        "onset_h": None,  # step of the onset refinement (H1, H0)
        "onset0_h": None,
        "post_at_refit": 0,  # rows since the onset at the last refit
        "sign": 0,  # direction of omega at the last moving refit, and at the one before
        "prev_sign": 0,
        "misfit_um2": [],  # slow misfit power per probe of the last refit (widens the gate)
        "dep_hold": -1,
    }


class Regime:
    """Regimes, the refit schedule, the refits and the change test (the refit scheduler).

    Owns the regime record ``reg`` (:func:`new_regime`: onset, lambda of the last refit,
    the schedule, dropouts inside the regime, onset hints), the speed term of the last
    refit ``spd`` (:class:`~monitor.tracking.speedterm.SpeedTerm`), the segment's
    data-quality ``flags`` and, within one bin, the last refit's arrays (``fit_cache``,
    transient). Input: the window's rows and the filter's state after each bin
    (:meth:`after_bin`); output: a refitted filter (restarted from the fit), a fresh
    regime, and the evidence handed to the state machine (``tr._detect``).
    """

    def __init__(self, tr):
        self.tr = tr
        self.reg = None
        self.spd = SpeedTerm()  # the vector's dependence on the speed (last refit), per segment
        self.flags = {}  # data-quality alarms raised in this segment (key -> True)
        self.fit_cache = None  # (fit, T, Z, W, X) of the last moving refit; transient, used within one bin

    def start(self, t_start, nbins):
        """The first regime of a filter that starts at t_start."""
        self.reg = new_regime(t_start, nbins)

    def trim_window(self):
        """Drop rows older than the window of the current regime."""
        tr = self.tr
        flt = self.tr.filter
        w = self.window_s()
        t_cut = tr._win.t[-1] - w
        k = bisect.bisect_left(tr._win.t, t_cut)
        if k > 0:
            tr._win.drop_before(k)
            if self.reg is not None and self.reg["t_start"] < tr._win.t[0]:
                self.reg["t_start"] = tr._win.t[0]
                self.reg["onset"] = max(self.reg["onset"], tr._win.t[0])
        if flt.nbins % 16 == 0 and tr._win.t:
            reg = self.reg
            # rows after the onset keep their resolution while a rotation is measured; a vector
            # that is steady or drifts along a line is compacted whole (but the newest rows)
            rot = reg is not None and reg["moving"] and tr._sm.state != STEADY
            tr._win.compact(tr._win.t[-1], reg["onset"] if rot else math.inf)

    def window_s(self):
        tr = self.tr
        cfg = tr.config
        w = cfg.window
        if self.reg is not None and self.reg["moving"] and tr._sm.state != STEADY and self.reg["lam"] is not None:
            om = abs(self.reg["lam"][1])
            if om > 0:
                w = min(w, max(cfg.window_turns * 2 * math.pi / om, 8 * tr._bin_s))
        return w

    def regime_bins(self):
        """Bins of the current regime (its rows when it started, plus the bins since):
        the refit schedule counts these, not the window's rows, which merge."""
        flt = self.tr.filter
        reg = self.reg
        return reg["k0"] + flt.nbins - reg["born"]

    def last_gap_end(self):
        """End of the last dropout inside the current regime (s), or -inf."""
        g = self.reg.get("gaps") if self.reg is not None else None
        return g[-1][1] if g else -math.inf

    def gap_time(self, t_from, t_to):
        """Dropout time inside [t_from, t_to] in the current regime, s."""
        g = self.reg.get("gaps") if self.reg is not None else None
        return sum(max(0.0, min(b, t_to) - max(a, t_from)) for a, b in g) if g else 0.0

    def new_regime_at(self, t_start, reason):
        """A fresh regime from t_start: older rows are no longer fitted with the new one."""
        tr = self.tr
        flt = self.tr.filter
        k = bisect.bisect_left(tr._win.t, t_start)
        tb = tr._win.t[k] if k < len(tr._win.t) else t_start
        gaps = [g for g in self.reg.get("gaps", []) if g[1] > tb] if self.reg is not None else []
        tr._win.drop_before(k)  # older rows are no longer fitted with the new regime
        self.reg = new_regime(tb, flt.nbins, len(tr._win))  # the speed term (self.spd) carries over
        self.reg["gaps"] = gaps
        tr._det.reset()
        # the filter restarts from its current positions with unknown velocities
        x, P = flt.ekf.x, flt.ekf.P
        n = flt.ekf.n
        for j in range(n):
            i = 4 * j
            pv = P[i : i + 2, i : i + 2].copy()
            P[i : i + 4, :] = 0.0
            P[:, i : i + 4] = 0.0
            P[i : i + 2, i : i + 2] = pv + np.eye(2) * tr._sigma2(j)
            P[i + 2, i + 2] = P[i + 3, i + 3] = flt.v_prior()
            x[i + 2] = x[i + 3] = 0.0
        P[-2:, :] = 0.0
        P[:, -2:] = 0.0
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        x[-2:] = 0.0
        flt.frozen = True

    def window_arrays(self, t_from):
        """(T, Z, W, rows) of the rows from t_from on (W = n / sigma^2, 0 for empty cells)."""
        tr = self.tr
        k0 = bisect.bisect_left(tr._win.t, t_from - 1e-9)
        n = len(tr._probes)
        T, Z, N = tr._win.arrays(k0, n)
        K = T.shape[0]
        s2 = np.array([tr._sigma2(j) for j in range(n)])
        return T, Z, N / s2[None, :], K

    def speed_columns(self, t_from):
        """(X, ref, scale) of the speed term for the rows from t_from on, or None while the
        speed is steady there (:func:`monitor.tracking.speedterm.speed_design`)."""
        tr = self.tr
        k0 = bisect.bisect_left(tr._win.t, t_from - 1e-9)
        change, se = tr._win.speed_change(k0)
        if not change > 0:
            return None
        sp = tr._win.speed[k0:]
        return speed_design([s[1] for s in sp], [s[0] for s in sp], change, se)

    def refit_due(self):
        """Geometric schedule: refit when the rows since the onset (moving regime) or since the
        regime start (steady) have grown by ``refit_growth`` (a third of that while a rotation
        is suspected), and at least every tenth of the window."""
        tr = self.tr
        reg = self.reg
        n_rows = len(tr._win.t)
        if n_rows - bisect.bisect_left(tr._win.t, reg["t_start"] - 1e-9) < 6:
            return False
        K = self.regime_bins()
        sm = tr._sm
        if sm.state == CONFIRMED and sm.confirmed_period:
            # the end of a confirmed spiral becomes decidable when the regime has seen a quarter
            # of the period (the hysteresis in _detect): look then, not at the next geometric refit
            t_end = max(reg["t_start"], self.last_gap_end()) + 0.25 * sm.confirmed_period
            if reg.get("refit_t", math.inf) < t_end <= tr._win.t[-1]:
                return True
        last = reg["rows_at_refit"]
        if last == 0 or K - last >= max(16, int(0.1 * self.window_s() / tr._bin_s)):
            return True
        g = tr.config.refit_growth
        if sm.state == SUSPECTED:
            g = 1.0 + (g - 1.0) / 3  # denser while a decision is near
        if reg["moving"]:
            post = n_rows - bisect.bisect_left(tr._win.t, reg["onset"])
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
        tr = self.tr
        flt = self.tr.filter
        cfg = tr.config
        reg = self.reg
        self.fit_cache = None
        n_rows = len(tr._win.t)
        K_all = n_rows - bisect.bisect_left(tr._win.t, reg["t_start"] - 1e-9)
        reg["rows_at_refit"] = self.regime_bins()
        reg["refit_bin"] = flt.nbins
        reg["refit_t"] = tr._win.t[-1] if n_rows else reg["t_start"]
        reg["post_at_refit"] = n_rows - bisect.bisect_left(tr._win.t, reg["onset"])
        if K_all < 6:
            return False
        tr._counts["refits"] += 1
        t_end = tr._win.t[-1]
        wide = reg["search"] or not reg["moving"] or reg["lam"] is None
        t_from = reg["t_start"]
        if not wide:
            # the steady stretch before the onset only pins the start point: twice the moving
            # stretch is plenty, and keeps refits cheap after a long steady time
            t_from = max(t_from, reg["onset"] - max(2.0 * (t_end - reg["onset"]), 0.25 * cfg.min_period_s))
        T, Z, W, K = self.window_arrays(t_from)
        des = self.speed_columns(t_from)
        X = des[0] if des is not None else None
        drift = fit_drift(T, Z, W, t_ref=t_from)
        moving = drift.p_motion < cfg.motion_probability or drift.p_block < cfg.motion_probability
        if not tr._noise_ready():
            moving = False  # the tests need the noise level: until it is known, the vector is steady
        if not moving:
            self._from_drift(drift)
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
        last = t_end - 3 * tr._bin_s
        if wide or not starts:
            span = t_end - reg["t_start"]
            grid = lambda_grid(max(span, tr._bin_s), cfg.omega_max, n_max=60)
            u = np.array([1.0, 0.6, 0.36, 0.22, 0.13, 0.08])
            cand = list(t_end - u * span) + [h for h in reg["hints"] if reg["t_start"] <= h < t_end]
            cand = [c for c in cand if c <= last] or [reg["t_start"]]
            fit = profile_onset(T, Z, W, cand, starts=starts, bounds=bounds, grid=grid, n_grid_best=2, X=X)
            st0 = [complex(fit.lam.real, 0.0), 0j, complex(-1.0 / max(span, 1.0), 0.0), complex(-4.0 / max(span, 1.0))]
            fit0 = profile_onset(T, Z, W, cand, starts=st0, bounds=bounds0, X=X)
            reg["search"] = False
            reg["hints"] = []
            h = max(0.02 * (t_end - fit.onset), tr._bin_s)
            reg["onset_h"], reg["onset0_h"] = h, h
        else:
            lo = t_from
            on = min(max(reg["onset"], lo), last)
            if tr._sm.state == STEADY:  # not yet locked on: also try the best of a coarse grid
                starts += screen(lambda_grid(max(t_end - on, tr._bin_s), cfg.omega_max, n_max=60), T, Z, W, on, 2, X=X)
            fit, reg["onset_h"] = refine_onset(T, Z, W, on, reg.get("onset_h") or tr._bin_s, starts=starts,
                                               bounds=bounds, lo=lo, hi=last, h_min=0.1 * tr._bin_s, X=X)
            z_wald = abs(fit.lam.imag) / max(fit.std_omega, 1e-300)
            if z_wald > 3 * tr._sm.thresholds[1] and fit.inflation == 1.0:
                # far beyond the confirmation threshold with a good fit: the Wald statistic
                # |omega| / std equals the likelihood ratio to a few percent, H0 is not refitted
                self._set_fit(fit, z_wald, None, T, Z, W, des)
                return True
            if z_wald < 1.0:
                # far below any threshold: no H0 fit (reporting the smaller Wald value can only
                # delay a detection, never make one)
                self._set_fit(fit, z_wald, None, T, Z, W, des)
                self._settled(fit, z_wald, t_end)
                return True
            on0 = min(max(reg.get("onset0") or on, lo), last)
            st0 = [complex(*reg["lam0"])] if reg.get("lam0") else [complex(fit.lam.real, 0.0), 0j]
            fit0, reg["onset0_h"] = refine_onset(T, Z, W, on0, reg.get("onset0_h") or tr._bin_s, starts=st0,
                                                 bounds=bounds0, lo=lo, hi=last, h_min=0.1 * tr._bin_s, X=X)
        infl = max(fit.inflation, 1.0)
        z_lr = math.sqrt(max(2.0 * (fit0.rss - fit.rss), 0.0) / infl)
        self._set_fit(fit, z_lr, fit0, T, Z, W, des)
        self._settled(fit, z_lr, t_end)
        return True

    def _settled(self, fit, z, t_end):
        """A vector that moved along a line and has come to rest (exponential approach done)
        starts a new steady regime where the remaining motion is below half the noise."""
        tr = self.tr
        if tr._sm.state != STEADY or z >= tr._sm.thresholds[0] or fit.lam.real >= 0:
            return
        a = -fit.lam.real
        t_set = fit.onset
        for j in range(fit.v.size):
            if fit.active[j]:
                d = abs(fit.v[j]) / a  # displacement still to come at the onset, um
                s = 0.5 * math.sqrt(tr._sigma2(j))
                if d > s:
                    t_set = max(t_set, fit.onset + math.log(d / s) / a)
        if t_set > fit.onset and t_end - t_set >= 8 * tr._bin_s:
            self.new_regime_at(t_set, reason="settled")
            self.refit("settled")

    _SPLIT_CANDIDATES = 16  # change times tried by _split_time (Bonferroni factor of its test)

    def _split_time(self, t_c):
        """Where the regime's model, just refitted, stops explaining the data; None if it does.

        A likelihood-ratio test of one model over the window against the same model with a
        second, free copy (own p_j, v_j, lambda) from a change time t_k on. The refit's
        residual sum of squares on the rows from t_k, less that of a separate fit of those
        rows, is a lower bound of the likelihood ratio (the rows before t_k keep the joint
        fit). Without a change it is at most chi2 with 2 (2 n + 1) real degrees of freedom.
        t_k is tried at times geometric back from now to the fitted onset and at the
        departure time t_c; the test is at ``change_probability`` / 16 (Bonferroni over the
        candidates), deflated by the separate fit's own misfit. Only a refit whose misfit is
        significant is tested: a model that explains all the data needs no new regime. A
        significant change is dated by maximum likelihood (the rows before t_k refitted too,
        onset kept; coarse, then around the best), and the new regime starts there once the
        date is interior and the same as at the previous look (else the next bin looks again,
        at most 12 times). The departure detector alone does not date such a change: it
        restarts after each departure, so its windows only reach back to the last one.

        This finds the end of a spiral when the vector then moves on a line (the heat input
        stops, the bow decays without turning): a large spiral absorbs such a return in a
        slow misfit far below ``max_misfit`` of its rotating power, so the misfit guard alone
        finds the end only after the return.
        """
        tr = self.tr
        fc, self.fit_cache = self.fit_cache, None
        reg = self.reg
        if fc is None or not reg["moving"] or not reg.get("inflated"):
            return None
        cfg = tr.config
        fit, T, Z, W, X = fc
        K = T.shape[0]
        rows_t = tr._win.t[-K:]
        k_lo = bisect.bisect_right(rows_t, fit.onset) + 1  # the change comes after the onset
        k_hi = K - 4  # at least 4 rows for the separate fit
        if k_hi < k_lo:
            return None
        res = Z - fit.p[None, :] - fit.v[None, :] * phi(fit.lam, np.maximum(T - fit.onset, 0.0))
        if X is not None:
            res = res - X @ fit.d_x
        res = np.where(W > 0, res, 0.0)

        def xs(sl):  # the speed columns on a part of the rows, if they still vary there
            return X[sl] if X is not None and X[sl].shape[0] > 2 and float(X[sl][:, 0].std()) > 0.05 else None
        r2 = (W * np.abs(res) ** 2).sum(axis=1)
        tail = np.cumsum(r2[::-1])[::-1]  # joint RSS from row k on
        cnt = np.cumsum((W > 0)[::-1], axis=0)[::-1]  # cells per probe from row k on
        p = cfg.change_probability / self._SPLIT_CANDIDATES
        bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
        post, full = {}, {}

        def sep(k):  # the separate fit of the rows from k on
            if k not in post:
                Tp, Zp, Wp = T[k:], Z[k:], W[k:]
                t_on = min(float(rows_t[k]), float(Tp[Wp > 0].min()))
                span = max(rows_t[-1] - t_on, tr._bin_s)
                starts = [fit.lam, complex(-2.0 / span, 0.0)] + [f.lam for f in post.values()][-1:]
                post[k] = _fit_candidate(Tp, Zp, Wp, onset=t_on, starts=starts, bounds=bounds, X=xs(slice(k, None)))
            return post[k]

        def lower(k):  # test: the bound with the joint fit kept before k, over its threshold
            n_act = int((cnt[k] >= 3).sum())
            if not n_act:
                return 0.0
            thr = tr._sm._chi2(p, 2 * (2 * n_act + 1))
            if 2.0 * tail[k] <= thr:
                return 0.0  # the separate fit cannot gain enough
            f = sep(k)
            return 2.0 * max(tail[k] - f.rss, 0.0) / max(f.inflation, 1.0) / thr

        def gain(k):  # dating: the full ratio, the rows before k refitted too (onset kept)
            if k not in full:
                f = sep(k)
                pre = _fit_candidate(T[:k], Z[:k], W[:k], onset=fit.onset, starts=[fit.lam], bounds=bounds, X=xs(slice(None, k)))
                full[k] = (tail[0] - pre.rss - f.rss) / max(f.inflation, pre.inflation, 1.0)
            return full[k]

        cand = {K - max(int(round((K - k_lo) / 2.0**j)), 4) for j in range(1, 9)}
        cand.add(bisect.bisect_left(rows_t, t_c - 1e-9))
        cand = sorted(k for k in cand if k_lo <= k <= k_hi)
        if not cand or not any(lower(k) > 1.0 for k in reversed(cand)):  # latest (smallest) first
            reg["split_waits"], reg["split_at"] = 0, None
            return None
        # the change is significant: date it by maximum likelihood (coarse, then around the best)
        g = [gain(k) for k in cand]
        i = int(np.argmax(g))
        lo, hi = cand[max(i - 1, 0)], cand[min(i + 1, len(cand) - 1)]
        for k in np.unique(np.linspace(lo, hi, 9).round().astype(int)):
            gain(int(k))
        k_best = max(full, key=lambda k: full[k])
        t_best, t_prev = float(rows_t[k_best]), reg.get("split_at")
        reg["split_at"] = t_best
        stable = t_prev is not None and abs(t_best - t_prev) <= 1.5 * tr._bin_s
        if (k_best >= k_hi - 1 or not stable) and reg.get("split_waits", 0) < 12:
            # dated at the last possible row (the change may be later still: the separate fit
            # needs 4 rows after it), or not where the last look dated it: with few rows after
            # the change its date is poorly determined, and a new regime that starts too early
            # holds a piece of the old motion. Look again at the next bin.
            reg["split_waits"] = reg.get("split_waits", 0) + 1
            reg["split_retry"] = t_c
            return None
        return t_best

    def _set_fit(self, fit, z, fit0, T, Z, W, des=None):
        tr = self.tr
        flt = self.tr.filter
        reg = self.reg
        X = des[0] if des is not None else None
        self.fit_cache = (fit, T, Z, W, X)
        self.spd = SpeedTerm.from_fit(des[1], des[2], fit.d_x) if des is not None else SpeedTerm()
        reg["prev_sign"] = reg.get("sign", 0)
        reg["sign"] = 1 if fit.lam.imag > 0 else -1
        reg["post_at_refit"] = len(tr._win.t) - bisect.bisect_left(tr._win.t, fit.onset)
        reg["misfit_um2"] = [float(m) if math.isfinite(m) else 0.0 for m in fit.misfit_um2]
        reg["inflated"] = bool(fit.inflation > 1.0)  # the model misfits significantly
        span = max(tr._win.t[-1] - tr._win.t[max(0, bisect.bisect_left(tr._win.t, reg["t_start"]))], 1.0)
        t_blk = span / 16.0
        reg["q_walk"] = [m / t_blk if reg["inflated"] else 0.0 for m in reg["misfit_um2"]]  # um^2/s
        reg.update(moving=True, lam=[fit.lam.real, fit.lam.imag], onset=fit.onset, misfit=fit.misfit_ratio,
                   adequate=fit.misfit_ratio <= tr.config.max_misfit, z_lr=z)
        if fit0 is not None:
            reg.update(lam0=[fit0.lam.real, 0.0], onset0=fit0.onset)
        self._from_fit(reframe(T, Z, W, fit, flt.t_x, X=X))
        self._check_directions(fit, T, Z, W, X)

    def _check_directions(self, fit, T, Z, W, X=None):
        """Probes of one section turning opposite ways (:func:`monitor.tracking.quality.
        opposite_probes`) raise a ``data`` alarm, once per segment."""
        tr = self.tr
        flt = self.tr.filter
        cfg = tr.config
        om = fit.lam.imag
        if (T.shape[1] < 2 or self.flags.get("directions") or abs(om) < math.pi / cfg.max_period_s
                or abs(om) * (tr._win.t[-1] - fit.onset) < math.pi / 4):
            return
        same, other = opposite_probes(T, Z, W, fit.onset, fit.lam, tr._sm._chi2(cfg.p_suspect, 2), X=X)
        if not (same and other):
            return
        self.flags["directions"] = True
        fwd, bwd = (same, other) if om > 0 else (other, same)
        odd = bwd if len(bwd) <= len(fwd) else fwd
        nm = lambda js: ", ".join(tr._probes[j] for j in js)  # noqa: E731
        tr._alarm(flt.t_x, "data", tuple(tr._probes[j] for j in fwd + bwd),
                    f"probes turn in opposite directions ({nm(fwd)} forward, {nm(bwd)} backward), but the probes of "
                    f"one machine section share one rotation: likely the phase of {nm(odd)} is recorded as a lead "
                    "instead of a lag (or its sign convention or probe angle is mirrored)")

    def _from_drift(self, drift):
        """Restart the filter from a straight-line fit (lambda frozen at 0)."""
        flt = self.tr.filter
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
        flt.ekf.x, flt.ekf.P = xn, _psd(Pn)
        flt.frozen = True
        self.spd = SpeedTerm()  # a straight line through the raw data

    def _from_fit(self, fit):
        """Restart the filter from a window fit: state and covariance at the last bin."""
        tr = self.tr
        flt = self.tr.filter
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
        cap = tr.config.omega_max**2  # lambda unidentified (no motion): its spread is the search box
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
        flt.ekf.x, flt.ekf.P = xn, _psd(Pn)
        flt.frozen = False

    # ------------------------------------------------------------------ after each bin: detection

    def after_bin(self, refitted=False):
        tr = self.tr
        flt = self.tr.filter
        reg = self.reg
        if reg is None:
            return
        if refitted:
            tr.assess._detect()
            return
        dep, back = tr._det.test()
        t_c = None
        if dep:  # the change is about ``back`` bins ago
            t_c = max(tr._win.t[-1] - back * (flt.dt_typ or tr._bin_s), reg["t_start"])
        if dep and flt.nbins < reg.get("dep_hold", -1):
            dep = False  # a departure was just handled: let the data accumulate a little
        if tr.gate.forced_departure is not None:
            dep = True
            t_c = tr.gate.forced_departure if t_c is None else min(t_c, tr.gate.forced_departure)
            tr.gate.forced_departure = None
        if reg.get("split_retry") is not None:  # a change dated at the last row: look again now
            dep = True
            t_c = reg["split_retry"] if t_c is None else min(t_c, reg["split_retry"])
            reg["split_retry"] = None
        if dep:
            tr._counts["departures"] += 1
            tr._det.reset()
            post = len(tr._win.t) - bisect.bisect_left(tr._win.t, reg["onset"])
            # a model known not to fit makes non-white innovations: look again later
            reg["dep_hold"] = flt.nbins + max(4, int((0.25 if reg["moving"] and reg.get("inflated") else 0.05) * post))
            if reg["moving"]:
                # re-linearise first; a fresh regime only if the refit cannot explain the recent data
                refitted = self.refit("departure")
                young = flt.nbins - reg.get("born", -10**9) < 16
                t_new = None
                if not young and t_c is not None and t_c > reg["t_start"]:
                    # the misfit guard, or a change in the recent data that the refit cannot absorb
                    t_new = t_c if not reg["adequate"] else self._split_time(t_c)
                if t_new is not None:
                    self.new_regime_at(t_new, reason="departure")
                    refitted = self.refit("departure")
            else:
                reg["search"] = True
                if t_c is not None:
                    reg["hints"].append(t_c)
                refitted = self.refit("departure")
        elif self.refit_due():
            refitted = self.refit("schedule")
        if refitted:
            tr.assess._detect()
        elif tr._sm.state == CONFIRMED:
            tr.assess._check_limit()

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"reg": copy_json(self.reg), "speed_term": self.spd.to_dict(), "flags": dict(self.flags)}

    @classmethod
    def from_dict(cls, tr, d: dict) -> "Regime":
        r = cls(tr)
        r.reg = copy_json(d["reg"])
        r.spd = SpeedTerm.from_dict(d.get("speed_term"))
        r.flags = dict(d["flags"])
        return r

