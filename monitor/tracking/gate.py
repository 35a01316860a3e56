"""Stage: the gate, and what a run of gated-out samples is (an outlier, a step, a departure).

A sample is tested against the filter's prediction of its probe with a chi2 test (2 dof)
at ``gate_probability``, once the noise of the probe is known (before that there is no
gate). The innovation covariance holds H P H^T, the noise and the slow misfit of the last
refit. A run of ``step_run`` outliers that a straight line explains is a step (the run
sits at a new level) or a departure (the run moves: the vector left the model), see
docs/tracker.md. Every gate decision also feeds the data-quality stage.

:class:`Gate` owns the held-back samples per probe, the step under way, the last time
each probe passed, a departure that a run forced, and the cached predictions (derived
from the filter, not checkpointed). It reads the filter (:class:`~monitor.tracking.
filtering.Filter`) and the regime record (its slow misfit, whether it moves); its outputs
are the decision of :meth:`Gate.check` and, for a run, a departure
(:meth:`Gate.take_forced_departure`, taken by the regime stage at the next bin), a probe
re-initialised or a fresh regime.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gammaincc

from .ekf import _H, _hx, _phi1


class Gate:
    """Gate and step logic of one segment (see the module docstring).

    Parameters
    ----------
    ctx : :class:`~monitor.tracking.tracker.TrackerContext`
        Configuration, probe names, noise variance, the time of the last sample, the
        counters (outliers, steps), alarms and ``touch``.
    n : int
        Probes so far.
    filt : :class:`~monitor.tracking.filtering.Filter`
        The prediction (x, P at ``t_x``, which probes are in it, when each was last seen);
        a step restarts probes of it (:meth:`~monitor.tracking.filtering.Filter.restart`).
    regime : :class:`~monitor.tracking.regime.Regime`
        Its record, read only (:meth:`~monitor.tracking.regime.Regime.record`: the slow
        misfit, motion), the speed term (``spd``), a fresh regime at a step of every probe
        (``new_regime_at``) and a refit at the next bin (``request_refit``).
    quality : :class:`~monitor.tracking.quality.ProbeQuality`
        Fed with every gate decision.
    binner, window, detector
        The open bin (a run that is data goes into it), the window and the change
        detector (a probe with a new centre drops its past in both).
    """

    def __init__(self, ctx, n: int, filt, regime, quality, binner, window, detector):
        self.ctx = ctx
        self.filt, self.regime, self.pq = filt, regime, quality
        self.binr, self.win, self.det = binner, window, detector
        self.thr = ctx.config.gate  # chi2 (2 dof) threshold
        self.pending = [[] for _ in range(n)]  # gated samples (t, z, speed) per probe
        self.pending_step = None  # {"t": t_first, "stepped": [...], "clean": [...]}
        self.last_good = [None] * n  # last sample that passed the gate, per probe
        self.forced_departure = None  # a run of outliers that is a continuous departure (time)
        self.cache = [None] * n  # per probe (p, v, lambda, S entries, P_vv): the prediction
        self.tau_long = 8 * ctx.config.bin  # a prediction further ahead propagates the covariance (_d2_full)
        self._phi_tau = self._phi_lam = self._phi = None  # the last phi(lambda, tau) of d2 (transient)

    def add_probe(self):
        self.pending.append([])
        self.last_good.append(None)
        self.cache.append(None)

    def clear(self):
        """A restart of the filter (a dropout longer than the longest period)."""
        self.pending = [[] for _ in self.pending]
        self.pending_step = None
        self.forced_departure = None

    def drop_pending(self, k):
        """Forget probe k's held-back samples (it left the filter)."""
        self.pending[k] = []

    def take_forced_departure(self):
        """The start (s) of a departure a run of outliers forced, or None; forgotten once taken."""
        t, self.forced_departure = self.forced_departure, None
        return t

    # ------------------------------------------------------------------ the gate

    def refresh(self):
        """Cache, per probe in the filter, the prediction and the inverse innovation covariance."""
        flt = self.filt
        sigma2 = self.ctx.sigma2
        P = flt.ekf.P
        x = flt.ekf.x.tolist()
        lam = complex(x[-2], x[-1])
        reg = self.regime.record()
        mis_all = reg["misfit_um2"] if reg is not None else ()
        in_ekf = flt.in_ekf
        for j in range(len(in_ekf)):
            if not in_ekf[j]:
                continue
            k = 4 * j
            mis = mis_all[j] if j < len(mis_all) else 0.0
            s2 = float((sigma2(j) + mis) / 2)  # noise, and the slow misfit of the model (last refit)
            # Python floats (tolist, P.item): d2, per sample, does the same IEEE operations as on
            # numpy scalars, several times faster
            a, b, d = P.item(k, k) + s2, P.item(k, k + 1), P.item(k + 1, k + 1) + s2
            self.cache[j] = (complex(x[k], x[k + 1]), complex(x[k + 2], x[k + 3]), lam, a, b, d,
                             0.5 * (P.item(k + 2, k + 2) + P.item(k + 3, k + 3)))

    def d2(self, j, t, z):
        """Mahalanobis distance^2 (2 dof) of a sample from the prediction of its probe."""
        p, v, lam, a, b, d, pvv = self.cache[j]
        tau = t - self.filt.t_x
        if tau > self.tau_long:
            return self._d2_full(j, tau, z)
        if tau:
            if tau != self._phi_tau or lam is not self._phi_lam:  # the probes of one vector share t
                self._phi_tau, self._phi_lam, self._phi = tau, lam, _phi1(lam, tau)
            p = p + self._phi * v
            g = pvv * tau * tau  # growth of the position variance with the velocity's
            a, d = a + g, d + g
        yr, yi = z.real - p.real, z.imag - p.imag
        den = a * d - b * b
        if not den:  # degenerate: numpy's inf or nan, not Python's ZeroDivisionError
            return np.float64(d * yr * yr - 2 * b * yr * yi + a * yi * yi) / den
        return (d * yr * yr - 2 * b * yr * yi + a * yi * yi) / den

    def _d2_full(self, j, tau, z):
        """d2 with the covariance propagated over a long gap (J P J^T)."""
        x, P = self.filt.ekf.x, self.filt.ekf.P
        H = _H(x, [j], [tau])
        mis_all = self.regime.record()["misfit_um2"]
        mis = mis_all[j] if j < len(mis_all) else 0.0
        S = H @ P @ H.T + np.eye(2) * ((self.ctx.sigma2(j) + mis) / 2)
        y = z - complex(*_hx(x, [j], [tau]))
        yv = np.array([y.real, y.imag])
        return float(yv @ np.linalg.solve(S, yv))

    def check(self, j, t, z, zc, spd):
        """Gate sample z of probe j at t (zc: z less the speed term, as the filter sees it).
        True when it is data (the caller bins it), False when it is held back."""
        bad = self.d2(j, t, zc) > self.thr
        what = self.pq.record(j, bad)  # feed the data-quality stage
        if what is not None:
            self._quality(j, t, what)
        if bad:
            self._outlier(j, t, z, spd)
            return False
        self.last_good[j] = t
        pend = self.pending
        if pend[j]:
            pend[j] = []
        if self.pending_step is not None:
            self._pending_step_seen(j, t)
        return True

    def _quality(self, j, t, what):
        """The data-quality flag of probe j changed (``what`` from ProbeQuality.record): a
        probe whose samples are mostly rejected is reported."""
        ctx = self.ctx
        if what == "bad":
            name = ctx.probes[j]
            ctx.alarm(t, "data", (name,), f"probe {name}: {100 * self.pq.frac[j]:.0f} % of its recent samples "
                                          f"rejected by the gate (noise {math.sqrt(ctx.sigma2(j)):.2f} um): bad "
                                          "samples, or the tracker has lost this probe")
        elif what == "good":
            ctx.touch()

    # ------------------------------------------------------------------ runs of outliers

    def _outlier(self, j, t, z, spd=None):
        ctx = self.ctx
        ctx.outliers(j, 1)
        pend = self.pending[j]
        pend.append((t, z, spd))
        run = ctx.config.step_run
        if len(pend) < run:
            return
        reg = self.regime.record()
        if reg is not None and reg["moving"] and all(
                len(self.pending[k]) >= run or self.last_good[k] is None or self.last_good[k] <= pend[0][0]
                for k in self.active_probes(t)):
            # the vector moves and the model has lost it (a young fit, a changed spiral): the run
            # is data, and the regime is refitted with it (a jump becomes a new regime there)
            self._depart_with_pending(pend[0][0])
            return
        # consistent run: a straight line through the run explains it within the gate
        ts = np.array([p[0] for p in pend])
        st = self.regime.spd
        st = st if st.active else None  # the run less the speed term, as the gate saw it
        zs = np.array([p[1] - (st.correction(j, p[2]) if st is not None and p[2] is not None else 0j) for p in pend])
        tm = ts.mean()
        A = np.column_stack([np.ones_like(ts), ts - tm])
        coef = np.linalg.lstsq(A, zs, rcond=None)[0]
        r = zs - A @ coef
        s2 = ctx.sigma2(j)
        if np.max(np.abs(r) ** 2) * 2 / s2 > self.thr:
            pend.pop(0)  # not a step: the oldest was a plain outlier
            return
        # a departure (the run itself moves: the vector left continuously) or a step (the run
        # sits at a new level, its spread is noise)?
        q = float(np.sum(np.abs(zs - zs.mean()) ** 2)) / s2
        moves = gammaincc(ts.size - 1, q) < ctx.config.motion_probability
        # the jump: the run's mean against the prediction there, in units of the gate radius
        p, v, lam = self.cache[j][:3]
        jump = abs(zs.mean() - (p + _phi1(lam, tm - self.filt.t_x) * v)) / math.sqrt(self.thr * s2 / 2)
        if moves or jump < 3.0 or self.forced_departure is not None:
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
        self.forced_departure = t_first if self.forced_departure is None else min(self.forced_departure, t_first)
        self.pending_step = None
        for k in range(len(self.pending)):
            if self.pending[k]:
                self._pending_to_bin(k)

    def active_probes(self, t):
        """Probes seen within the last 4 bins or 4 of their own sample intervals."""
        win = self.tau_long  # 8 bins
        in_ekf, seen = self.filt.in_ekf, self.filt.last_seen
        return [k for k in range(len(self.ctx.probes)) if in_ekf[k] and seen[k] is not None and t - seen[k] <= win]

    def _step_candidate(self, j):
        t_first = self.pending[j][0][0]
        ps = self.pending_step
        if ps is None:
            ps = self.pending_step = {"t": t_first, "stepped": [], "clean": []}
        if j not in ps["stepped"]:
            ps["stepped"].append(j)
        ps["t"] = min(ps["t"], t_first)
        self._resolve_step()

    def _pending_step_seen(self, j, t):
        ps = self.pending_step
        if j not in ps["stepped"] and j not in ps["clean"] and t > ps["t"]:
            ps["clean"].append(j)
            self._resolve_step()

    def _resolve_step(self):
        ctx = self.ctx
        ps = self.pending_step
        t = ctx.t_last
        active = self.active_probes(t)
        undecided = [k for k in active if k not in ps["stepped"] and k not in ps["clean"]]
        if undecided and t - ps["t"] < self.tau_long:
            return
        self.pending_step = None
        stepped = ps["stepped"]
        names = tuple(ctx.probes[k] for k in stepped)
        ctx.count("steps")
        if ps["clean"]:
            # a subset of probes stepped: re-initialise their positions, keep the regime
            for k in stepped:
                self._reinit_probe(k)
            ctx.alarm(t, "step", names, f"step on {', '.join(names)} at t={ps['t']:.0f} s: new centre for "
                                        f"{'this probe' if len(names) == 1 else 'these probes'}")
        else:
            self._regime_step(ps["t"], stepped)
            ctx.alarm(t, "step", names, f"step at t={ps['t']:.0f} s on all probes: new regime (vector moved "
                                        "abruptly, not a rotation)")

    def _pending_to_bin(self, k):
        """Move probe k's pending (gated) samples into the open bin as data."""
        pend = self.pending[k]
        for (t, z, spd) in pend:
            self.binr.add(k, t, z, spd)
        self.ctx.outliers(k, -len(pend))
        self.pending[k] = []

    def _reinit_probe(self, k):
        """New centre for probe k: drop its past cells, reset its position in the filter."""
        flt = self.filt
        t_first = self.pending[k][0][0] if self.pending[k] else self.ctx.t_last
        self.win.drop_probe(k)
        self.det.forget_probe(k)
        zs = [p[1] for p in self.pending[k]]
        z0 = sum(zs) / len(zs) if zs else flt.pos(k)
        x, P = flt.ekf.x.copy(), flt.ekf.P.copy(order="K")
        i = 4 * k
        P[i : i + 2, :] = 0.0
        P[:, i : i + 2] = 0.0
        P[i, i] = P[i + 1, i + 1] = 1e4
        x[i], x[i + 1] = z0.real, z0.imag
        flt.restart(x, P)
        self._pending_to_bin(k)
        self.refresh()
        self.regime.request_refit(hint=t_first)  # refit at the next bin, the step's time a candidate onset

    def _regime_step(self, t_first, stepped):
        """All probes stepped at t_first: a fresh regime starts there; the gated samples are its data."""
        flt = self.filt
        self.regime.new_regime_at(t_first, reason="step")
        x = flt.ekf.x.copy()
        for k in stepped:
            zs = [p[1] for p in self.pending[k]]
            if zs:
                z0 = sum(zs) / len(zs)
                i = 4 * k
                x[i], x[i + 1] = z0.real, z0.imag
                x[i + 2] = x[i + 3] = 0.0
        flt.restart(x, flt.ekf.P)
        for k in stepped:
            self._pending_to_bin(k)
        self.refresh()

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"pending": [[[t, z.real, z.imag, w] for (t, z, w) in p] for p in self.pending],
                "pending_step": None if self.pending_step is None else
                {"t": self.pending_step["t"], "stepped": list(self.pending_step["stepped"]),
                 "clean": list(self.pending_step["clean"])},
                "last_good": list(self.last_good), "forced_departure": self.forced_departure}

    @classmethod
    def from_dict(cls, d: dict, ctx, *stages) -> "Gate":
        """Restore; ``ctx`` and ``stages`` as for the constructor (the cached predictions are
        rebuilt by :meth:`refresh` once the filter is)."""
        g = cls(ctx, len(d["pending"]), *stages)
        g.pending = [[(q[0], complex(q[1], q[2]), q[3] if len(q) > 3 else None) for q in p] for p in d["pending"]]
        ps = d["pending_step"]
        g.pending_step = None if ps is None else {"t": ps["t"], "stepped": list(ps["stepped"]),
                                                  "clean": list(ps["clean"])}
        g.last_good = list(d["last_good"])
        g.forced_departure = d["forced_departure"]
        return g
