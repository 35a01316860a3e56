"""Stage: the change test (dating a change inside a regime) and the probes' directions.

After a refit whose model misfits significantly, a departure is tested: does a second,
free copy of the model from some time t_k on explain the recent rows better than the
regime's one model (:meth:`ChangeTest.split_time`)? If so, the change is dated and a new
regime starts there. The same stage checks, after each moving refit, that the probes of
the section turn the same way (:meth:`ChangeTest.check_directions`).
docs/tracker.md ("The stages", "Departures") gives the rules.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .batch import _fit_candidate, phi
from .quality import opposite_probes


class ChangeTest:
    """Dates a change of the model inside a regime, and flags probes turning opposite ways.

    Decides (1) whether, and where, the regime's just-refitted model stops explaining the
    rows (:meth:`split_time`: a time for a new regime, or None), from the refit's fit and
    cells (``fit_cache`` of :class:`~monitor.tracking.refit.RefitScheduler`), the
    window's row times and the regime record's ``moving`` and ``inflated`` flags; and
    (2) whether the probes turn in opposite directions (:meth:`check_directions`), from a
    moving refit's fit and cells.

    Parameters
    ----------
    config : TrackerConfig
        ``change_probability``, ``alpha_max``, ``alpha_grow_max``, ``omega_max``,
        ``max_period_s``, ``p_suspect`` and the bin width.
    chi2 : callable (p, dof) -> float
        Upper chi2 quantile (memoised, :func:`monitor.tracking.regime.chi2_isf`).
    alarm : callable (t, kind, probes, reason)
        Raises a tracker alarm (the ``data`` alarm of :meth:`check_directions`).
    probes : list of str
        The probe names in state order (the tracker's list, which grows in place).

    State: ``flags``, the data-quality alarms raised in this segment (key -> True). The
    dating's own per-regime state (``split_waits``, ``split_at``, ``split_retry``) lives
    in the regime record (:func:`monitor.tracking.regime.new_regime`), because it ends with
    the regime; :meth:`split_time` reads and writes those keys of the record it is given.
    """

    #: change times tried by :meth:`split_time` (the Bonferroni factor of its test)
    SPLIT_CANDIDATES = 16

    def __init__(self, config, chi2, alarm, probes):
        self.config = config
        self.chi2 = chi2
        self.alarm = alarm
        self.probes = probes
        self.bin_s = config.bin
        self.flags = {}  # data-quality alarms raised in this segment (key -> True)

    def split_time(self, t_c, fc, reg, t_rows):
        """Where the regime's model, just refitted, stops explaining the data; None if it does.

        ``fc`` = (fit, T, Z, W, X) of the last moving refit (or None), ``reg`` the regime
        record, ``t_rows`` the window's row times (s), ``t_c`` the departure time (s).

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
        if fc is None or not reg["moving"] or not reg.get("inflated"):
            return None
        cfg = self.config
        fit, T, Z, W, X = fc
        K = T.shape[0]
        rows_t = t_rows[-K:]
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
        p = cfg.change_probability / self.SPLIT_CANDIDATES
        bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
        post, full = {}, {}

        def sep(k):  # the separate fit of the rows from k on
            if k not in post:
                Tp, Zp, Wp = T[k:], Z[k:], W[k:]
                t_on = min(float(rows_t[k]), float(Tp[Wp > 0].min()))
                span = max(rows_t[-1] - t_on, self.bin_s)
                starts = [fit.lam, complex(-2.0 / span, 0.0)] + [f.lam for f in post.values()][-1:]
                post[k] = _fit_candidate(Tp, Zp, Wp, onset=t_on, starts=starts, bounds=bounds, X=xs(slice(k, None)))
            return post[k]

        def lower(k):  # test: the bound with the joint fit kept before k, over its threshold
            n_act = int((cnt[k] >= 3).sum())
            if not n_act:
                return 0.0
            thr = self.chi2(p, 2 * (2 * n_act + 1))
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
        stable = t_prev is not None and abs(t_best - t_prev) <= 1.5 * self.bin_s
        if (k_best >= k_hi - 1 or not stable) and reg.get("split_waits", 0) < 12:
            # dated at the last possible row (the change may be later still: the separate fit
            # needs 4 rows after it), or not where the last look dated it: with few rows after
            # the change its date is poorly determined, and a new regime that starts too early
            # holds a piece of the old motion. Look again at the next bin.
            reg["split_waits"] = reg.get("split_waits", 0) + 1
            reg["split_retry"] = t_c
            return None
        return t_best

    def check_directions(self, fit, T, Z, W, X, t_last, t_alarm, z=math.inf):
        """Probes of one section turning opposite ways (:func:`monitor.tracking.quality.
        opposite_probes`) raise a ``data`` alarm at ``t_alarm``, once per segment.

        ``fit`` and (T, Z, W, X) are a moving refit's fit and cells, ``t_last`` the time of
        the window's last row (s), ``z`` the refit's rotation statistic: the test needs a
        rotation significant at the suspicion level (z >= ``k_suspect``; probes moving
        along lines on a quiet machine gave this alarm otherwise), 1/8 turn since the fitted
        onset and a rotation faster than half a turn per ``max_period_s``.
        """
        cfg = self.config
        om = fit.lam.imag
        if (T.shape[1] < 2 or self.flags.get("directions") or abs(om) < math.pi / cfg.max_period_s
                or abs(om) * (t_last - fit.onset) < math.pi / 4 or z < cfg.k_suspect):
            return
        same, other = opposite_probes(T, Z, W, fit.onset, fit.lam, self.chi2(cfg.p_suspect, 2), X=X)
        if not (same and other):
            return
        self.flags["directions"] = True
        fwd, bwd = (same, other) if om > 0 else (other, same)
        odd = bwd if len(bwd) <= len(fwd) else fwd
        names = self.probes
        nm = lambda js: ", ".join(names[j] for j in js)  # noqa: E731
        self.alarm(t_alarm, "data", tuple(names[j] for j in fwd + bwd),
                   f"probes turn in opposite directions ({nm(fwd)} forward, {nm(bwd)} backward), but the probes of "
                   f"one machine section share one rotation: likely the phase of {nm(odd)} is recorded as a lead "
                   "instead of a lag (or its sign convention or probe angle is mirrored)")

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {"flags": dict(self.flags)}

    @classmethod
    def from_dict(cls, d: dict, config, chi2, alarm, probes) -> "ChangeTest":
        c = cls(config, chi2, alarm, probes)
        c.flags = dict(d["flags"])
        return c
