"""Stages: the regimes, and their composition with the refit scheduler and the change test.

A regime is a stretch of one steady-speed segment that one model describes: it starts
with the filter, after a step of every probe, at a change the change test dates, after a
dropout the filter cannot predict across, or when a vector that moved along a line has
come to rest. :class:`Regimes` holds the regime record (:func:`new_regime`) and its rows
of the window; :class:`~monitor.tracking.refit.RefitScheduler` refits those rows
and restarts the filter from the fit; :class:`~monitor.tracking.change.ChangeTest` dates
a change inside a regime. :class:`Regime` (``tracker.regime``) composes the three and
decides, after each bin, on departures and refits. docs/tracker.md gives the rules.
"""

from __future__ import annotations

import bisect
import functools
import math
from types import MappingProxyType

import numpy as np
from scipy.stats import chi2 as _chi2

from .change import ChangeTest
from .checkpoint import copy_json
from .refit import _TINY_VAR, RefitScheduler
from .speedterm import speed_design
from .states import CONFIRMED, STEADY

__all__ = ["Regime", "Regimes", "new_regime", "_TINY_VAR"]


@functools.lru_cache(maxsize=256)
def chi2_isf(p, dof):
    """Upper chi2 quantile with ``dof`` degrees of freedom at probability p (memoised)."""
    return float(_chi2.isf(p, dof))


def new_regime(t_start, nbins, k0=0, fresh=True):
    """A fresh regime record from t_start (s); ``nbins`` the bin count now, ``k0`` the
    window rows it starts with.

    The record is the state of one regime, owned and checkpointed by :class:`Regimes`
    (``stages.regime.reg``); it starts afresh with each regime, so the stages that decide
    about the regime keep their per-regime fields in it: :class:`Regimes` the start and
    the dropouts (``t_start``, ``born``, ``k0``, ``gaps``, ``fresh``);
    :class:`~monitor.tracking.refit.RefitScheduler` the schedule, the onset search and the
    last refit's result (``rows_at_refit``, ``refit_bin``, ``refit_t``, ``post_at_refit``,
    ``search``, ``hints``, ``onset_h``, ``onset0_h``, ``moving``, ``onset``, ``lam``, ``lam0``,
    ``onset0``, ``misfit``, ``adequate``, ``inflated``, ``z_lr``, ``sign``,
    ``prev_sign``, ``misfit_um2``, ``q_walk``); :class:`~monitor.tracking.change.ChangeTest`
    the dating (``split_waits``, ``split_at``, ``split_retry``); :class:`Regime` the
    departure hold (``dep_hold``) and the assessment the limit alarm (``limit_alarm``).
    The other stages read it only through :meth:`Regime.record` (a read-only view) and
    change it only through :class:`Regime`'s methods: ``request_refit`` (the gate and the
    filter: ``rows_at_refit`` = 0, a hint), ``hint`` of the scheduler (a machine event:
    ``hints``, ``search``), ``add_gap`` (the filter: ``gaps``) and ``mark_limit_alarm``
    (the assessment).
    """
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


class Regimes:
    """The current regime of a segment: its record, its rows of the window, new regimes.

    Decides where the regime's rows start (:meth:`trim_window`: the window of the regime,
    shorter once a rotation is measured, :meth:`window_s`; the compaction of the steady
    part), and starts a fresh regime at a given time (:meth:`new_regime_at`: the older
    rows are dropped, the change detector restarts, the filter keeps its positions with
    unknown velocities and lambda frozen). It answers, from the record, the regime's bin
    count (the refit schedule's clock), its dropouts (:meth:`last_gap_end`,
    :meth:`gap_time`) and the cells of its rows (:meth:`window_arrays`,
    :meth:`speed_columns`).

    Parameters
    ----------
    config : TrackerConfig
        ``window``, ``window_turns`` and the bin width.
    window : :class:`~monitor.tracking.window.Window`
        The rows (trimmed, compacted and cut here).
    filt : :class:`~monitor.tracking.filtering.Filter`
        Bin count; at a new regime its velocities and lambda are reset.
    detector : :class:`~monitor.tracking.detector.ChangeDetector`
        Reset at a new regime.
    states : :class:`~monitor.tracking.states.StateMachine`
        Whether a rotation is measured (state not steady), read only.
    sigma2 : callable j -> float
        Complex noise variance of probe j, um^2 (the cells' weights).
    probes : list of str
        The probe names in state order (the tracker's list, which grows in place).

    State: ``reg``, the regime record (:func:`new_regime`; None before the filter starts).
    """

    def __init__(self, config, window, filt, detector, states, sigma2, probes):
        self.config = config
        self.win = window
        self.filt = filt
        self.det = detector
        self.sm = states
        self.sigma2 = sigma2
        self.probes = probes
        self.bin_s = config.bin
        self.reg = None

    def start(self, t_start, nbins):
        """The first regime of a filter that starts at t_start."""
        self.reg = new_regime(t_start, nbins)

    def trim_window(self):
        """Drop rows older than the window of the current regime."""
        flt = self.filt
        w = self.window_s()
        t_cut = self.win.t[-1] - w
        k = bisect.bisect_left(self.win.t, t_cut)
        if k > 0:
            self.win.drop_before(k)
            if self.reg is not None and self.reg["t_start"] < self.win.t[0]:
                self.reg["t_start"] = self.win.t[0]
                self.reg["onset"] = max(self.reg["onset"], self.win.t[0])
        if flt.nbins % 16 == 0 and self.win.t:
            reg = self.reg
            # rows after the onset keep their resolution while a rotation is measured; a vector
            # that is steady or drifts along a line is compacted whole (but the newest rows)
            rot = reg is not None and reg["moving"] and self.sm.state != STEADY
            self.win.compact(self.win.t[-1], reg["onset"] if rot else math.inf)

    def window_s(self):
        cfg = self.config
        w = cfg.window
        if self.reg is not None and self.reg["moving"] and self.sm.state != STEADY and self.reg["lam"] is not None:
            om = abs(self.reg["lam"][1])
            if om > 0:
                w = min(w, max(cfg.window_turns * 2 * math.pi / om, 8 * self.bin_s))
        return w

    def regime_bins(self):
        """Bins of the current regime (its rows when it started, plus the bins since):
        the refit schedule counts these, not the window's rows, which merge."""
        flt = self.filt
        reg = self.reg
        return reg["k0"] + flt.nbins - reg["born"]

    def last_gap_end(self):
        """End of the last dropout inside the current regime (s), or -inf."""
        g = self.reg.get("gaps") if self.reg is not None else None
        return g[-1][1] if g else -math.inf

    def add_gap(self, t_from, t_to):
        """Keep a dropout from t_from to t_to (s) in the regime (the last 16), if one runs."""
        if self.reg is not None:
            self.reg["gaps"] = (self.reg.get("gaps", []) + [[t_from, t_to]])[-16:]

    def gap_time(self, t_from, t_to):
        """Dropout time inside [t_from, t_to] in the current regime, s."""
        g = self.reg.get("gaps") if self.reg is not None else None
        return sum(max(0.0, min(b, t_to) - max(a, t_from)) for a, b in g) if g else 0.0

    def new_regime_at(self, t_start, reason):
        """A fresh regime from t_start: older rows are no longer fitted with the new one.
        ``reason`` (departure, step, gap, singular, settled) is for the reader of a trace."""
        flt = self.filt
        k = bisect.bisect_left(self.win.t, t_start)
        tb = self.win.t[k] if k < len(self.win.t) else t_start
        gaps = [g for g in self.reg.get("gaps", []) if g[1] > tb] if self.reg is not None else []
        self.win.drop_before(k)  # older rows are no longer fitted with the new regime
        self.reg = new_regime(tb, flt.nbins, len(self.win))  # the speed term (the scheduler's) carries over
        self.reg["gaps"] = gaps
        self.det.reset()
        # the filter restarts from its current positions with unknown velocities
        x, P = flt.ekf.x.copy(), flt.ekf.P.copy(order="K")
        n = flt.ekf.n
        for j in range(n):
            i = 4 * j
            pv = P[i : i + 2, i : i + 2].copy()
            P[i : i + 4, :] = 0.0
            P[:, i : i + 4] = 0.0
            P[i : i + 2, i : i + 2] = pv + np.eye(2) * self.sigma2(j)
            P[i + 2, i + 2] = P[i + 3, i + 3] = flt.v_prior()
            x[i + 2] = x[i + 3] = 0.0
        P[-2:, :] = 0.0
        P[:, -2:] = 0.0
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        x[-2:] = 0.0
        flt.restart(x, P, frozen=True)

    def window_arrays(self, t_from):
        """(T, Z, W, rows) of the rows from t_from on (W = n / sigma^2, 0 for empty cells)."""
        k0 = bisect.bisect_left(self.win.t, t_from - 1e-9)
        n = len(self.probes)
        T, Z, N = self.win.arrays(k0, n)
        K = T.shape[0]
        s2 = np.array([self.sigma2(j) for j in range(n)])
        return T, Z, N / s2[None, :], K

    def speed_columns(self, t_from):
        """(X, ref, scale) of the speed term for the rows from t_from on, or None while the
        speed is steady there (:func:`monitor.tracking.speedterm.speed_design`)."""
        k0 = bisect.bisect_left(self.win.t, t_from - 1e-9)
        change, se = self.win.speed_change(k0)
        if not change > 0:
            return None
        sp = self.win.speed[k0:]
        return speed_design([s[1] for s in sp], [s[0] for s in sp], change, se)

    def to_dict(self) -> dict:
        return {"reg": copy_json(self.reg)}

    @classmethod
    def from_dict(cls, d: dict, *args) -> "Regimes":
        """Restore; ``args`` as for the constructor."""
        r = cls(*args)
        r.reg = copy_json(d["reg"])
        return r


class Regime:
    """The regime stage of the tracker (``tracker.regime``): regimes, refit scheduler, change test.

    Composes :class:`Regimes` (``regimes``), :class:`~monitor.tracking.refit.RefitScheduler`
    (``scheduler``) and :class:`~monitor.tracking.change.ChangeTest` (``change``), and
    decides after each bin (:meth:`after_bin`) on departures and refits, from the change
    detector's test, the gate's forced departure and a change dated at the last row.
    What the other stages use is here: the record read only (:meth:`record`,
    :meth:`omega`) and the few writes they make to it (:meth:`request_refit`,
    :meth:`mark_limit_alarm`); ``start``, ``trim_window``, ``window_s``, ``regime_bins``,
    ``last_gap_end``, ``add_gap``, ``gap_time``, ``new_regime_at``, ``window_arrays``,
    ``speed_columns`` (the regimes); ``spd``, ``refit_due``, ``refit`` (the scheduler);
    ``flags`` (the change test).

    Parameters
    ----------
    ctx : :class:`~monitor.tracking.tracker.TrackerContext`
        Configuration, probe names, noise variance, whether the noise is known, the
        counters (refits, departures) and alarms.
    window, filt, detector, states
        The window, the filter, the change detector and the state machine of the segment,
        which the three stages share (see their parameters).
    d : dict, optional
        A :meth:`to_dict` to restore the three stages from.

    :meth:`wire` gives the two stages :meth:`after_bin` hands on to, built after it: the
    gate (its forced departure, taken here) and the assessment (``detect`` after a refit,
    ``check_limit`` otherwise). The checkpoint is the three stages' dicts in one:
    ``{"reg", "speed_term", "flags"}`` (the layout of ``spiralwatch.tracker/4``).
    """

    def __init__(self, ctx, window, filt, detector, states, d: dict | None = None):
        cfg = ctx.config
        self.ctx, self.win, self.filt, self.det, self.sm = ctx, window, filt, detector, states
        self.gate = self.assess = None  # wire()
        change_args = (cfg, chi2_isf, ctx.alarm, ctx.probes)
        self.change = ChangeTest(*change_args) if d is None else ChangeTest.from_dict(d, *change_args)
        reg_args = (cfg, window, filt, detector, states, ctx.sigma2, ctx.probes)
        self.regimes = Regimes(*reg_args) if d is None else Regimes.from_dict(d, *reg_args)
        sched_args = (cfg, self.regimes, window, filt, states, self.change, ctx.sigma2, ctx.noise_ready, ctx.count)
        self.scheduler = RefitScheduler(*sched_args) if d is None else RefitScheduler.from_dict(d, *sched_args)
        r, s = self.regimes, self.scheduler
        # the names the gate, the filter, the assessment and the tracker call (bound once)
        self.start, self.trim_window, self.window_s = r.start, r.trim_window, r.window_s
        self.regime_bins, self.last_gap_end, self.gap_time = r.regime_bins, r.last_gap_end, r.gap_time
        self.add_gap = r.add_gap
        self.new_regime_at, self.window_arrays, self.speed_columns = r.new_regime_at, r.window_arrays, r.speed_columns
        self.refit_due, self.refit = s.refit_due, s.refit

    def wire(self, gate, assess):
        """The stages :meth:`after_bin` hands on to (built after this one): the gate, the assessment."""
        self.gate, self.assess = gate, assess

    @property
    def reg(self):
        """The regime record (:attr:`Regimes.reg`; the stages read it through :meth:`record`)."""
        return self.regimes.reg

    def record(self):
        """The regime record, read only (a view of :func:`new_regime`'s dict), or None
        before the filter starts."""
        reg = self.regimes.reg
        return None if reg is None else MappingProxyType(reg)

    def last_fit(self):
        """(fit, T, Z, W, X) of this bin's moving refit, or None (no refit, or a steady one)."""
        return self.scheduler.last_fit

    def omega(self):
        """omega (rad/s) of the last refit of a moving regime, or None (none, or omega = 0)."""
        reg = self.regimes.reg
        if reg is not None and reg["moving"] and reg["lam"] is not None and reg["lam"][1] != 0:
            return reg["lam"][1]
        return None

    def request_refit(self, hint=None):
        """Refit at the next bin (a probe entered the filter, or got a new centre at ``hint``,
        s, which becomes a candidate onset)."""
        reg = self.regimes.reg
        reg["rows_at_refit"] = 0
        if hint is not None:
            reg["hints"].append(hint)

    def mark_limit_alarm(self):
        """The limit alarm of this regime is raised (once per regime)."""
        self.regimes.reg["limit_alarm"] = True

    @property
    def spd(self):
        """The speed term of the last refit (:attr:`RefitScheduler.spd`)."""
        return self.scheduler.spd

    @property
    def flags(self):
        """The segment's data-quality flags (:attr:`ChangeTest.flags`)."""
        return self.change.flags

    # ------------------------------------------------------------------ after each bin: detection

    def after_bin(self, refitted=False):
        """After each bin: a departure (the change detector, the gate's forced departure or a
        change dated at the last row) refits the regime and may start a new one there (the
        misfit guard, or the change test's date); otherwise the schedule may refit. A refit
        hands the evidence to the assessment (the state machine); else a confirmed spiral's
        forecast is checked against the limit."""
        flt, win, det = self.filt, self.win, self.det
        reg = self.regimes.reg
        if reg is None:
            return
        if refitted:
            self.assess.detect()
            return
        dep, back = det.test()
        t_c = None
        if dep:  # the change is about ``back`` bins ago
            t_c = max(win.t[-1] - back * (flt.dt_typ or self.regimes.bin_s), reg["t_start"])
        if dep and flt.nbins < reg.get("dep_hold", -1):
            dep = False  # a departure was just handled: let the data accumulate a little
        t_f = self.gate.take_forced_departure()
        if t_f is not None:
            dep = True
            t_c = t_f if t_c is None else min(t_c, t_f)
        if reg.get("split_retry") is not None:  # a change dated at the last row: look again now
            dep = True
            t_c = reg["split_retry"] if t_c is None else min(t_c, reg["split_retry"])
            reg["split_retry"] = None
        if dep:
            self.ctx.count("departures")
            det.reset()
            post = len(win.t) - bisect.bisect_left(win.t, reg["onset"])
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
            self.assess.detect()
        elif self.sm.state == CONFIRMED:
            self.assess.check_limit()

    def _split_time(self, t_c):
        """The change test on the refit of this bin (:meth:`ChangeTest.split_time`)."""
        return self.change.split_time(t_c, self.scheduler.take_fit(), self.regimes.reg, self.win.t)

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        return {**self.regimes.to_dict(), **self.scheduler.to_dict(), **self.change.to_dict()}

    @classmethod
    def from_dict(cls, d: dict, ctx, window, filt, detector, states) -> "Regime":
        """Restore from :meth:`to_dict` on the restored filter, window, detector and state
        machine (the stages hold them); then :meth:`wire`."""
        return cls(ctx, window, filt, detector, states, d)
