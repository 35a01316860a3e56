"""Unit tests of the regime stages (issue 12): :class:`Regimes`, :class:`RefitScheduler`,
:class:`ChangeTest`, each built from only the stages and functions it is given, its
checkpoint round trip, and the decision it exists for; and the composition
``tracker.regime`` (:class:`Regime`) keeping the checkpoint layout of schema 4."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import chi2 as _chi2

from monitor.io.records import Sample
from monitor.tracking.batch import fit_window
from monitor.tracking.change import ChangeTest
from monitor.tracking.config import TrackerConfig
from monitor.tracking.refit import _TINY_VAR, RefitScheduler
from monitor.tracking.regime import Regime, Regimes
from monitor.tracking.tracker import SpiralTracker


def _cn(rng, shape, s=1.0):
    return s / math.sqrt(2) * (rng.standard_normal(shape) + 1j * rng.standard_normal(shape))


def _json(d):
    return json.loads(json.dumps(d, allow_nan=False))


def _chi2_isf(p, dof):
    return float(_chi2.isf(p, dof))


def _track(z_of_t, n=2, t_end=2000.0, dt=10.0, seed=21, sigma=0.3, **cfg):
    """A tracker fed with z_of_t(t) (one complex value per probe) plus circular noise."""
    rng = np.random.default_rng(seed)
    tr = SpiralTracker(TrackerConfig(**cfg))
    for t in np.arange(0.0, t_end, dt):
        z = z_of_t(float(t))
        for j in range(n):
            tr.update(Sample.from_phasor(float(t), f"P{j}", complex(z[j] + _cn(rng, (), sigma)), 3600.0))
    return tr


C0 = np.array([30 + 10j, -20 + 5j])
B0 = np.array([6 - 2j, -3 + 4j])
LAM = complex(0.0, 2 * math.pi / 1200)  # forward, period 1200 s


def _steady(t):
    return C0


def _spiral(t, onset=600.0):
    return C0 + B0 * (np.exp(LAM * max(t - onset, 0.0)) - 1)


# --------------------------------------------------------------------------- ChangeTest


def _cells(z_rows, t, sigma=0.3, seed=3):
    rng = np.random.default_rng(seed)
    Z = np.array(z_rows) + _cn(rng, (len(t), len(z_rows[0])), sigma)
    T = np.repeat(np.asarray(t)[:, None], Z.shape[1], 1)
    return T, Z, np.full(Z.shape, 1.0 / sigma**2)


def test_change_test_dates_a_spiral_that_stops_and_returns_on_a_line():
    """Two turns of a spiral, then the vector returns towards its centre without turning
    (the heat input stops): the joint fit misfits, and the change is dated at the stop,
    on the second look (a date is only taken when two looks agree)."""
    cfg = TrackerConfig()
    t = np.arange(0.0, 3600.0, 10.0)
    t_k = 2400.0
    zk = C0 + B0 * (np.exp(LAM * t_k) - 1)
    rows = [C0 + B0 * (np.exp(LAM * s) - 1) if s < t_k else zk + (C0 - zk) * (1 - math.exp(-(s - t_k) / 600.0))
            for s in t]
    T, Z, W = _cells(rows, t)
    bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
    fit = fit_window(T, Z, W, onset=0.0, starts=[LAM], bounds=bounds)
    assert fit.inflation > 1.0  # one model does not describe both parts
    ct = ChangeTest(cfg, _chi2_isf, alarm=None, probes=["P0", "P1"])
    reg = {"moving": True, "inflated": True}
    t_rows = list(t)
    first = ct.split_time(t_k, (fit, T, Z, W, None), reg, t_rows)
    assert first is None and reg["split_waits"] == 1 and reg["split_retry"] == t_k  # look again
    t_new = ct.split_time(t_k, (fit, T, Z, W, None), reg, t_rows)
    assert t_new is not None and abs(t_new - t_k) <= 3 * cfg.bin
    # no refit of this bin (its cells were taken) or a model that fits: no test at all
    assert ct.split_time(t_k, None, reg, t_rows) is None
    assert ct.split_time(t_k, (fit, T, Z, W, None), {"moving": True, "inflated": False}, t_rows) is None


def test_change_test_finds_no_change_in_one_spiral():
    cfg = TrackerConfig()
    t = np.arange(0.0, 3600.0, 10.0)
    T, Z, W = _cells([C0 + B0 * (np.exp(LAM * s) - 1) for s in t], t, seed=4)
    fit = fit_window(T, Z, W, onset=0.0, starts=[LAM], bounds=(-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max))
    ct = ChangeTest(cfg, _chi2_isf, alarm=None, probes=["P0", "P1"])
    reg = {"moving": True, "inflated": True, "split_waits": 3, "split_at": 100.0}  # tested even so
    assert ct.split_time(2400.0, (fit, T, Z, W, None), reg, list(t)) is None
    assert reg["split_waits"] == 0 and reg["split_at"] is None


def test_change_test_names_a_probe_turning_the_other_way_once_per_segment():
    cfg = TrackerConfig()
    t = np.arange(0.0, 1800.0, 10.0)
    rows = [[20 + 5 * np.exp(LAM * s), 10 + 4 * np.exp(LAM.conjugate() * s), 15 + 3 * np.exp(LAM * s)] for s in t]
    T, Z, W = _cells(rows, t, seed=5)
    fit = fit_window(T, Z, W, onset=0.0, starts=[LAM], bounds=(-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max))
    alarms = []
    probes = ["X", "Y", "Z"]
    ct = ChangeTest(cfg, _chi2_isf, lambda *a: alarms.append(a), probes)
    # no significant rotation in the refit (z below the suspicion level): no direction test
    ct.check_directions(fit, T, Z, W, None, t_last=1790.0, t_alarm=1790.0, z=0.99 * cfg.k_suspect)
    assert alarms == [] and not ct.flags.get("directions")
    ct.check_directions(fit, T, Z, W, None, t_last=1790.0, t_alarm=1790.0, z=cfg.k_suspect)
    assert len(alarms) == 1
    t_a, kind, names, reason = alarms[0]
    assert (t_a, kind, set(names)) == (1790.0, "data", {"X", "Y", "Z"})
    assert "Y backward" in reason and "phase of Y is recorded as a lead" in reason
    ct.check_directions(fit, T, Z, W, None, t_last=1790.0, t_alarm=1790.0)
    ct2 = ChangeTest.from_dict(_json(ct.to_dict()), cfg, _chi2_isf, lambda *a: alarms.append(a), probes)
    ct2.check_directions(fit, T, Z, W, None, t_last=1790.0, t_alarm=1790.0)
    assert len(alarms) == 1 and ct2.flags == {"directions": True}  # once per segment, also after a restore
    # the same probes all turning forward: no alarm
    rows = [[20 + 5 * np.exp(LAM * s), 10 + 4 * np.exp(LAM * s), 15 + 3 * np.exp(LAM * s)] for s in t]
    T, Z, W = _cells(rows, t, seed=6)
    ChangeTest(cfg, _chi2_isf, lambda *a: alarms.append(a), probes).check_directions(fit, T, Z, W, None, 1790.0, 1790.0)
    assert len(alarms) == 1


# --------------------------------------------------------------------------- Regimes


def _regimes_of(tr):
    """A Regimes stage on a tracker's window, filter, detector and state machine, with a
    copy of its regime record."""
    r = Regimes(tr.config, tr._win, tr.filter, tr._det, tr._sm, tr._sigma2, tr._probes)
    r.reg = json.loads(json.dumps(tr.regime.reg))
    return r


def test_regimes_gap_bookkeeping_and_a_new_regime_restarts_the_velocities():
    tr = _track(_steady)
    r = _regimes_of(tr)
    assert r.regime_bins() == tr.regime.regime_bins() and r.window_s() == tr.config.window
    assert r.last_gap_end() == -math.inf and r.gap_time(0.0, 2000.0) == 0.0
    r.reg["gaps"] = [[100.0, 200.0], [500.0, 900.0]]
    assert r.last_gap_end() == 900.0 and r.gap_time(150.0, 600.0) == 150.0
    T, Z, W, K = r.window_arrays(tr._win.t[-20])
    assert K == 20 and T.shape == Z.shape == W.shape == (20, 2)
    N = tr._win.arrays(len(tr._win) - 20, 2)[2]  # samples per cell
    assert np.array_equal(W, N / np.array([tr._sigma2(0), tr._sigma2(1)])[None, :])  # W = n / sigma^2
    assert r.speed_columns(0.0) is None  # a steady speed: no speed term
    tr._det.push_arrays(np.array([0, 1]), np.array([1 + 1j, -1j]))
    assert tr._det.rows > 0
    t_new = tr._win.t[-10]
    r.reg["gaps"] = [[100.0, 200.0], [t_new - 50.0, t_new + 5.0]]
    r.new_regime_at(t_new, reason="test")
    f = tr.filter
    assert tr._win.t[0] == t_new and r.reg["t_start"] == t_new and r.reg["k0"] == len(tr._win) == 10
    assert r.reg["gaps"] == [[t_new - 50.0, t_new + 5.0]]  # the dropouts it overlaps stay
    assert tr._det.rows == 0 and f.frozen and np.all(f.ekf.x[2::4][:2] == 0) and np.all(f.ekf.x[-2:] == 0)
    assert f.ekf.P[-1, -1] == _TINY_VAR and f.ekf.P[2, 2] == f.v_prior()
    r2 = Regimes.from_dict(_json(r.to_dict()), tr.config, tr._win, tr.filter, tr._det, tr._sm, tr._sigma2,
                           tr._probes)
    assert r2.to_dict() == r.to_dict() and r2.regime_bins() == r.regime_bins()


# --------------------------------------------------------------------------- RefitScheduler


def _scheduler_of(tr, counts):
    r = _regimes_of(tr)
    ch = ChangeTest(tr.config, tr._sm._chi2, lambda *a: None, tr._probes)
    return RefitScheduler(tr.config, r, tr._win, tr.filter, tr._sm, ch, tr._sigma2, tr._noise_ready,
                          lambda k: counts.__setitem__(k, counts.get(k, 0) + 1))


def test_refit_scheduler_on_a_steady_vector_freezes_the_filter_on_a_line():
    tr = _track(_steady)
    counts = {}
    s = _scheduler_of(tr, counts)
    assert s.refit("test") and counts == {"refits": 1}
    reg = s.regimes.reg
    assert not reg["moving"] and reg["lam"] is None and reg["z_lr"] == 0.0 and not s.spd.active
    f = tr.filter
    assert f.frozen and np.all(f.ekf.x[-2:] == 0) and f.ekf.P[-2, -2] == _TINY_VAR
    assert abs(f.pos(0) - C0[0]) < 0.3 and abs(f.pos(1) - C0[1]) < 0.3
    assert s.take_fit() is None  # no moving refit: nothing for the change test
    assert not s.refit_due()  # the schedule just refitted
    reg["search"] = False
    for k in range(40):  # machine events: candidate onsets for a wide onset search, the last 32
        s.hint(100.0 + k)
    assert reg["search"] and reg["hints"] == [108.0 + k for k in range(32)]


def test_refit_scheduler_on_a_spiral_measures_the_rotation_and_restarts_the_filter_from_the_fit():
    tr = _track(_spiral, t_end=2400.0)
    counts = {}
    s = _scheduler_of(tr, counts)
    assert s.refit("test")
    reg = s.regimes.reg
    assert reg["moving"] and reg["adequate"] and reg["sign"] == 1
    assert reg["lam"][1] == pytest.approx(LAM.imag, rel=0.03) and abs(reg["onset"] - 600.0) < 60.0
    assert reg["z_lr"] > tr._sm.thresholds[1]  # far beyond confirmation's z
    f = tr.filter
    assert not f.frozen and (f.ekf.x[-2], f.ekf.x[-1]) == (reg["lam"][0], reg["lam"][1])
    fc = s.take_fit()
    assert fc is not None and fc[0].onset == reg["onset"] and s.take_fit() is None  # taken once
    assert counts == {"refits": 1} and reg["refit_bin"] == f.nbins and not s.refit_due()
    s2 = RefitScheduler.from_dict(_json(s.to_dict()), tr.config, s.regimes, tr._win, tr.filter, tr._sm, s.change,
                                  tr._sigma2, tr._noise_ready, lambda k: None)
    assert s2.to_dict() == s.to_dict()


# --------------------------------------------------------------------------- the composition


def test_regime_composes_the_three_stages_in_the_checkpoint_layout_of_schema_4():
    tr = _track(_spiral, t_end=3000.0)
    rg = tr.regime
    assert isinstance(rg, Regime) and rg.reg is rg.regimes.reg and rg.spd is rg.scheduler.spd
    assert rg.flags is rg.change.flags
    d = _json(rg.to_dict())
    assert list(d) == ["reg", "speed_term", "flags"]
    assert d["reg"] == _json(rg.regimes.to_dict())["reg"]
    assert d["speed_term"] == _json(rg.scheduler.to_dict())["speed_term"]
    # the stages share the tracker's objects, not copies of them
    assert rg.regimes.win is tr._win and rg.scheduler.filt is tr.filter and rg.scheduler.regimes is rg.regimes
    assert rg.scheduler.change is rg.change
    back = SpiralTracker.from_dict(_json(tr.to_dict()))
    assert back.regime.regimes.win is back._win and back.regime.scheduler.sm is back._sm
    assert back.to_dict() == tr.to_dict()
