"""Stages: binning into the window, and the extended Kalman filter around it.

A closed bin becomes a row of the window (:mod:`monitor.tracking.window`) and one EKF
update with all its probes (R = sigma^2 / (2 n) per component, each probe at its own mean
time). A dropout (no sample of any probe for longer than :meth:`FilterMixin._gap_threshold`)
is predicted across: the filter is time-aware, the data before it stay in the window,
and the state holds (docs/tracker.md, "Dropouts"). The whitened innovations go to the
change detector.
"""

from __future__ import annotations

import math

import numpy as np

from .ekf import FastEKF
from .regime import _TINY_VAR, new_regime
from .states import CONFIRMED


class FilterMixin:
    """Bins, dropouts, probes entering and leaving, and the EKF steps."""

    def _close_bin(self):
        out = self._binr.close()
        if out is None:
            return
        tb, rows, spd = out
        n_spd = sum(c[0] for c in rows.values())
        if self._win.t:
            d = max(tb, self._win.t[-1] + 1e-6) - self._win.t[-1]
            self._dt_typ = d if self._dt_typ is None else 0.95 * self._dt_typ + 0.05 * min(d, 10 * self._dt_typ)
        tb = self._win.append(tb, rows, spd, n_spd)
        self._nbins += 1
        if self._ekf is None:
            self._init_filter(tb, rows)
        else:
            new = [j for j in rows if not self._in_ekf[j]]
            if new:
                self._augment(new, rows)
            x = self._ekf.x
            dt = tb - self._t_x
            if not self._frozen and (abs(x[-2]) * dt > 2.0 or abs(x[-1]) * dt > 0.5 * math.pi):
                # a gap too long for one linearised step (e^(alpha dt) or a quarter turn):
                # the filter restarts from a refit of the regime's bins, this one included
                self._t_x = tb
                self._trim_window()
                if not self._refit("gap"):
                    self._new_regime_at(tb, reason="gap")
                self._after_bin(refitted=True)
                self._update_gates()
                self._touch()
                return
            self._ekf_predict(tb)
            try:
                self._ekf_update(tb, rows, spd)
            except np.linalg.LinAlgError:
                # a singular innovation covariance (a degenerate restart): restart from a refit
                self._counts["filter_restarts"] = self._counts.get("filter_restarts", 0) + 1
                if not self._refit("singular"):
                    self._new_regime_at(tb, reason="singular")
        self._trim_window()
        if self._sm.state == CONFIRMED:  # the limit-cycle stage's history (it outlives the regimes)
            self._lc.add(tb, rows, self._sigma2, self._sm.confirmed_period)
        self._after_bin()
        self._check_probes(tb)
        self._update_gates()
        self._touch()

    def _gap_threshold(self):
        """A dropout: no sample at all for longer than a sixteenth of the period (of the
        shortest period while none is estimated), at least 5 typical sample intervals and
        4 bins. It raises a ``gap`` alarm; the regime restarts only after a dropout longer
        than the longest configured period."""
        reg = self._reg
        per = self.config.min_period_s
        if reg is not None and reg["moving"] and reg["lam"] is not None and reg["lam"][1] != 0:
            per = min(max(per, 2 * math.pi / abs(reg["lam"][1])), self.config.max_period_s)
        return max(per / 16, 5 * (self._dt_typ or 0.0), 4 * self._bin_s)

    def _dropout(self, t_prev, t):
        """No sample of any probe from t_prev to t. The filter is time-aware: it predicts
        across the dropout (the next bin, or a refit when the step is too long to
        linearise), so the data before it are kept and the state holds. Only a dropout
        longer than ``max_period_s`` restarts the regime (from the first bin after it)."""
        if self._binr.open:
            self._close_bin()
        L = t - t_prev
        self._counts["gaps"] += 1
        self._gap = [t_prev, L]
        restart = L > self.config.max_period_s
        if restart:
            self._ekf = None
            self._in_ekf = [False] * len(self._probes)
            self._pending = [[] for _ in self._probes]
            self._pending_step = None
            self._forced_departure = None
            self._lost = [False] * len(self._probes)
            self._det.reset()
            self._frozen = True
            self._win.drop_before(len(self._win))
        elif self._reg is not None:
            self._reg["gaps"] = (self._reg.get("gaps", []) + [[t_prev, t]])[-16:]
        per = self._known_period()
        turns = f" = {L / per:.2f} turn" if per else ""
        self._alarm(t, "gap", self._probe_names() or tuple(self._probes),
                    f"dropout: no data for {L:.0f} s{turns} (from t={t_prev:.0f} s); "
                    + ("longer than the longest period: tracking restarts, " if restart else
                       "the filter predicts across it, ") + f"state held ({self._sm.state})")

    def _probe_timeout(self):
        return 0.5 * self.config.min_period_s

    def _check_probes(self, t):
        """A probe silent for half the shortest period while others report is dropped from
        the filter (its covariance would grow without bound); it re-enters when it returns."""
        tmo = self._probe_timeout()
        live = [k for k in range(len(self._probes)) if self._in_ekf[k] and self._last_seen[k] is not None
                and t - self._last_seen[k] <= tmo]
        if not live:
            return  # everything is silent: a gap, handled when data returns
        for k in range(len(self._probes)):
            if self._in_ekf[k] and k not in live:
                self._in_ekf[k] = False
                self._lost[k] = True
                i = 4 * k
                x, P = self._ekf.x, self._ekf.P
                P[i : i + 4, :] = 0.0
                P[:, i : i + 4] = 0.0
                P[i, i] = P[i + 1, i + 1] = 1e4
                P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
                x[i + 2] = x[i + 3] = 0.0
                self._pending[k] = []
                self._alarm(t, "probe", (self._probes[k],), f"probe {self._probes[k]} lost: no sample for "
                                                            f"{t - self._last_seen[k]:.0f} s, tracking goes on without it")

    def _probe_back(self, j, t):
        """A lost probe reports again: its old cells are dropped (it may come back with an
        offset), it re-enters the filter from its first bin."""
        self._lost[j] = False
        self._win.drop_probe(j)
        self._det.forget_probe(j)
        self._alarm(t, "probe", (self._probes[j],), f"probe {self._probes[j]} back: re-initialised from its new samples")

    def _init_filter(self, tb, rows):
        n = len(self._probes)
        self._ekf = FastEKF(n)
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        for j in range(n):
            i = 4 * j
            if j in rows:
                _, _, re, im = rows[j]
                x[i], x[i + 1] = re, im
                P[i, i] = P[i + 1, i + 1] = self._sigma2(j) / (2 * rows[j][0])
                self._in_ekf[j] = True
            else:
                P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        self._ekf.x, self._ekf.P = x, P
        self._frozen = True
        self._t_x = tb
        self._reg = new_regime(tb, self._nbins)

    def _v_prior(self):
        """Variance of a velocity component with no information: (1 um/s)^2."""
        return 1.0

    def _augment(self, new, rows):
        """Add probes seen for the first time (their p from this bin, v unknown)."""
        old = self._ekf
        n = len(self._probes)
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
            P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
        ekf = FastEKF(n)
        ekf.x, ekf.P = x, P
        self._ekf = ekf
        while len(self._in_ekf) < n:
            self._in_ekf.append(False)
        for j in new:
            i = 4 * j
            _, _, re, im = rows[j]
            # the prediction of a new probe is its first bin (its p is otherwise unknown)
            x[i], x[i + 1] = re, im
            self._in_ekf[j] = True
        self._reg["rows_at_refit"] = 0

    def _Q(self, dt):
        """Process noise (the diagonal of Q): the configured random walks, plus a random
        walk of the positions whose variance over a refit block equals the slow misfit of
        the last refit (a vector the model does not describe is followed instead of being
        gated out)."""
        cfg = self.config
        Q = np.zeros(self._ekf.x.size)
        q = self._reg.get("q_walk") if self._reg is not None else None
        for j in range(self._ekf.n):
            qj = cfg.q_centre_um**2 + (q[j] if q and j < len(q) else 0.0)
            if qj > 0:
                Q[4 * j] = Q[4 * j + 1] = qj * dt / 2
        if cfg.q_lambda > 0 and not self._frozen:
            Q[-2] = Q[-1] = cfg.q_lambda**2 * dt
        return Q

    def _ekf_predict(self, t):
        dt = t - self._t_x
        if dt > 0:
            self._ekf.step(dt, self._Q(dt))
            self._t_x = t

    def _ekf_update(self, tb, rows, speed=None):
        ekf = self._ekf
        probes = sorted(rows)
        deltas = [rows[j][1] - tb for j in probes]
        z = np.empty(2 * len(probes))
        Rd = np.empty(2 * len(probes))
        spd = self._spd if self._spd.active and speed is not None else None
        for i, j in enumerate(probes):
            n, _, re, im = rows[j]
            if spd is not None:  # the data less the speed term of the last refit
                c = spd.correction(j, speed)
                re, im = re - c.real, im - c.imag
            z[2 * i], z[2 * i + 1] = re, im
            Rd[2 * i] = Rd[2 * i + 1] = self._sigma2(j) / (2 * n)  # R: sigma^2 / (2 n) per component
        ekf.update(z, probes, deltas, Rd)
        P = ekf.P
        ekf.P = 0.5 * (P + P.T)
        if not self._frozen:
            self._clip_lambda()
        # whitened innovations for the departure detector (prior y and S of the update):
        # e = L^-1 y per probe, L the Cholesky factor of its 2 x 2 block of S
        y, S = ekf.y, ekf.S
        d = np.diagonal(S)
        l11 = np.sqrt(np.maximum(d[0::2], 1e-300))
        l21 = np.diagonal(S, 1)[0::2] / l11
        l22 = np.sqrt(np.maximum(d[1::2] - l21 * l21, 1e-300))
        e1 = y[0::2] / l11
        self._det.push_arrays(np.array(probes), e1 + 1j * ((y[1::2] - l21 * e1) / l22))

    def _clip_lambda(self):
        x = self._ekf.x
        cfg = self.config
        x[-2] = min(max(x[-2], -cfg.alpha_max), cfg.alpha_grow_max)
        x[-1] = min(max(x[-1], -cfg.omega_max), cfg.omega_max)
