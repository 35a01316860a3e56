"""Stage: the extended Kalman filter of the spiral model around the bins.

A closed bin (:class:`~monitor.tracking.window.Binner`) becomes a row of the window
(:mod:`monitor.tracking.window`) and one EKF update with all its probes (R = sigma^2 /
(2 n) per component, each probe at its own mean time). A dropout (no sample of any probe
for longer than :meth:`Filter.gap_threshold`) is predicted across: the filter is
time-aware, the data before it stay in the window, and the state holds (docs/tracker.md,
"Dropouts"). The whitened innovations go to the change detector, and after each bin the
regime stage (:class:`~monitor.tracking.regime.Regime`) decides on departures and refits.

:class:`Filter` owns the EKF (x, P at ``t_x``), which probes are in it, which are lost,
when each was last seen, the typical bin spacing, the bin count and the last dropout.
The other stages write x and P only through :meth:`Filter.restart`.
"""

from __future__ import annotations

import math

import numpy as np

from .ekf import FastEKF, ekf_from_dict, ekf_to_dict
from .regime import _TINY_VAR
from .states import CONFIRMED


def whiten(y, S):
    """Whitened innovations for the departure detector (the prior y and S of an update):
    e = L^-1 y per probe, L the Cholesky factor of its 2 x 2 block of S (a list of complex)."""
    out = []
    for i in range(0, len(y), 2):
        l11 = math.sqrt(max(S.item(i, i), 1e-300))
        l21 = S.item(i, i + 1) / l11
        l22 = math.sqrt(max(S.item(i + 1, i + 1) - l21 * l21, 1e-300))
        e1 = y.item(i) / l11
        out.append(e1 + 1j * ((y.item(i + 1) - l21 * e1) / l22))
    return out


class Filter:
    """Bins into the filter, dropouts, probes entering and leaving, and the EKF steps.

    Parameters
    ----------
    ctx : :class:`~monitor.tracking.tracker.TrackerContext`
        Configuration, probe names, noise variance, the counters (gaps, restarts), alarms
        and ``touch``.
    n : int
        Probes so far.
    binner, window : :class:`~monitor.tracking.window.Binner`, :class:`~monitor.tracking.window.Window`
        The open bin, closed here into a row of the window.
    detector : :class:`~monitor.tracking.detector.ChangeDetector`
        Fed with the whitened innovations; reset at a restart.
    states : :class:`~monitor.tracking.states.StateMachine`
        State and confirmed period (read only).
    limit_cycle : :class:`~monitor.tracking.limitcycle.LimitCycle`
        Fed with the bins of a confirmed spiral.

    The stages that hold the filter are given by :meth:`wire`: the gate (refreshed after
    each bin, cleared at a restart), the regime (its record, read only; the window's
    trim, refits, new regimes and dropouts; the decisions after each bin) and the
    assessment (the period and the probes a ``gap`` alarm names).
    """

    def __init__(self, ctx, n: int, binner, window, detector, states, limit_cycle):
        self.ctx = ctx
        self.binr, self.win, self.det, self.sm, self.lc = binner, window, detector, states, limit_cycle
        self.gate = self.regime = self.assess = None  # wire()
        self.ekf = None
        self.in_ekf = [False] * n
        self.t_x = None  # time of the filter's state, s
        self.frozen = True  # lambda is not estimated (a steady or straight-line regime)
        self.last_seen = [None] * n
        self.lost = [False] * n  # probe silent while others report (dropped from the filter)
        self.dt_typ = None  # typical time between bins (EWMA), s
        self.nbins = 0
        self.gap = None  # last dropout of the segment: [t_from, length]

    def wire(self, gate, regime, assess):
        """The stages that hold the filter (built after it): the gate, the regime, the assessment."""
        self.gate, self.regime, self.assess = gate, regime, assess

    def add_probe(self):
        self.in_ekf.append(False)
        self.last_seen.append(None)
        self.lost.append(False)

    def pos(self, j):
        x = self.ekf.x
        return complex(x.item(4 * j), x.item(4 * j + 1))

    def restart(self, x, P, frozen=None):
        """The one way other stages write the filter's state: x and P (at ``t_x``) replaced,
        and whether lambda is estimated (``frozen``, unchanged if None)."""
        ekf = self.ekf
        ekf.x, ekf.P = x, P
        if frozen is not None:
            self.frozen = frozen

    # ------------------------------------------------------------------ bins

    def close_bin(self):
        out = self.binr.close()
        if out is None:
            return
        tb, rows, spd = out
        win = self.win
        n_spd = sum(c[0] for c in rows.values())
        if win.t:
            d = max(tb, win.t[-1] + 1e-6) - win.t[-1]
            self.dt_typ = d if self.dt_typ is None else 0.95 * self.dt_typ + 0.05 * min(d, 10 * self.dt_typ)
        tb = win.append(tb, rows, spd, n_spd)
        self.nbins += 1
        regime = self.regime
        if self.ekf is None:
            self._init_filter(tb, rows)
        else:
            new = [j for j in rows if not self.in_ekf[j]]
            if new:
                self._augment(new, rows)
            x = self.ekf.x
            dt = tb - self.t_x
            if not self.frozen and (abs(x[-2]) * dt > 2.0 or abs(x[-1]) * dt > 0.5 * math.pi):
                # a gap too long for one linearised step (e^(alpha dt) or a quarter turn):
                # the filter restarts from a refit of the regime's bins, this one included
                self.t_x = tb
                regime.trim_window()
                if not regime.refit("gap"):
                    regime.new_regime_at(tb, reason="gap")
                regime.after_bin(refitted=True)
                self.gate.refresh()
                self.ctx.touch()
                return
            self.predict(tb)
            try:
                self._update(tb, rows, spd)
            except np.linalg.LinAlgError:
                # a singular innovation covariance (a degenerate restart): restart from a refit
                self.ctx.count("filter_restarts")
                if not regime.refit("singular"):
                    regime.new_regime_at(tb, reason="singular")
        regime.trim_window()
        sm = self.sm
        if sm.state == CONFIRMED:  # the limit-cycle stage's history (it outlives the regimes)
            self.lc.add(tb, rows, self.ctx.sigma2, sm.confirmed_period)
        regime.after_bin()
        self._check_probes(tb)
        self.gate.refresh()
        self.ctx.touch()

    # ------------------------------------------------------------------ dropouts and probes

    def gap_threshold(self, per=None):
        """A dropout: no sample at all for longer than a sixteenth of the shortest configured
        period (of ``per``, s, if given), at least 5 typical sample intervals and 4 bins.
        Every dropout is kept in the regime (``reg["gaps"]``): a rotation is never counted as
        seen across one. A ``gap`` alarm is raised only for dropouts longer than the
        threshold at the regime's estimated period (:meth:`alarm_threshold`); the regime
        restarts only after a dropout longer than the longest configured period."""
        cfg = self.ctx.config
        return max((cfg.min_period_s if per is None else per) / 16, 5 * (self.dt_typ or 0.0), 4 * cfg.bin)

    def alarm_threshold(self):
        """:meth:`gap_threshold` at the period of the moving regime's rotation (within the
        configured periods; the shortest while none is estimated), s."""
        cfg = self.ctx.config
        om = self.regime.omega()
        per = cfg.min_period_s
        if om is not None:
            per = min(max(per, 2 * math.pi / abs(om)), cfg.max_period_s)
        return self.gap_threshold(per)

    def dropout(self, t_prev, t):
        """No sample of any probe from t_prev to t. The filter is time-aware: it predicts
        across the dropout (the next bin, or a refit when the step is too long to
        linearise), so the data before it are kept and the state holds. Only a dropout
        longer than ``max_period_s`` restarts the regime (from the first bin after it)."""
        ctx = self.ctx
        L = t - t_prev
        if L <= self.alarm_threshold():
            # short at the regime's slow rotation, yet a fit may later turn faster inside it
            # (a line oscillation fitted as a fast spiral): kept for the rotation tests only
            self.regime.add_gap(t_prev, t)
            return
        if self.binr.open:
            self.close_bin()
        ctx.count("gaps")
        self.gap = [t_prev, L]
        restart = L > ctx.config.max_period_s
        n = len(ctx.probes)
        if restart:
            self.ekf = None
            self.in_ekf = [False] * n
            self.gate.clear()
            self.lost = [False] * n
            self.det.reset()
            self.frozen = True
            self.win.drop_before(len(self.win))
        else:
            self.regime.add_gap(t_prev, t)
        per = self.assess.known_period()
        turns = f" = {L / per:.2f} turn" if per else ""
        ctx.alarm(t, "gap", self.assess.probe_names() or tuple(ctx.probes),
                  f"dropout: no data for {L:.0f} s{turns} (from t={t_prev:.0f} s); "
                  + ("longer than the longest period: tracking restarts, " if restart else
                     "the filter predicts across it, ") + f"state held ({self.sm.state})")

    def _probe_timeout(self):
        return 0.5 * self.ctx.config.min_period_s

    def _check_probes(self, t):
        """A probe silent for half the shortest period while others report is dropped from
        the filter (its covariance would grow without bound); it re-enters when it returns."""
        ctx = self.ctx
        tmo = self._probe_timeout()
        n = len(ctx.probes)
        live = [k for k in range(n) if self.in_ekf[k] and self.last_seen[k] is not None
                and t - self.last_seen[k] <= tmo]
        if not live:
            return  # everything is silent: a gap, handled when data returns
        for k in range(n):
            if self.in_ekf[k] and k not in live:
                self.in_ekf[k] = False
                self.lost[k] = True
                i = 4 * k
                x, P = self.ekf.x, self.ekf.P
                P[i : i + 4, :] = 0.0
                P[:, i : i + 4] = 0.0
                P[i, i] = P[i + 1, i + 1] = 1e4
                P[i + 2, i + 2] = P[i + 3, i + 3] = self.v_prior()
                x[i + 2] = x[i + 3] = 0.0
                self.gate.drop_pending(k)
                ctx.alarm(t, "probe", (ctx.probes[k],), f"probe {ctx.probes[k]} lost: no sample for "
                                                        f"{t - self.last_seen[k]:.0f} s, tracking goes on without it")

    def probe_back(self, j, t):
        """A lost probe reports again: its old cells are dropped (it may come back with an
        offset), it re-enters the filter from its first bin."""
        ctx = self.ctx
        self.lost[j] = False
        self.win.drop_probe(j)
        self.det.forget_probe(j)
        ctx.alarm(t, "probe", (ctx.probes[j],), f"probe {ctx.probes[j]} back: re-initialised from its new samples")

    # ------------------------------------------------------------------ the filter

    def _init_filter(self, tb, rows):
        sigma2 = self.ctx.sigma2
        n = len(self.ctx.probes)
        self.ekf = FastEKF(n)
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        for j in range(n):
            i = 4 * j
            if j in rows:
                _, _, re, im = rows[j]
                x[i], x[i + 1] = re, im
                P[i, i] = P[i + 1, i + 1] = sigma2(j) / (2 * rows[j][0])
                self.in_ekf[j] = True
            else:
                P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self.v_prior()
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        self.ekf.x, self.ekf.P = x, P
        self.frozen = True
        self.t_x = tb
        self.regime.start(tb, self.nbins)

    def v_prior(self):
        """Variance of a velocity component with no information: (1 um/s)^2."""
        return 1.0

    def _augment(self, new, rows):
        """Add probes seen for the first time (their p from this bin, v unknown)."""
        old = self.ekf
        n = len(self.ctx.probes)
        m_old = old.x.size
        n_old = (m_old - 2) // 4
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        x[: 4 * n_old] = old.x[: 4 * n_old]
        x[-2:] = old.x[-2:]
        idx = list(range(4 * n_old)) + [4 * n, 4 * n + 1]
        P[np.ix_(idx, idx)] = old.P
        for j in range(n_old, n):
            i = 4 * j
            P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self.v_prior()
        ekf = FastEKF(n)
        ekf.x, ekf.P = x, P
        self.ekf = ekf
        while len(self.in_ekf) < n:
            self.in_ekf.append(False)
        for j in new:
            i = 4 * j
            _, _, re, im = rows[j]
            # the prediction of a new probe is its first bin (its p is otherwise unknown)
            x[i], x[i + 1] = re, im
            self.in_ekf[j] = True
        self.regime.request_refit()

    def _Q(self, dt):
        """Process noise (the diagonal of Q): the configured random walks, plus a random
        walk of the positions whose variance over a refit block equals the slow misfit of
        the last refit (a vector the model does not describe is followed instead of being
        gated out)."""
        cfg = self.ctx.config
        Q = np.zeros(self.ekf.x.size)
        reg = self.regime.record()
        q = reg.get("q_walk") if reg is not None else None
        for j in range(self.ekf.n):
            qj = cfg.q_centre_um**2 + (q[j] if q and j < len(q) else 0.0)
            if qj > 0:
                Q[4 * j] = Q[4 * j + 1] = qj * dt / 2
        if cfg.q_lambda > 0 and not self.frozen:
            Q[-2] = Q[-1] = cfg.q_lambda**2 * dt
        return Q

    def predict(self, t):
        dt = t - self.t_x
        if dt > 0:
            self.ekf.step(dt, self._Q(dt))
            self.t_x = t

    def _update(self, tb, rows, speed=None):
        sigma2 = self.ctx.sigma2
        ekf = self.ekf
        probes = sorted(rows)
        deltas = [rows[j][1] - tb for j in probes]
        z, Rd = [], []
        st = self.regime.spd
        st = st if st.active and speed is not None else None
        for j in probes:
            n, _, re, im = rows[j]
            if st is not None:  # the data less the speed term of the last refit
                c = st.correction(j, speed)
                re, im = re - c.real, im - c.imag
            z += (re, im)
            r = sigma2(j) / (2 * n)  # R: sigma^2 / (2 n) per component
            Rd += (r, r)
        ekf.update(np.array(z, float), probes, deltas, np.array(Rd))
        P = ekf.P
        ekf.P = 0.5 * (P + P.T)
        if not self.frozen:
            self._clip_lambda()
        self.det.push_arrays(np.array(probes), np.array(whiten(ekf.y, ekf.S)))

    def _clip_lambda(self):
        x = self.ekf.x
        cfg = self.ctx.config
        x[-2] = min(max(x.item(-2), -cfg.alpha_max), cfg.alpha_grow_max)
        x[-1] = min(max(x.item(-1), -cfg.omega_max), cfg.omega_max)

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"ekf": None if self.ekf is None else ekf_to_dict(self.ekf), "in_ekf": list(self.in_ekf),
                "t_x": self.t_x, "frozen": self.frozen, "last_seen": list(self.last_seen), "lost": list(self.lost),
                "dt_typ": self.dt_typ, "nbins": self.nbins, "gap": None if self.gap is None else list(self.gap)}

    @classmethod
    def from_dict(cls, d: dict, ctx, *stages) -> "Filter":
        """Restore; ``ctx`` and ``stages`` as for the constructor (then :meth:`wire`)."""
        f = cls(ctx, len(d["in_ekf"]), *stages)
        f.ekf = None if d["ekf"] is None else ekf_from_dict(d["ekf"])
        f.in_ekf, f.t_x, f.frozen = list(d["in_ekf"]), d["t_x"], d["frozen"]
        f.last_seen, f.lost = list(d["last_seen"]), list(d["lost"])
        f.dt_typ, f.nbins = d["dt_typ"], d["nbins"]
        f.gap = None if d["gap"] is None else list(d["gap"])
        return f
