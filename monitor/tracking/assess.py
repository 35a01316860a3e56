"""Stages: what the tracker reports (test statistics, states, forecast, the estimate).

After each refit the evidence (likelihood-ratio z, rotating chi2, the angle turned while
there were data, the speed's change) goes to the state machine
(:class:`~monitor.tracking.states.StateMachine`), whose transitions become alarms. The
estimate is built from the filter; while a rotation is suspected or confirmed and the
filter has restarted (no rotation in it yet), it holds the last rotating estimate, so a
confirmed spiral never carries NaN estimates.
"""

from __future__ import annotations

import cmath
import functools
import math
from dataclasses import replace

import numpy as np
from scipy.stats import norm as _norm

from .ekf import _complex_cov
from .quality import speed_moves
from .checkpoint import copy_json
from .results import Forecast, SpiralEstimate, _fi, _num, _ro, _ro_own, estimate_from_dict
from .limitcycle import LIMIT_CYCLE
from .batch import fit_window, lambda_grid, screen
from .circularity import counter_rotation_lr
from .states import CONFIRMED, STEADY, Deferred, DeferredPostGap, Evidence, PostGap


_INDICES = {}


@functools.lru_cache(maxsize=8)
def _quantile(confidence):
    """The two-sided normal quantile of ``confidence`` (the growth label's interval)."""
    return float(_norm.isf((1 - confidence) / 2))


def _indices(n):
    """(ip, iv, il): where p_j, v_j and lambda sit in the complex state (p_1, v_1, ..., lambda)."""
    v = _INDICES.get(n)
    if v is None:
        ip, iv = np.arange(n) * 2, np.arange(n) * 2 + 1
        ip.setflags(write=False)
        iv.setflags(write=False)
        v = _INDICES[n] = (ip, iv, 2 * n)
    return v


def _rotating_of(x, P, j):
    """r_j = v_j / lambda and its complex variance (delta method), from the filter's x and P."""
    m = x.size
    lam = complex(x[-2], x[-1])
    if lam == 0:
        return 0j, math.inf
    i = 4 * j + 2
    v = complex(x[i], x[i + 1])
    g_v, g_l = 1 / lam, -v / lam**2
    cvv = _complex_cov(P, i, i)
    cll = _complex_cov(P, m - 2, m - 2)
    cvl = _complex_cov(P, i, m - 2)
    var = (abs(g_v) ** 2 * cvv.real + abs(g_l) ** 2 * cll.real + 2 * (g_v * cvl * g_l.conjugate()).real)
    return v / lam, var


def _rotating_chi2(x, P, in_ekf, n):
    """(sum_j |r_j|^2 / var(r_j) over the probes in the filter, how many)."""
    chi, k = 0.0, 0
    for j in range(n):
        if not in_ekf[j]:
            continue
        r, vr = _rotating_of(x, P, j)
        if vr > 0 and math.isfinite(vr):
            chi += abs(r) ** 2 / vr
            k += 1
    return chi, k


def _positions(x, n, corr):
    """p_j of the state x (the components copied), plus the speed corrections ``corr`` (or None)."""
    pos = np.empty(n, complex)
    pos.real = x[0 : 4 * n : 4]
    pos.imag = x[1 : 4 * n : 4]
    if corr is not None:
        pos = pos + np.array(corr)
    return pos


def _frozen_arrays(x, P, n, corr, noise):
    """The array fields of the estimate of a filter without rotation (lambda not estimated)."""
    pos = _positions(x, n, corr)
    nan_c = np.full(n, complex(math.nan, math.nan))
    cstd = np.array([math.sqrt(max(P[4 * j, 4 * j] + P[4 * j + 1, 4 * j + 1], 0.0)) for j in range(n)])
    return dict(position_um=_ro(pos), centre_um=_ro(pos), centre_std_um=_ro(cstd),
                rotating_um=_ro(np.zeros(n, complex)), rotating_std_um=_ro(np.full(n, math.inf)), b_um=_ro(nan_c),
                b_std_um=_ro(np.full(n, math.inf)), noise_um=_ro(np.array(noise)))


def _rotating_arrays(x, P, n, corr, noise, in_ekf, t_x, onset):
    """The array fields (and the rotating chi2) of the estimate of a filter with rotation: c_j,
    r_j, b_j and their standard deviations by the delta method."""
    lam = complex(x[-2], x[-1])
    pos = _positions(x, n, corr)
    # complex covariance of u = (p_1, v_1, ..., lambda) from the real P, then the delta method
    C = (P[0::2, 0::2] + P[1::2, 1::2]) + 1j * (P[1::2, 0::2] - P[0::2, 1::2])
    ip, iv, il = _indices(n)
    v = x[2 : 4 * n : 4] + 1j * x[3 : 4 * n : 4]
    rot = v / lam
    g_v, g_l = 1 / lam, -v / lam**2
    cvv, cvl, cll = C[iv, iv].real, C[iv, il], C[il, il].real
    vr = abs(g_v) ** 2 * cvv + np.abs(g_l) ** 2 * cll + 2 * (g_v * cvl * g_l.conj()).real
    # c = p - r: var = var p + var r - 2 Re cov(p, r), cov(p, r) = conj(g_v) C_pv + conj(g_l) C_pl
    cpr = C[ip, iv] * np.conj(g_v) + C[ip, il] * g_l.conj()
    vc = C[ip, ip].real + vr - 2 * cpr.real
    rstd = np.sqrt(np.maximum(vr, 0.0))
    cen = pos - rot
    cstd = np.sqrt(np.maximum(vc, 0.0))
    shift = cmath.exp(-lam * (t_x - onset)) if abs(lam * (t_x - onset)) < 700 else 0j
    return dict(position_um=_ro_own(pos), centre_um=_ro_own(cen), centre_std_um=_ro_own(cstd),
                rotating_um=_ro_own(rot), rotating_std_um=_ro_own(rstd), b_um=_ro_own(rot * shift),
                b_std_um=_ro_own(rstd * abs(shift)), noise_um=_ro_own(np.array(noise)),
                rotating_chi2=_rotating_chi2(x, P, in_ekf, n)[0])


def _circularity(last_fit):
    """(lr, k) of the circularity test on a refit's (fit, T, Z, W, X), the ratio divided by
    the fit's misfit inflation as z is."""
    fit, T, Z, W, X = last_fit
    lr, k = counter_rotation_lr(T, Z, W, fit.onset, fit.lam, X)
    return lr / max(fit.inflation, 1.0), k


def post_gap_test(T, Z, W, lam, cfg, X=None) -> PostGap:
    """The rotation test on rows after a dropout alone: the spiral model (onset at the first
    row; p_j, v_j free, so any piece of a spiral) against the same with omega = 0 (a motion
    along a line), z = sqrt(2 (RSS0 - RSS1) / inflation) as in the regime's refit.

    T, Z, W : cells of the rows (s, um, 1/um^2); lam : the regime's lambda (1/s, rad/s), a
    start besides the best of a coarse grid; cfg : the TrackerConfig (search bounds).
    A fit can turn inside a dropout (an alias of the regime's rotation across it): the data
    after it alone must show the rotation, its direction and a compatible rate.
    """
    cells = W > 0  # (T holds any value in an empty cell)
    t_on = float(T[cells].min()) if cells.any() else float(np.nanmin(T))
    span = max(float(T[cells].max()) - t_on, 1.0) if cells.any() else 1.0
    starts = [lam] + screen(lambda_grid(span, cfg.omega_max, n_max=60), T, Z, W, t_on, 2, X=X)
    f1 = fit_window(T, Z, W, onset=t_on, starts=starts, bounds=(-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max),
                    X=X)
    st0 = [complex(f1.lam.real, 0.0), 0j, complex(-1.0 / span, 0.0), complex(-4.0 / span, 0.0)]
    f0 = fit_window(T, Z, W, onset=t_on, starts=st0, bounds=(-cfg.alpha_max, cfg.alpha_grow_max, 0.0), X=X)
    z = math.sqrt(max(2.0 * (f0.rss - f1.rss), 0.0) / max(f1.inflation, 1.0))
    return PostGap(z=z, sign=1 if f1.lam.imag > 0 else -1, omega=float(f1.lam.imag), omega_std=f1.std_omega)


class Assessor:
    """Statistics, the state machine's evidence, forecast, the estimate and the alarms it raises.

    Owns the forecast, the held estimate (the last rotating one, held while the filter
    restarts) and the counts and noise as of the last state change (``snap``,
    ``snap_noise``: what the estimate reports, taken by :meth:`snapshot`).

    Parameters
    ----------
    ctx : :class:`~monitor.tracking.tracker.TrackerContext`
        Configuration, probe names, the segment and its counts, noise variance, whether
        the noise is known, alarms, ``touch`` and the current estimate.
    filt : :class:`~monitor.tracking.filtering.Filter`
        x, P, ``t_x``, the probes in it, the bin count, the last dropout (read only).
    regime : :class:`~monitor.tracking.regime.Regime`
        Its record (read only), dropouts, the cells of its rows and the speed term; the
        limit alarm is marked in it.
    window, states, limit_cycle
        The window (its speed), the state machine (stepped here on the evidence of each
        refit) and the limit-cycle stage (assessed and reset here).
    """

    def __init__(self, ctx, filt, regime, window, states, limit_cycle):
        self.ctx, self.config = ctx, ctx.config
        self.filt, self.regime, self.win, self.sm, self.lc = filt, regime, window, states, limit_cycle
        self.forecast = None
        self.held = None  # last estimate with a rotation while suspected or confirmed
        self.snap = ctx.segment_counts()  # counts at the last state change (in the estimate)
        self.snap_noise = []

    def snapshot(self):
        """The state changed: the counts and the noise the estimate reports, as of now."""
        self.snap = self.ctx.segment_counts()
        ekf = self.filt.ekf
        n = ekf.n if ekf is not None else 0
        sigma2 = self.ctx.sigma2
        self.snap_noise = [math.sqrt(sigma2(j)) for j in range(n)]

    def to_dict(self) -> dict:
        return {"forecast": copy_json(self.forecast), "held": None if self.held is None else self.held.to_dict(),
                "snap": dict(self.snap), "snap_noise": list(self.snap_noise)}

    @classmethod
    def from_dict(cls, d: dict, ctx, *stages) -> "Assessor":
        """Restore; ``ctx`` and ``stages`` as for the constructor."""
        a = cls(ctx, *stages)
        a.forecast = copy_json(d["forecast"])
        a.held = estimate_from_dict(d["held"])
        a.snap, a.snap_noise = dict(d["snap"]), list(d["snap_noise"])
        return a
    """Statistics, the state machine's evidence, forecast and the estimate."""

    def _stats(self):
        """Test statistics: z (likelihood ratio, last refit), rotating chi2, observed turned angle, n probes."""
        x = self.filt.ekf.x
        if self.filt.frozen:
            return 0.0, 0.0, 0.0, 0
        chi, k = _rotating_chi2(x, self.filt.ekf.P, self.filt.in_ekf, self.filt.ekf.n)
        return self.regime.record()["z_lr"], chi, self._turned(abs(float(x[-1]))), k

    def _turned(self, om):
        """The angle (rad) turned at |omega| = ``om`` (rad/s) while there were data since the onset."""
        on, t = self.regime.record()["onset"], self.filt.t_x
        # the angle turned while there were data: a rotation is seen, never inferred across a dropout
        turned = om * max(t - on - self.regime.gap_time(on, t), 0.0)
        # after a dropout that could hide 1/8 turn, the rotation must be seen again on twice the
        # angle the tests ask for (a fit can turn inside the dropout: docs/tracker.md, "Dropouts")
        t_big = self._big_gap_end(om)
        if t_big is not None:
            turned = min(turned, 0.5 * om * (t - t_big))
        return turned

    def _big_gap_end(self, om):
        """End (s) of the last dropout after the onset that could hide 1/8 turn at |omega| =
        ``om`` (rad/s), or None."""
        reg = self.regime.record()
        on = reg["onset"]
        big = [b for a, b in reg.get("gaps", []) if b > on and om * (b - max(a, on)) >= math.pi / 4]
        return big[-1] if big else None

    def _post_gap(self, om):
        """The rotation test on the data after the last dropout that could hide 1/8 turn alone
        (:func:`post_gap_test`), or None without such a dropout (or once a whole turn of data
        follows it: then the regime's fit is dominated by what was seen after it). Deferred:
        computed only if the state machine reads it (:class:`DeferredPostGap`)."""
        t_big = self._big_gap_end(om)
        if t_big is None or om * (self.filt.t_x - t_big) >= 2 * math.pi:
            return None
        return DeferredPostGap(lambda: self._post_gap_now(t_big))

    def _post_gap_now(self, t_big):
        T, Z, W, K = self.regime.window_arrays(t_big)
        if K < 6:
            return PostGap(0.0, 0, math.nan, math.inf)
        des = self.regime.speed_columns(t_big)
        lam = complex(self.filt.ekf.x[-2], self.filt.ekf.x[-1])
        return post_gap_test(T, Z, W, lam, self.config, X=des[0] if des is not None else None)

    def detect(self):
        """Hand the evidence of the last refit to the state machine; raise its alarms."""
        reg = self.regime.record()
        t = self.filt.t_x
        z_w, chi, turned, k = self._stats()
        om = self.filt.ekf.x[-1]
        moved = 0.0
        if reg["moving"] and not self.filt.frozen:
            # the stretch the rotation test looks at: from the onset, at least the last 32 bins
            # (a speed that turns round inside a short stretch moves little in it)
            t_from = min(reg["onset"], self.win.t[-1] - 32 * self.config.bin)
            change, se = self.win.speed_change(self.win.index(t_from))
            if speed_moves(change, se, self.config.speed_steady_rpm):
                moved = change
        om_ref = abs(om)  # a confirmed spiral: dropouts that could hide 1/8 turn at its rate
        if self.sm.state == CONFIRMED and self.sm.confirmed_period:
            om_ref = max(om_ref, 2 * math.pi / self.sm.confirmed_period)
        post = self._post_gap(om_ref) if reg["moving"] else None
        # the circularity test guards regimes without a dropout that could hide 1/8 turn (after
        # one, the fit may be an alias across it and the post-dropout test is the guard)
        lf = self.regime.last_fit() if reg["moving"] and not self.filt.frozen and post is None else None
        circ = Deferred(lambda: _circularity(lf)) if lf is not None else None
        P = self.filt.ekf.P
        ev = Evidence(t=t, z=z_w, chi=chi, k=k, omega=om, omega_std=math.sqrt(max(P[-1, -1], 0.0)),
                      alpha=float(self.filt.ekf.x[-2]), alpha_std=math.sqrt(max(P[-2, -2], 0.0)),
                      turned=turned, moving=reg["moving"], adequate=reg["adequate"], prev_sign=reg.get("prev_sign", 0),
                      noise_ready=self.ctx.noise_ready(), age_s=t - reg["t_start"],
                      data_s=t - max(reg["t_start"], self.regime.last_gap_end()), speed_moved_rpm=moved, post=post, circ=circ)
        was = self.sm.state
        out, forecast = self.sm.step(ev)
        for d in (post, circ):
            if d is not None:
                d.expire()  # what it was made of changes from here on
        if forecast:
            self._update_forecast()
        if self.sm.state == STEADY:
            self.forecast = None
            self.held = None
            self.lc.reset()
        elif self.sm.state == CONFIRMED:
            self._last_turn()
        for kind, what in out:
            if not kind:
                self.ctx.touch()
                continue
            if kind in ("suspected", "confirmed"):
                what = self._reason(what, z_w, turned)
            self.ctx.alarm(t, kind, self.probe_names(), what)
        if was == CONFIRMED or self.sm.state == CONFIRMED:
            self.check_limit()
        if self.sm.state != STEADY and not self.filt.frozen:
            self.ctx.touch()
            est = self.ctx.estimate()  # the rotation to hold if the filter restarts
            if math.isfinite(est.period_s) and math.isfinite(est.omega_std):
                self.held = est

    def _last_turn(self):
        """Growth from turn to turn and the limit cycle (:mod:`monitor.tracking.limitcycle`)."""
        om = abs(self.filt.ekf.x[-1]) if not self.filt.frozen else 0.0
        per = 2 * math.pi / om if om else (self.held.period_s if self.held is not None else math.nan)
        flt = self.filt
        self.lc.assess(flt.t_x, flt.ekf.n, per, kg=self._growth_quantile(), tol=self.config.limit_circle_tol)

    def _growth_quantile(self):
        return _quantile(self.config.growth_confidence)

    def check_limit(self):
        cfg = self.config
        f = self.forecast
        if self.sm.state != CONFIRMED or f is None or self.regime.record()["limit_alarm"]:
            return
        t = self.filt.t_x
        if f["t_s"] is not None and f["t_s"] - t <= cfg.limit_warning_s:
            self.regime.mark_limit_alarm()
            self.ctx.alarm(t, "limit", (f["probe"],), f"{f['probe']} forecast to reach {f['limit']:.0f} um pp in "
                                                   f"{max(f['t_s'] - t, 0.0) / 3600:.1f} h "
                                                   f"(90 % interval {self._fmt_h(f['t_lo_s'], t)} to "
                                                   f"{self._fmt_h(f['t_hi_s'], t)} h)")

    @staticmethod
    def _fmt_h(x, t):
        return "inf" if x is None else f"{max(x - t, 0.0) / 3600:.1f}"

    def probe_names(self):
        return tuple(self.ctx.probes[j] for j in range(len(self.ctx.probes)) if self.filt.in_ekf[j])

    def _reason(self, what, z_w, turned):
        x = self.filt.ekf.x
        om, al = x[-1], x[-2]
        per = 2 * math.pi / abs(om) if om else math.inf
        return (f"{what}: {'forward' if om > 0 else 'backward'}, period {per / 60:.1f} min, growth per turn "
                f"{math.exp(min(2 * math.pi * al / abs(om), 700)) if om else float('nan'):.2f}, "
                f"likelihood-ratio z {z_w:.1f}, "
                f"turned {turned / (2 * math.pi):.2f} turn")

    # ------------------------------------------------------------------ forecast

    def _update_forecast(self):
        cfg = self.config
        self.forecast = None
        if cfg.amplitude_limit_um_pp is None or self.filt.frozen:
            return
        x, P = self.filt.ekf.x, self.filt.ekf.P
        if x[-2] <= 0:
            return
        rng = np.random.default_rng([cfg.seed, self.filt.nbins])
        D = cfg.forecast_draws
        try:
            Lc = np.linalg.cholesky(P + np.eye(P.shape[0]) * 1e-18)
        except np.linalg.LinAlgError:
            w, V = np.linalg.eigh(P)
            Lc = V * np.sqrt(np.clip(w, 0, None))
        X = x[None, :] + rng.standard_normal((D, x.size)) @ Lc.T
        X[0] = x  # draw 0 is the point estimate
        lam = X[:, -2] + 1j * X[:, -1]
        L = cfg.amplitude_limit_um_pp / 2  # 0-peak limit of |z|
        H = cfg.forecast_horizon_s
        best_t = np.full(D, np.inf)
        best_probe = np.full(D, -1)
        for j in range(self.filt.ekf.n):
            if not self.filt.in_ekf[j]:
                continue
            i = 4 * j
            p = X[:, i] + 1j * X[:, i + 1]
            v = X[:, i + 2] + 1j * X[:, i + 3]
            r = v / lam
            c = p - r
            al = lam.real
            # earliest time the envelope |c| + |r| e^(alpha tau) can reach L; the crossing lies within a turn after it
            with np.errstate(divide="ignore", invalid="ignore"):
                te = np.where(abs(c) >= L, 0.0, np.log(np.maximum(L - abs(c), 1e-300) / abs(r)) / al)
            te = np.where((al > 0) & np.isfinite(te), np.maximum(te, 0.0), np.inf)
            per = 2 * math.pi / np.maximum(np.abs(lam.imag), 1e-12)
            s = np.linspace(0.0, 1.0, 65)[None, :]
            ok = np.isfinite(te) & (te <= H)
            tt = np.where(ok[:, None], te[:, None] + s * np.minimum(per, H)[:, None], 0.0)
            zz = c[:, None] + r[:, None] * np.exp(lam[:, None] * tt)
            hit = (np.abs(zz) >= L) & ok[:, None]
            first = np.where(hit.any(1), tt[np.arange(D), hit.argmax(1)], np.inf)
            if abs(p[0]) >= L:
                first[0] = 0.0
            better = first < best_t
            best_t = np.where(better, first, best_t)
            best_probe = np.where(better, j, best_probe)
        t = self.filt.t_x
        if not np.isfinite(best_t[0]) and not np.isfinite(best_t).any():
            return
        srt = np.sort(best_t)  # inf (never within the horizon) sorts last; quantiles by rank
        q = [float(srt[min(int(round(f * (D - 1))), D - 1)]) for f in (0.05, 0.5, 0.95)]
        j0 = int(best_probe[0]) if best_probe[0] >= 0 else int(np.bincount(best_probe[best_probe >= 0]).argmax())
        self.forecast = {"limit": float(cfg.amplitude_limit_um_pp), "probe": self.ctx.probes[j0],
                         "t_s": _num(t + float(q[1])), "t_lo_s": _num(t + float(q[0])), "t_hi_s": _num(t + float(q[2])),
                         "p": float(np.mean(np.isfinite(best_t))), "t_from": t, "horizon": H}

    # ------------------------------------------------------------------ estimate and alarms

    def known_period(self):
        """The period the tracker knows (s): the last confirmed one, else the regime's
        fitted one if plausible (at most twice the longest configured), else None."""
        if self.sm.confirmed_period:
            return self.sm.confirmed_period
        om = self.regime.omega()
        if om is not None:
            per = 2 * math.pi / abs(om)
            return per if per <= 2 * self.config.max_period_s else None
        return None

    def _limit_cycle_fields(self, growth, n):
        """limit_cycle_um_pp (per probe) and limit_cycle_period_s of the estimate: NaN unless
        the growth label is a limit cycle of the last turn's fit."""
        lc = self.lc
        if growth != LIMIT_CYCLE or lc.growth != LIMIT_CYCLE:
            return {}
        r = np.full(n, math.nan)
        r[: min(n, len(lc.radius_um_pp))] = lc.radius_um_pp[:n]
        return {"limit_cycle_um_pp": _ro(r), "limit_cycle_period_s": lc.turn_s}

    def _build_estimate(self):
        """The estimate now. Its arrays are computed when first read (:meth:`SpiralEstimate.deferred`),
        from copies of the filter's x and P."""
        seg = self.ctx.segment
        if self.filt.ekf is None or seg is None:
            return None
        reg = self.regime.record()
        cfg = self.config
        x, P = self.filt.ekf.x, self.filt.ekf.P
        n = self.filt.ekf.n
        m = x.size
        lam = complex(x[-2], x[-1])
        frozen = self.filt.frozen
        names = tuple(self.ctx.probes[:n])
        corr = None
        if self.regime.spd.active and self.win.speed and self.win.speed[-1][0]:
            w_now = self.win.speed[-1][1]  # the filter carries the vector at the reference speed
            corr = [self.regime.spd.correction(j, w_now) for j in range(n)]
        noise = self.snap_noise[:n] + [math.sqrt(self.ctx.sigma2(j)) for j in range(len(self.snap_noise), n)]
        onset = reg["onset"] if reg is not None else self.filt.t_x
        gap_s = float(self.filt.gap[1]) if self.filt.gap is not None else 0.0
        if (frozen or lam == 0) and self.held is not None and self.sm.state != STEADY:
            # suspected or confirmed, but the filter restarted (a dropout longer than the
            # longest period, a step, a new regime): the rotation holds at its last estimate
            h = self.held
            return replace(h, t=self.filt.t_x, state=self.sm.state, direction=self.sm.direction, probes=names,
                           position_um=_ro(_positions(x, n, corr)), noise_um=_ro(np.array(noise)),
                           segment=seg["id"], speed_rpm=seg["speed_rpm"], n_samples=self.snap["samples"],
                           n_outliers=self.snap["outliers"], n_rejected=self.snap["rejected"], gap_s=gap_s)
        x, P = x.copy(), P.copy()  # what the deferred arrays are computed from
        common = dict(t=self.filt.t_x, state=self.sm.state, direction=self.sm.direction, probes=names, t0=onset,
                      misfit_ratio=reg["misfit"], segment=seg["id"], speed_rpm=seg["speed_rpm"],
                      n_samples=self.snap["samples"], n_outliers=self.snap["outliers"],
                      n_rejected=self.snap["rejected"], gap_s=gap_s)
        if frozen or lam == 0:
            return SpiralEstimate.deferred(
                lambda: _frozen_arrays(x, P, n, corr, noise),
                direction_probability=math.nan, omega_rad_s=math.nan, omega_std=math.inf,
                period_s=math.nan, period_interval_s=(math.nan, math.nan), alpha_per_s=math.nan, alpha_std=math.inf,
                growth_per_turn=math.nan, growth="none", turned_rad=0.0, z_omega=0.0, rotating_chi2=0.0,
                forecast=None, limit_cycle_um_pp=None, limit_cycle_period_s=math.nan, **common)
        sd_w = math.sqrt(max(P[m - 1, m - 1], 0.0))
        sd_a = math.sqrt(max(P[m - 2, m - 2], 0.0))
        om, al = lam.imag, lam.real
        per = 2 * math.pi / abs(om) if om else math.inf
        lo_w, hi_w = abs(om) - 1.96 * sd_w, abs(om) + 1.96 * sd_w
        per_iv = (2 * math.pi / hi_w if hi_w > 0 else math.inf, 2 * math.pi / lo_w if lo_w > 0 else math.inf)
        gpt = math.exp(min(2 * math.pi * al / abs(om), 700.0)) if om else math.nan
        kg = self._growth_quantile()
        # growth: a sign only once the interval of alpha excludes zero, and never from an alpha
        # held at its search bound (its covariance there says nothing)
        at_bound = al - kg * sd_a <= -cfg.alpha_max or al + kg * sd_a >= cfg.alpha_grow_max
        z_w, turned = reg["z_lr"], self._turned(abs(om))  # as _stats (the filter is not frozen)
        lc = self.lc if self.sm.state == CONFIRMED and self.lc.growth is not None else None
        if self.sm.state == STEADY:
            growth = "none"
        elif lc is not None:
            growth = lc.growth  # the last turn's growth: a spiral that levelled off is a limit cycle
        elif at_bound or turned < 2 * math.pi * cfg.min_turn_growth:
            growth = "unknown"
        elif al - kg * sd_a > 0:
            growth = "growing"
        elif al + kg * sd_a < 0:
            growth = "decaying"
        elif om and abs(al) + kg * sd_a < math.log(1 + cfg.limit_circle_tol) * abs(om) / (2 * math.pi):
            growth = LIMIT_CYCLE
        else:
            growth = "unknown"
        fc = None
        f = self.forecast
        if f is not None and self.sm.state == CONFIRMED:
            fc = Forecast(limit_um_pp=f["limit"], probe=f["probe"], t_s=_fi(f["t_s"]), t_lo_s=_fi(f["t_lo_s"]),
                          t_hi_s=_fi(f["t_hi_s"]), p_within_horizon=f["p"], t_from=f["t_from"], horizon_s=f["horizon"])
        in_ekf, t_x = list(self.filt.in_ekf), self.filt.t_x
        lcf = self._limit_cycle_fields(growth, n)
        return SpiralEstimate.deferred(
            lambda: _rotating_arrays(x, P, n, corr, noise, in_ekf, t_x, onset),
            direction_probability=0.5 * math.erfc(-z_w / math.sqrt(2.0)), omega_rad_s=om, omega_std=sd_w,
            period_s=per, period_interval_s=per_iv, alpha_per_s=al, alpha_std=sd_a, growth_per_turn=gpt,
            growth=growth, turned_rad=turned, z_omega=z_w, forecast=fc,
            limit_cycle_um_pp=lcf.get("limit_cycle_um_pp"),
            limit_cycle_period_s=lcf.get("limit_cycle_period_s", math.nan), **common)
