"""Online spiral tracker: a pipeline of small stages around an extended Kalman filter.

Model (THEORY.md sections 7-8), probes j = 1..n of one machine section, one steady-speed
segment::

    z_j(t) = c_j + b_j exp(lambda (t - t0)),      lambda = alpha + i omega

tracked in its kinematic state form (:mod:`monitor.tracking.ekf`). Each sample goes
through the stages (docs/tracker.md says why each exists and what its rules are):

1. validation and segments (:meth:`SpiralTracker.update`): bad samples are counted and
   dropped, a speed change starts a new segment;
2. noise (:class:`~monitor.tracking.noise.NoiseEstimator`): robust, model-free, from
   every valid sample;
3. gate and steps (:class:`~monitor.tracking.gate.Gate`): chi2 gate against the
   prediction once the noise is known; runs of outliers are steps or departures; the
   gate's rejections feed the data-quality stage (:mod:`monitor.tracking.quality`);
4. binning and the window (:mod:`monitor.tracking.window`);
5. the EKF (:class:`~monitor.tracking.filtering.Filter`, :mod:`monitor.tracking.ekf`),
   time-aware: a dropout is predicted across, and it restarts the regime only when
   longer than the longest configured period;
6. change detection (:class:`~monitor.tracking.detector.ChangeDetector`), the regimes
   (:class:`~monitor.tracking.regime.Regimes`), the refit scheduler
   (:class:`~monitor.tracking.refit.RefitScheduler`) and the change test
   (:class:`~monitor.tracking.change.ChangeTest`), composed by
   :class:`~monitor.tracking.regime.Regime`;
7. the state machine and alarms (:class:`~monitor.tracking.states.StateMachine`,
   :mod:`monitor.tracking.assess`).

Each stage is an object of the tracker with its own state and ``to_dict``/``from_dict``;
the checkpoint is the composition of the stage dicts (:mod:`monitor.tracking.checkpoint`).

>>> import numpy as np
>>> from monitor.io.records import Sample
>>> tr = SpiralTracker(TrackerConfig(noise_um=0.2))
>>> for t in np.arange(0.0, 2400.0, 10.0):     # a forward spiral, period 1200 s
...     z = 30 + 8 * np.exp(2j * np.pi * t / 1200)
...     est = tr.update(Sample.from_phasor(t, "X", z, 3600.0))
>>> est.state, est.direction, round(est.period_s)
('spiral confirmed', 'forward', 1200)
"""

from __future__ import annotations

import copy
import math
from math import cos as _cos, isfinite as _isfinite, radians as _radians, sin as _sin

from .assess import Assessor
from .checkpoint import SCHEMA, copy_json, upgrade
from .config import TrackerConfig, TrackerError
from .detector import ChangeDetector
from .ekf import transition, transition_jacobian
from .filtering import Filter
from .gate import Gate
from .limitcycle import LimitCycle
from .noise import NoiseEstimator
from .quality import ProbeQuality
from .regime import Regime
from .results import ALARM_KINDS, Alarm, Forecast, SpiralEstimate, alarm_from_dict, estimate_from_dict
from .states import CONFIRMED, STATES, STEADY, SUSPECTED, StateMachine
from .window import Binner, Window

__all__ = ["Alarm", "Forecast", "SpiralEstimate", "SpiralTracker", "TrackerConfig", "TrackerError", "STATES",
           "ALARM_KINDS", "CONFIRMED", "STEADY", "SUSPECTED", "transition", "transition_jacobian"]

_MAX_ALARMS = 10000


class TrackerContext:
    """The tracker's interface to its stages: all a stage may ask of the tracker that composes it.

    The configuration (``config``), the probe names in state order (``probes``: the
    tracker's list, which grows in place), the time of the last valid sample
    (``t_last``), the steady-speed segment (``segment``: its ``id``, ``speed_rpm`` and
    ``t_start``, or None; read only) and its counts (``segment_counts()``: samples,
    outliers, rejected, a copy), the noise variance of probe j (``sigma2(j)``, um^2) and
    whether the tests may run (``noise_ready()``), the counters (``count(key)``;
    ``outliers(j, k)`` adds k outliers of probe j), alarms (``alarm(t, kind, probes,
    reason)``), ``touch()`` (the state changed: the next estimate is rebuilt) and the
    current ``estimate()``. The stages hold it as ``ctx`` and are given the other stages
    they use explicitly; none reads a field of the tracker (tests/test_architecture.py).
    """

    __slots__ = ("_tr", "alarm", "config", "count", "noise_ready", "sigma2", "touch")

    def __init__(self, tr):
        self._tr = tr
        self.config = tr.config
        # the tracker's methods, bound once: as cheap to call as on the tracker
        self.sigma2, self.noise_ready, self.count, self.alarm, self.touch = (
            tr._sigma2, tr._noise_ready, tr._count, tr._alarm, tr._touch)

    @property
    def probes(self) -> list:
        return self._tr._probes

    @property
    def t_last(self):
        return self._tr._t_last

    @property
    def segment(self):
        return self._tr._seg

    def segment_counts(self) -> dict:
        return dict(self._tr._seg_counts)

    def outliers(self, j, k):
        """k (may be negative: held samples that became data) more outliers of probe j."""
        tr = self._tr
        tr._outl[j] += k
        tr._counts["outliers"] += k
        tr._seg_counts["outliers"] += k

    def estimate(self):
        return self._tr.estimate


class SpiralTracker:
    """Streaming spiral tracker for the probes of one machine section.

    ``update(sample)`` consumes one :class:`monitor.io.records.Sample` and returns the
    current :class:`SpiralEstimate` (also :attr:`estimate`); alarms accumulate in
    :attr:`alarms` (:meth:`pop_alarms` hands them over). ``predict(t)`` advances time
    without data (an explicit dropout). ``event(e)`` passes a machine event (brushes in or
    out, a load change) whose time becomes a candidate onset. ``to_dict``/``from_dict``
    checkpoint the whole state exactly (JSON-serialisable, bounded in size), ``clone``
    copies it, ``reset`` forgets everything but the configuration.

    The stages (docs/tracker.md, "The stages"), each with its own state, given the other
    stages they use and the tracker's :class:`TrackerContext` (``_ctx``): ``_ne`` noise,
    ``_pq`` probe quality, ``gate`` (:class:`~monitor.tracking.gate.Gate`), ``_binr`` and
    ``_win`` the open bin and the window, ``filter``
    (:class:`~monitor.tracking.filtering.Filter`), ``_det`` the change detector,
    ``regime`` (:class:`~monitor.tracking.regime.Regime`: the regimes, the refit
    scheduler and the change test, which hold the window, filter, detector and state
    machine of the segment: built after them), ``_sm`` the state machine, ``_lc`` the
    limit cycle, ``assess`` (:class:`~monitor.tracking.assess.Assessor`: statistics,
    forecast, the estimate). The tracker itself holds the probes, the segment, the
    counters and the alarms.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        if not isinstance(self.config, TrackerConfig):
            raise TrackerError(f"config must be a TrackerConfig, not {type(self.config).__name__}")
        self._thr_cache = {}
        cfg = self.config
        self._bin_s = cfg.bin  # derived values used in the hot path
        self._noise2 = cfg.noise_um**2 if cfg.noise_um is not None else None
        # the noise floor (_sigma2): (0.5 floor_pp)^2 + (|position| radians(floor_deg))^2
        self._floor_c, self._floor_ph = (0.5 * cfg.noise_floor_um_pp) ** 2, math.radians(cfg.phase_noise_floor_deg)
        self._ctx = TrackerContext(self)
        self.reset()

    # ------------------------------------------------------------------ lifecycle

    def reset(self):
        """Forget all data (keeps the configuration)."""
        self._probes = []  # names, in state order
        self._pidx = {}
        self._ne = NoiseEstimator(self.config.min_period_s / 8)  # carries over between segments
        self._pq = ProbeQuality()
        self._outl = []  # outliers per probe (total)
        self._alarms = []
        self._segments = []
        self._counts = {"samples": 0, "outliers": 0, "rejected": {}, "steps": 0, "segments": 0, "refits": 0,
                        "departures": 0, "gaps": 0}
        self._t_last = None
        self._seg = None
        self._seg_speed = self._seg_tol = None  # the segment's speed and tolerance (_seg_bounds), transient
        self._start_segment_state()
        self._version = 0
        self._est_cache = None
        self._gap_thr = None  # (version, the dropout threshold of Filter.gap_threshold), transient

    def _start_segment_state(self):
        n = len(self._probes)
        self._binr = Binner(self._bin_s)
        self._win = Window(self._bin_s)
        self._sm = StateMachine(self.config)
        self._det = ChangeDetector(self.config.change_probability, n)
        self._seg_counts = {"samples": 0, "outliers": 0, "rejected": 0}
        self._lc = LimitCycle()  # growth over the last turn of a confirmed spiral, its limit cycle
        self._compose()

    def _compose(self, st=None):
        """The stages that hold others, on the ones built before (the bin, window, detector,
        state machine, limit cycle, quality): fresh, or restored from the checkpoint's
        stage dicts ``st``; then wired to the stages built after them."""
        ctx, n = self._ctx, len(self._probes)
        f_args = (self._binr, self._win, self._det, self._sm, self._lc)
        self.filter = flt = Filter(ctx, n, *f_args) if st is None else Filter.from_dict(st["filter"], ctx, *f_args)
        r_args = (ctx, self._win, flt, self._det, self._sm)
        self.regime = rg = Regime(*r_args) if st is None else Regime.from_dict(st["regime"], *r_args)
        g_args = (flt, rg, self._pq, self._binr, self._win, self._det)
        self.gate = Gate(ctx, n, *g_args) if st is None else Gate.from_dict(st["gate"], ctx, *g_args)
        a_args = (ctx, flt, rg, self._win, self._sm, self._lc)
        self.assess = Assessor(*a_args) if st is None else Assessor.from_dict(st["assess"], *a_args)
        flt.wire(self.gate, rg, self.assess)
        rg.wire(self.gate, self.assess)

    def _touch(self):
        """The state changed: the next estimate is rebuilt, with the counts as of now."""
        self._version += 1
        self.assess.snapshot()

    def _config_dict(self):
        d = self._thr_cache.get("config")  # the configuration is frozen: its dict once
        if d is None:
            d = self._thr_cache["config"] = self.config.to_dict()
        return copy_json(d)

    def clone(self) -> "SpiralTracker":
        """An independent copy (same state, same future)."""
        return SpiralTracker.from_dict(self.to_dict())

    # ------------------------------------------------------------------ public queries

    @property
    def alarms(self) -> tuple:
        return tuple(self._alarms)

    def pop_alarms(self) -> list:
        """The alarms raised since the last call (and forget them)."""
        out, self._alarms = self._alarms, []
        return out

    @property
    def segments(self) -> tuple:
        """Final estimate of each finished steady-speed segment."""
        return tuple(self._segments)

    @property
    def counters(self) -> dict:
        """Totals: samples, outliers, rejected (by reason), steps, segments, refits, departures, gaps."""
        c = copy.deepcopy(self._counts)
        c["outliers_by_probe"] = {p: int(self._outl[i]) for i, p in enumerate(self._probes)}
        return c

    @property
    def probes(self) -> tuple:
        return tuple(self._probes)

    @property
    def estimate(self) -> SpiralEstimate | None:
        """The current estimate (None before the first bin of a segment closes)."""
        if self._est_cache is not None and self._est_cache[0] == self._version:
            return self._est_cache[1]
        est = self.assess._build_estimate()
        self._est_cache = (self._version, est)
        return est

    # ------------------------------------------------------------------ input

    def _reject(self, reason):
        r = self._counts["rejected"]
        r[reason] = r.get(reason, 0) + 1
        self._seg_counts["rejected"] += 1
        return self.estimate

    def update(self, sample) -> SpiralEstimate | None:
        """Consume one sample; return the current estimate."""
        t = sample.t
        if sample.quality != "good":
            return self._reject(f"quality {sample.quality}")
        A, ph, spd = sample.amplitude_um_pp, sample.phase_lag_deg, sample.speed_rpm
        if not _isfinite(t + A + ph + spd) and not (_isfinite(t) and _isfinite(A) and _isfinite(ph)
                                                    and _isfinite(spd)):  # (a sum of finite values may overflow)
            return self._reject("nan")
        if A < 0:
            return self._reject("negative amplitude")
        t_prev = self._t_last
        if t_prev is not None and t < t_prev - 1e-6:
            return self._reject("time backwards")
        j = self._pidx.get(sample.probe)
        if j is None:
            name = sample.probe
            if self.config.probes is not None and name not in self.config.probes:
                return self._reject("unknown probe")
            j = self._add_probe(name)
        # ---- speed segment
        seg_speed = self._seg_speed
        if seg_speed is None or abs(spd - seg_speed) > self._seg_tol:
            self._new_segment(t, spd, sample.probe)
        flt = self.filter
        self._t_last = t
        ang = _radians(ph)
        z = complex(0.5 * A * _cos(ang), -0.5 * A * _sin(ang))  # z = (A/2) exp(-i phi)
        gt = self._gap_thr
        if gt is None or gt[0] != self._version:
            gt = self._gap_thr = (self._version, flt.gap_threshold())  # changes only with the state
        if flt.ekf is not None and t_prev is not None and t - t_prev > gt[1]:
            flt.dropout(t_prev, t)
        # ---- bins
        if t >= self._binr.t_end:  # Binner.due (t is finite)
            flt.close_bin()
        self._seg_counts["samples"] += 1
        self._counts["samples"] += 1
        flt.last_seen[j] = t
        if flt.lost[j]:
            flt.probe_back(j, t)
        ne = self._ne
        ne.update(j, t, z)  # every valid sample: the noise does not depend on the gate
        # ---- gate (only once the noise is known)
        if flt.in_ekf[j] and ne.ready(j):
            st = self.regime.scheduler.spd  # the speed term of the last refit
            if not self.gate.check(j, t, z, z - st.correction(j, spd) if st.active else z, spd):
                return self.estimate
        self._binr.add(j, t, z, spd)
        c = self._est_cache  # self.estimate, inlined (the hot path)
        return c[1] if c is not None and c[0] == self._version else self.estimate

    def predict(self, t) -> SpiralEstimate | None:
        """Advance to time t without data (explicit dropout: predict only)."""
        flt = self.filter
        if self._binr.open and t >= self._binr.t0:
            flt.close_bin()
        if flt.ekf is not None and t > flt.t_x:
            flt.predict(t)
            self.gate.refresh()
            self._touch()
        self._t_last = t if self._t_last is None else max(self._t_last, t)
        return self.estimate

    def event(self, event):
        """A machine event (:class:`monitor.io.records.Event`): its time becomes a candidate
        onset of the current regime (brushes in or out, load, heat ratio, field current)."""
        if event.kind in ("brushes_in", "brushes_out", "load", "heat_ratio", "field_current"):
            self.regime.scheduler.hint(event.t)

    # ------------------------------------------------------------------ probes, segments

    def _add_probe(self, name):
        j = len(self._probes)
        self._probes.append(name)
        self._pidx[name] = j
        self._ne.add_probe()
        self._pq.add_probe()
        self._det.add_probe()
        self._outl.append(0)
        self.filter.add_probe()
        self.gate.add_probe()
        return j

    def _new_segment(self, t, speed, probe):
        if self._seg is not None:
            if self._binr.open:
                self.filter.close_bin()
            est = self.estimate
            if est is not None:
                self._segments = (self._segments + [est])[-1000:]
            old = self._seg["speed_rpm"]
            sid = self._seg["id"] + 1
        else:
            old, sid = None, 0
        self._seg = {"id": sid, "speed_rpm": float(speed), "t_start": float(t)}
        self._seg_bounds()
        self._counts["segments"] += 1
        self._start_segment_state()
        self._touch()
        if old is not None:
            self._alarm(t, "segment", (probe,), f"speed {old:.0f} -> {speed:.0f} rpm: new steady-speed segment "
                                                f"{sid}, tracking restarts")

    def _seg_bounds(self):
        """Cache the segment's speed and the change of speed that ends it, rpm."""
        seg, cfg = self._seg, self.config
        if seg is None:
            self._seg_speed = self._seg_tol = None
        else:
            self._seg_speed = seg["speed_rpm"]
            self._seg_tol = max(cfg.speed_tol_frac * abs(seg["speed_rpm"]), cfg.speed_tol_rpm)

    def _sigma2(self, j):
        """Complex noise variance of probe j, um^2 (estimate or configured, with the floor)."""
        s2 = self._noise2 if self._noise2 is not None else self._ne.sigma2(j)
        if s2 is None:
            s2 = 1.0  # no estimate yet: 1 um (no gate and no test runs before the estimate)
        flt = self.filter
        if flt.in_ekf[j]:
            floor = self._floor_c + (abs(flt.pos(j)) * self._floor_ph) ** 2
        else:
            floor = self._floor_c  # + (0 * ...)^2, which adds +0.0
        return max(s2, floor, 1e-12)

    def _noise_ready(self):
        """The tests need the noise: every probe in the filter has an estimate of its own
        (at least 5 second differences) or the pool, and 16 values are pooled."""
        if self.config.noise_um is not None:
            return True
        in_ekf = self.filter.in_ekf
        js = [j for j in range(len(self._probes)) if in_ekf[j]]
        return bool(js) and all(self._ne.ready(j) for j in js) and sum(self._ne.count(j) for j in js) >= 16

    def _count(self, key):
        """Increment the counter ``key`` (the stages count refits, departures, gaps, steps, restarts)."""
        c = self._counts
        c[key] = c.get(key, 0) + 1

    def _alarm(self, t, kind, probes, reason):
        self._touch()
        self._alarms.append(Alarm(t=float(t), kind=kind, state=self._sm.state, probes=tuple(probes), reason=reason,
                                  estimate=self.estimate))
        if len(self._alarms) > _MAX_ALARMS:
            self._alarms = self._alarms[-_MAX_ALARMS:]

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        """The whole state as plain JSON values (exact round trip), schema
        ``spiralwatch.tracker/4``: the tracker's own fields and, under ``stages``, each
        stage's ``to_dict``. Arrays are packed (:mod:`monitor.tracking.packing`); the
        window is compacted, so the size is bounded (about 50 kB for 8 probes on a steady
        vector)."""
        n = len(self._probes)
        return {
            "schema": SCHEMA, "config": self._config_dict(), "probes": list(self._probes),
            "counts": copy_json(self._counts), "outliers": list(self._outl), "t_last": self._t_last,
            "seg": copy_json(self._seg), "seg_counts": dict(self._seg_counts),
            "alarms": [a.to_dict() for a in self._alarms], "segments": [s.to_dict() for s in self._segments],
            "stages": {
                "noise": self._ne.to_dict(), "quality": self._pq.to_dict(), "gate": self.gate.to_dict(),
                "bin": self._binr.to_dict(), "window": self._win.to_dict(n), "filter": self.filter.to_dict(),
                "detector": self._det.to_dict(), "regime": self.regime.to_dict(), "states": self._sm.to_dict(),
                "limit_cycle": self._lc.to_dict(),
                "assess": self.assess.to_dict(),
            },
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SpiralTracker":
        """Restore a tracker saved by :meth:`to_dict` (also the flat layouts of schema
        ``spiralwatch.tracker/2``, versions 2 and 3)."""
        d = upgrade(d)
        st = d["stages"]
        tr = cls(TrackerConfig.from_dict(d["config"]))
        tr._probes = list(d["probes"])
        tr._pidx = {p: i for i, p in enumerate(tr._probes)}
        tr._counts = copy.deepcopy(d["counts"])
        tr._outl = list(d["outliers"])
        tr._t_last = d["t_last"]
        tr._seg = copy.deepcopy(d["seg"])
        tr._seg_bounds()
        tr._seg_counts = dict(d["seg_counts"])
        tr._alarms = [alarm_from_dict(a) for a in d["alarms"]]
        tr._segments = [estimate_from_dict(s) for s in d["segments"]]
        tr._ne = NoiseEstimator.from_dict(st["noise"])
        tr._pq = ProbeQuality.from_dict(st["quality"])
        tr._binr = Binner.from_dict(st["bin"])
        tr._win = Window.from_dict(st["window"])
        tr._det = ChangeDetector.from_dict(st["detector"])
        tr._sm = StateMachine.from_dict(tr.config, st["states"])
        tr._lc = LimitCycle.from_dict(st["limit_cycle"])
        tr._compose(st)  # the filter, regime, gate and assessment, on the stages above
        if tr.filter.ekf is not None:
            tr.gate.refresh()
        return tr
