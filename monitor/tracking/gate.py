"""Stage: the gate, and what a run of gated-out samples is (an outlier, a step, a departure).

A sample is tested against the filter's prediction of its probe with a chi2 test (2 dof)
at ``gate_probability``, once the noise of the probe is known (before that there is no
gate). The innovation covariance holds H P H^T, the noise and the slow misfit of the last
refit. A run of ``step_run`` outliers that a straight line explains is a step (the run
sits at a new level) or a departure (the run moves: the vector left the model), see
docs/tracker.md. Every gate decision also feeds the data-quality stage.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gammaincc

from .ekf import _H, _hx, _phi1


class GateMixin:
    """Gate and step logic of :class:`~monitor.tracking.tracker.SpiralTracker`."""

    def _pos(self, j):
        x = self._ekf.x
        return complex(x[4 * j], x[4 * j + 1])

    def _update_gates(self):
        """Cache, per probe in the filter, the prediction and the inverse innovation covariance."""
        x, P = self._ekf.x, self._ekf.P
        lam = complex(x[-2], x[-1])
        for j in range(len(self._probes)):
            if not self._in_ekf[j]:
                continue
            k = 4 * j
            mis = self._reg["misfit_um2"][j] if self._reg is not None and j < len(self._reg["misfit_um2"]) else 0.0
            s2 = (self._sigma2(j) + mis) / 2  # noise, and the slow misfit of the model (last refit)
            a, b, d = P[k, k] + s2, P[k, k + 1], P[k + 1, k + 1] + s2
            self._gate_cache[j] = (complex(x[k], x[k + 1]), complex(x[k + 2], x[k + 3]), lam, a, b, d,
                                   0.5 * (P[k + 2, k + 2] + P[k + 3, k + 3]))

    def _gate_d2(self, j, t, z):
        """Mahalanobis distance^2 (2 dof) of a sample from the prediction of its probe."""
        p, v, lam, a, b, d, pvv = self._gate_cache[j]
        tau = t - self._t_x
        if tau > 8 * self._bin_s:
            return self._gate_d2_full(j, tau, z)
        if tau:
            p = p + _phi1(lam, tau) * v
            g = pvv * tau * tau  # growth of the position variance with the velocity's
            a, d = a + g, d + g
        yr, yi = z.real - p.real, z.imag - p.imag
        return (d * yr * yr - 2 * b * yr * yi + a * yi * yi) / (a * d - b * b)

    def _gate_d2_full(self, j, tau, z):
        """d2 with the covariance propagated over a long gap (J P J^T)."""
        x, P = self._ekf.x, self._ekf.P
        H = _H(x, [j], [tau])
        mis = self._reg["misfit_um2"][j] if j < len(self._reg["misfit_um2"]) else 0.0
        S = H @ P @ H.T + np.eye(2) * ((self._sigma2(j) + mis) / 2)
        y = z - complex(*_hx(x, [j], [tau]))
        yv = np.array([y.real, y.imag])
        return float(yv @ np.linalg.solve(S, yv))

    def _quality(self, j, t, rejected):
        """Feed the data-quality stage; a probe whose samples are mostly rejected is reported."""
        what = self._pq.record(j, rejected)
        if what == "bad":
            name = self._probes[j]
            self._alarm(t, "data", (name,), f"probe {name}: {100 * self._pq.frac[j]:.0f} % of its recent samples "
                                            f"rejected by the gate (noise {math.sqrt(self._sigma2(j)):.2f} um): bad "
                                            "samples, or the tracker has lost this probe")
        elif what == "good":
            self._touch()

    def _outlier(self, j, t, z, spd=None):
        self._outl[j] += 1
        self._counts["outliers"] += 1
        self._seg_counts["outliers"] += 1
        pend = self._pending[j]
        pend.append((t, z, spd))
        run = self.config.step_run
        if len(pend) < run:
            return
        if self._reg is not None and self._reg["moving"] and all(
                len(self._pending[k]) >= run or self._last_good[k] is None or self._last_good[k] <= pend[0][0]
                for k in self._active_probes(t)):
            # the vector moves and the model has lost it (a young fit, a changed spiral): the run
            # is data, and the regime is refitted with it (a jump becomes a new regime there)
            self._depart_with_pending(pend[0][0])
            return
        # consistent run: a straight line through the run explains it within the gate
        ts = np.array([p[0] for p in pend])
        spd = self._spd if self._spd.active else None  # the run less the speed term, as the gate saw it
        zs = np.array([p[1] - (spd.correction(j, p[2]) if spd is not None and p[2] is not None else 0j) for p in pend])
        tm = ts.mean()
        A = np.column_stack([np.ones_like(ts), ts - tm])
        coef = np.linalg.lstsq(A, zs, rcond=None)[0]
        r = zs - A @ coef
        s2 = self._sigma2(j)
        if np.max(np.abs(r) ** 2) * 2 / s2 > self._gate:
            pend.pop(0)  # not a step: the oldest was a plain outlier
            return
        # a departure (the run itself moves: the vector left continuously) or a step (the run
        # sits at a new level, its spread is noise)?
        q = float(np.sum(np.abs(zs - zs.mean()) ** 2)) / s2
        moves = gammaincc(ts.size - 1, q) < self.config.motion_probability
        # the jump: the run's mean against the prediction there, in units of the gate radius
        p, v, lam = self._gate_cache[j][:3]
        jump = abs(zs.mean() - (p + _phi1(lam, tm - self._t_x) * v)) / math.sqrt(self._gate * s2 / 2)
        if moves or jump < 3.0 or self._forced_departure is not None:
            # the vector left the model continuously, or by too little to call it a step: the
            # run is data; the refit decides (a small step is a fast exponential approach)
            self._depart_with_pending(ts[0])
            return
        # a step: of this probe alone (an offset, a re-gapped probe) when the others still follow
        # the model, of the vector otherwise (resolved in _resolve_step)
        self._step_candidate(j)

    def _depart_with_pending(self, t_first):
        """The vector left the model continuously: every probe's run of gated samples is data
        (a step under way is part of the same departure), and the next bin handles the departure."""
        self._forced_departure = t_first if self._forced_departure is None else min(self._forced_departure, t_first)
        self._pending_step = None
        for k in range(len(self._pending)):
            if self._pending[k]:
                self._pending_to_bin(k)

    def _active_probes(self, t):
        """Probes seen within the last 4 bins or 4 of their own sample intervals."""
        win = 8 * self._bin_s
        return [k for k in range(len(self._probes)) if self._in_ekf[k] and self._last_seen[k] is not None
                and t - self._last_seen[k] <= win]

    def _step_candidate(self, j):
        t_first = self._pending[j][0][0]
        ps = self._pending_step
        if ps is None:
            ps = self._pending_step = {"t": t_first, "stepped": [], "clean": []}
        if j not in ps["stepped"]:
            ps["stepped"].append(j)
        ps["t"] = min(ps["t"], t_first)
        self._resolve_step()

    def _pending_step_seen(self, j, t):
        ps = self._pending_step
        if j not in ps["stepped"] and j not in ps["clean"] and t > ps["t"]:
            ps["clean"].append(j)
            self._resolve_step()

    def _resolve_step(self):
        ps = self._pending_step
        t = self._t_last
        active = self._active_probes(t)
        undecided = [k for k in active if k not in ps["stepped"] and k not in ps["clean"]]
        if undecided and t - ps["t"] < 8 * self._bin_s:
            return
        self._pending_step = None
        stepped = ps["stepped"]
        names = tuple(self._probes[k] for k in stepped)
        self._counts["steps"] += 1
        if ps["clean"]:
            # a subset of probes stepped: re-initialise their positions, keep the regime
            for k in stepped:
                self._reinit_probe(k)
            self._alarm(t, "step", names, f"step on {', '.join(names)} at t={ps['t']:.0f} s: new centre for "
                                          f"{'this probe' if len(names) == 1 else 'these probes'}")
        else:
            self._regime_step(ps["t"], stepped)
            self._alarm(t, "step", names, f"step at t={ps['t']:.0f} s on all probes: new regime (vector moved "
                                          "abruptly, not a rotation)")

    def _pending_to_bin(self, k):
        """Move probe k's pending (gated) samples into the open bin as data."""
        for (t, z, spd) in self._pending[k]:
            self._binr.add(k, t, z, spd)
            self._outl[k] -= 1
            self._counts["outliers"] -= 1
            self._seg_counts["outliers"] -= 1
        self._pending[k] = []

    def _reinit_probe(self, k):
        """New centre for probe k: drop its past cells, reset its position in the filter."""
        t_first = self._pending[k][0][0] if self._pending[k] else self._t_last
        self._win.drop_probe(k)
        self._det.forget_probe(k)
        zs = [p[1] for p in self._pending[k]]
        z0 = sum(zs) / len(zs) if zs else self._pos(k)
        x, P = self._ekf.x, self._ekf.P
        i = 4 * k
        P[i : i + 2, :] = 0.0
        P[:, i : i + 2] = 0.0
        P[i, i] = P[i + 1, i + 1] = 1e4
        x[i], x[i + 1] = z0.real, z0.imag
        self._pending_to_bin(k)
        self._update_gates()
        self._reg["rows_at_refit"] = 0  # refit at the next bin
        self._reg["hints"].append(t_first)

    def _regime_step(self, t_first, stepped):
        """All probes stepped at t_first: a fresh regime starts there; the gated samples are its data."""
        self._new_regime_at(t_first, reason="step")
        for k in stepped:
            zs = [p[1] for p in self._pending[k]]
            if zs:
                z0 = sum(zs) / len(zs)
                i = 4 * k
                self._ekf.x[i], self._ekf.x[i + 1] = z0.real, z0.imag
                self._ekf.x[i + 2] = self._ekf.x[i + 3] = 0.0
            self._pending_to_bin(k)
        self._update_gates()
