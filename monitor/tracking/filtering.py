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

    ``tr`` is the tracker that composes the stages (configuration, noise, window, gate,
    regime, detector, alarms)."""

    def __init__(self, tr, n: int):
        self.tr = tr
        self.ekf = None
        self.in_ekf = [False] * n
        self.t_x = None  # time of the filter's state, s
        self.frozen = True  # lambda is not estimated (a steady or straight-line regime)
        self.last_seen = [None] * n
        self.lost = [False] * n  # probe silent while others report (dropped from the filter)
        self.dt_typ = None  # typical time between bins (EWMA), s
        self.nbins = 0
        self.gap = None  # last dropout of the segment: [t_from, length]

    def add_probe(self):
        self.in_ekf.append(False)
        self.last_seen.append(None)
        self.lost.append(False)

    def pos(self, j):
        x = self.ekf.x
        return complex(x.item(4 * j), x.item(4 * j + 1))

    # ------------------------------------------------------------------ bins

    def close_bin(self):
        tr = self.tr
        out = tr._binr.close()
        if out is None:
            return
        tb, rows, spd = out
        win = tr._win
        n_spd = sum(c[0] for c in rows.values())
        if win.t:
            d = max(tb, win.t[-1] + 1e-6) - win.t[-1]
            self.dt_typ = d if self.dt_typ is None else 0.95 * self.dt_typ + 0.05 * min(d, 10 * self.dt_typ)
        tb = win.append(tb, rows, spd, n_spd)
        self.nbins += 1
        regime = tr.regime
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
                tr.gate.refresh()
                tr._touch()
                return
            self.predict(tb)
            try:
                self._update(tb, rows, spd)
            except np.linalg.LinAlgError:
                # a singular innovation covariance (a degenerate restart): restart from a refit
                tr._counts["filter_restarts"] = tr._counts.get("filter_restarts", 0) + 1
                if not regime.refit("singular"):
                    regime.new_regime_at(tb, reason="singular")
        regime.trim_window()
        if tr._sm.state == CONFIRMED:  # the limit-cycle stage's history (it outlives the regimes)
            tr._lc.add(tb, rows, tr._sigma2, tr._sm.confirmed_period)
        regime.after_bin()
        self._check_probes(tb)
        tr.gate.refresh()
        tr._touch()

    # ------------------------------------------------------------------ dropouts and probes

    def gap_threshold(self, per=None):
        """A dropout: no sample at all for longer than a sixteenth of the shortest configured
        period (of ``per``, s, if given), at least 5 typical sample intervals and 4 bins.
        Every dropout is kept in the regime (``reg["gaps"]``): a rotation is never counted as
        seen across one. A ``gap`` alarm is raised only for dropouts longer than the
        threshold at the regime's estimated period (:meth:`alarm_threshold`); the regime
        restarts only after a dropout longer than the longest configured period."""
        tr = self.tr
        return max((tr.config.min_period_s if per is None else per) / 16, 5 * (self.dt_typ or 0.0), 4 * tr._bin_s)

    def alarm_threshold(self):
        """:meth:`gap_threshold` at the period of the moving regime's rotation (within the
        configured periods; the shortest while none is estimated), s."""
        tr = self.tr
        reg = tr.regime.reg
        per = tr.config.min_period_s
        if reg is not None and reg["moving"] and reg["lam"] is not None and reg["lam"][1] != 0:
            per = min(max(per, 2 * math.pi / abs(reg["lam"][1])), tr.config.max_period_s)
        return self.gap_threshold(per)

    def dropout(self, t_prev, t):
        """No sample of any probe from t_prev to t. The filter is time-aware: it predicts
        across the dropout (the next bin, or a refit when the step is too long to
        linearise), so the data before it are kept and the state holds. Only a dropout
        longer than ``max_period_s`` restarts the regime (from the first bin after it)."""
        tr = self.tr
        L = t - t_prev
        if L <= self.alarm_threshold():
            # short at the regime's slow rotation, yet a fit may later turn faster inside it
            # (a line oscillation fitted as a fast spiral): kept for the rotation tests only
            tr.regime.add_gap(t_prev, t)
            return
        if tr._binr.open:
            self.close_bin()
        tr._counts["gaps"] += 1
        self.gap = [t_prev, L]
        restart = L > tr.config.max_period_s
        n = len(tr._probes)
        if restart:
            self.ekf = None
            self.in_ekf = [False] * n
            tr.gate.clear()
            self.lost = [False] * n
            tr._det.reset()
            self.frozen = True
            tr._win.drop_before(len(tr._win))
        else:
            tr.regime.add_gap(t_prev, t)
        per = tr.assess._known_period()
        turns = f" = {L / per:.2f} turn" if per else ""
        tr._alarm(t, "gap", tr.assess._probe_names() or tuple(tr._probes),
                  f"dropout: no data for {L:.0f} s{turns} (from t={t_prev:.0f} s); "
                  + ("longer than the longest period: tracking restarts, " if restart else
                     "the filter predicts across it, ") + f"state held ({tr._sm.state})")

    def _probe_timeout(self):
        return 0.5 * self.tr.config.min_period_s

    def _check_probes(self, t):
        """A probe silent for half the shortest period while others report is dropped from
        the filter (its covariance would grow without bound); it re-enters when it returns."""
        tr = self.tr
        tmo = self._probe_timeout()
        n = len(tr._probes)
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
                tr.gate.pending[k] = []
                tr._alarm(t, "probe", (tr._probes[k],), f"probe {tr._probes[k]} lost: no sample for "
                                                        f"{t - self.last_seen[k]:.0f} s, tracking goes on without it")

    def probe_back(self, j, t):
        """A lost probe reports again: its old cells are dropped (it may come back with an
        offset), it re-enters the filter from its first bin."""
        tr = self.tr
        self.lost[j] = False
        tr._win.drop_probe(j)
        tr._det.forget_probe(j)
        tr._alarm(t, "probe", (tr._probes[j],), f"probe {tr._probes[j]} back: re-initialised from its new samples")

    # ------------------------------------------------------------------ the filter

    def _init_filter(self, tb, rows):
        tr = self.tr
        n = len(tr._probes)
        self.ekf = FastEKF(n)
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        for j in range(n):
            i = 4 * j
            if j in rows:
                _, _, re, im = rows[j]
                x[i], x[i + 1] = re, im
                P[i, i] = P[i + 1, i + 1] = tr._sigma2(j) / (2 * rows[j][0])
                self.in_ekf[j] = True
            else:
                P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self.v_prior()
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        self.ekf.x, self.ekf.P = x, P
        self.frozen = True
        self.t_x = tb
        tr.regime.start(tb, self.nbins)

    def v_prior(self):
        """Variance of a velocity component with no information: (1 um/s)^2."""
        return 1.0

    def _augment(self, new, rows):
        """Add probes seen for the first time (their p from this bin, v unknown)."""
        old = self.ekf
        n = len(self.tr._probes)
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
        self.tr.regime.reg["rows_at_refit"] = 0

    def _Q(self, dt):
        """Process noise (the diagonal of Q): the configured random walks, plus a random
        walk of the positions whose variance over a refit block equals the slow misfit of
        the last refit (a vector the model does not describe is followed instead of being
        gated out)."""
        cfg = self.tr.config
        Q = np.zeros(self.ekf.x.size)
        reg = self.tr.regime.reg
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
        tr = self.tr
        ekf = self.ekf
        probes = sorted(rows)
        deltas = [rows[j][1] - tb for j in probes]
        z, Rd = [], []
        st = tr.regime.spd
        st = st if st.active and speed is not None else None
        for j in probes:
            n, _, re, im = rows[j]
            if st is not None:  # the data less the speed term of the last refit
                c = st.correction(j, speed)
                re, im = re - c.real, im - c.imag
            z += (re, im)
            r = tr._sigma2(j) / (2 * n)  # R: sigma^2 / (2 n) per component
            Rd += (r, r)
        ekf.update(np.array(z, float), probes, deltas, np.array(Rd))
        P = ekf.P
        ekf.P = 0.5 * (P + P.T)
        if not self.frozen:
            self._clip_lambda()
        tr._det.push_arrays(np.array(probes), np.array(whiten(ekf.y, ekf.S)))

    def _clip_lambda(self):
        x = self.ekf.x
        cfg = self.tr.config
        x[-2] = min(max(x.item(-2), -cfg.alpha_max), cfg.alpha_grow_max)
        x[-1] = min(max(x.item(-1), -cfg.omega_max), cfg.omega_max)

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"ekf": None if self.ekf is None else ekf_to_dict(self.ekf), "in_ekf": list(self.in_ekf),
                "t_x": self.t_x, "frozen": self.frozen, "last_seen": list(self.last_seen), "lost": list(self.lost),
                "dt_typ": self.dt_typ, "nbins": self.nbins, "gap": None if self.gap is None else list(self.gap)}

    @classmethod
    def from_dict(cls, tr, d: dict) -> "Filter":
        f = cls(tr, len(d["in_ekf"]))
        f.ekf = None if d["ekf"] is None else ekf_from_dict(d["ekf"])
        f.in_ekf, f.t_x, f.frozen = list(d["in_ekf"]), d["t_x"], d["frozen"]
        f.last_seen, f.lost = list(d["last_seen"]), list(d["lost"])
        f.dt_typ, f.nbins = d["dt_typ"], d["nbins"]
        f.gap = None if d["gap"] is None else list(d["gap"])
        return f
