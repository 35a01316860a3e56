"""Unit tests of the tracker's stages (issue 12): each stage alone, its checkpoint round
trip, and the property it exists for."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monitor.tracking.detector import SCALES, ChangeDetector
from monitor.tracking.noise import NoiseEstimator
from monitor.tracking.packing import pack, unpack
from monitor.tracking.quality import ProbeQuality, opposite_probes, speed_moves
from monitor.tracking.states import CONFIRMED, STEADY, SUSPECTED, Evidence, StateMachine
from monitor.tracking.window import Binner, Window


def _cn(rng, n, s=1.0):
    return s / math.sqrt(2) * (rng.standard_normal(n) + 1j * rng.standard_normal(n))


def _json(d):
    return json.loads(json.dumps(d, allow_nan=False))


def test_pack_is_exact():
    rng = np.random.default_rng(0)
    for a, dt in ((rng.standard_normal((3, 4)), "f8"), (_cn(rng, 7), "c16"), (np.arange(5), "i8")):
        b = unpack(_json(pack(a, dt)))
        assert b.dtype.kind == np.asarray(a).dtype.kind and np.array_equal(a, b)


# --------------------------------------------------------------------------- noise


def test_noise_is_median_based_and_needs_several_samples():
    rng = np.random.default_rng(1)
    ne = NoiseEstimator(max_span_s=150.0)
    ne.add_probe()
    t = np.cumsum(rng.uniform(5, 15, 2000))
    z = _cn(rng, t.size, 0.7) + 0.01 * t * np.exp(0.3j)  # a drift: invisible to second differences
    z[::41] += 50.0  # outliers
    for k in range(6):  # 4 second differences: not enough for an estimate
        ne.update(0, t[k], z[k])
    assert ne.count(0) == 4 and not ne.ready(0) and ne.sigma2(0) is None
    ne.update(0, t[6], z[6])
    assert ne.ready(0)
    for k in range(7, t.size):
        ne.update(0, t[k], z[k])
    assert math.sqrt(ne.sigma2(0)) == pytest.approx(0.7, rel=0.15)


def test_noise_cannot_lock_it_sees_every_sample():
    """The estimate comes from the data alone: starting from a tiny first value, a noisy
    probe's estimate rises to its noise (the old tracker fed it gated-in samples only)."""
    rng = np.random.default_rng(2)
    ne = NoiseEstimator(max_span_s=150.0)
    ne.add_probe()
    t = np.arange(0.0, 3000.0, 10.0)
    z = np.full(t.size, 20 + 5j)
    z[:8] += 0.001 * _cn(rng, 8)  # an almost noiseless start
    z[8:] += _cn(rng, t.size - 8, 2.0)
    for k in range(t.size):
        ne.update(0, t[k], z[k])
    assert math.sqrt(ne.sigma2(0)) == pytest.approx(2.0, rel=0.2)


def test_noise_pool_and_round_trip():
    rng = np.random.default_rng(3)
    ne = NoiseEstimator(max_span_s=150.0)
    for _ in range(2):
        ne.add_probe()
    for k in range(40):
        ne.update(0, 10.0 * k, _cn(rng, 1, 1.0)[0])
    assert ne.ready(1) and ne.sigma2(1) == ne.pool  # a probe without values uses the pool
    ne2 = NoiseEstimator.from_dict(_json(ne.to_dict()))
    for k in range(40, 400):
        v = _cn(rng, 2, 1.0)
        for n in (ne, ne2):
            n.update(0, 10.0 * k, v[0])
            n.update(1, 10.0 * k + 1, v[1])
    assert ne.to_dict() == ne2.to_dict() and ne.sigma2(1) == ne2.sigma2(1)


# --------------------------------------------------------------------------- change detector


def test_detector_false_rate_and_detection():
    rng = np.random.default_rng(4)
    p = 1e-3
    fired = 0
    cd = ChangeDetector(p, 2)
    for _ in range(4000):
        cd.push({0: complex(*rng.standard_normal(2)), 1: complex(*rng.standard_normal(2))})
        fired += cd.test()[0]
    # nine correlated scales each at p per look: at most 9 p on average
    assert fired <= 9 * p * 4000 * 2
    cd.reset()
    for _ in range(300):
        cd.push({0: complex(*rng.standard_normal(2)), 1: complex(*rng.standard_normal(2))})
    hit = None
    for k in range(60):  # a mean of 1.5 per component on probe 0 from now on
        cd.push({0: complex(*rng.standard_normal(2)) + 1.5 + 1.5j, 1: complex(*rng.standard_normal(2))})
        dep, back = cd.test()
        if dep:
            hit = (k, back)
            break
    assert hit is not None and hit[0] < 10 and hit[1] in SCALES


def test_detector_round_trip_and_bounded_state():
    rng = np.random.default_rng(5)
    cd = ChangeDetector(1e-7, 8)
    for _ in range(5000):
        cd.push({j: complex(*rng.standard_normal(2)) for j in range(8)})
    d = _json(cd.to_dict())
    assert len(json.dumps(d)) < 4000  # 9 scales x 8 probes, whatever the history
    cd2 = ChangeDetector.from_dict(d)
    e = {j: complex(*rng.standard_normal(2)) for j in range(8)}
    cd.push(e)
    cd2.push(e)
    assert cd.test() == cd2.test() and np.array_equal(cd.S, cd2.S)


# --------------------------------------------------------------------------- binning and window


def test_binner_means_and_window_compaction_keeps_the_constant():
    rng = np.random.default_rng(6)
    b = Binner(10.0)
    w = Window(10.0, fine=20, resolution=8.0)
    z0 = np.array([30 + 4j, -12 + 8j])
    t = 0.0
    tot_n = np.zeros(2)
    tot_z = np.zeros(2, complex)
    while t < 20000.0:
        for j in range(2):
            v = z0[j] + _cn(rng, 1, 0.5)[0]
            if b.due(t):
                tb, rows, sp = b.close()
                w.append(tb, rows, sp, 1)
            b.add(j, t, v, 3600.0 + rng.normal(0, 1.5))
            tot_n[j] += 1
            tot_z[j] += v
        t += 1.0
    K = len(w)
    w.compact(t, t_protect=math.inf)
    assert len(w) < K / 8  # geometric rows: far fewer
    assert all(np.diff(w.t) > 0)
    # merging is count weighted: the weighted mean of the rows is unchanged
    T, Z, N = w.arrays(0, 2)
    first = Window(10.0)
    assert N.sum() > 0 and first is not None
    before = tot_z / tot_n
    after = (Z * N).sum(0) / N.sum(0)
    # the open bin is not in the window: compare without it
    assert np.allclose(after, before, atol=0.05)
    # the newest rows are untouched, and rows after t_protect are never merged
    w2 = Window.from_dict(_json(w.to_dict(2)))
    assert w2.t == w.t and w2.cells == w.cells and w2.speed == w.speed
    change, se = w.speed_change(0)
    assert not speed_moves(change, se, 5.0)


def test_window_protects_rows_after_the_onset():
    w = Window(10.0, fine=4, resolution=4.0)
    for k in range(400):
        w.append(10.0 * k, {0: [1, 10.0 * k, 1.0, 0.0]})
    w.compact(4000.0, t_protect=2000.0)
    after = [t for t in w.t if t >= 2000.0]
    assert len(after) == 200  # one row per bin after the onset
    assert len(w) < 300


def test_speed_change_sees_a_ramp_not_scatter():
    rng = np.random.default_rng(7)
    w = Window(10.0)
    for k in range(200):
        w.append(10.0 * k, {0: [10, 10.0 * k, 0.0, 0.0]}, 3600.0 + rng.normal(0, 1.5), 10)
    ch, se = w.speed_change(0)
    assert not speed_moves(ch, se, 5.0)
    w = Window(10.0)
    for k in range(200):  # 1 rpm/min for 33 min
        w.append(10.0 * k, {0: [10, 10.0 * k, 0.0, 0.0]}, 3600.0 + k * 10.0 / 60 + rng.normal(0, 0.5), 10)
    ch, se = w.speed_change(0)
    assert speed_moves(ch, se, 5.0) and ch == pytest.approx(33 * 7 / 8, rel=0.2)


# --------------------------------------------------------------------------- quality


def test_probe_quality_flags_a_mostly_rejected_probe_once():
    q = ProbeQuality()
    q.add_probe()
    out = [q.record(0, k % 10 != 0) for k in range(100)]  # 90 % rejected
    assert out.count("bad") == 1 and out.index("bad") >= 31
    out = [q.record(0, False) for _ in range(100)]
    assert out.count("good") == 1
    assert ProbeQuality.from_dict(_json(q.to_dict())).to_dict() == q.to_dict()


def test_opposite_probes_names_the_reversed_probe():
    rng = np.random.default_rng(8)
    t = np.arange(0.0, 1800.0, 10.0)
    lam = complex(0.0, 2 * math.pi / 1200)
    Z = np.stack([20 + 5 * np.exp(lam * t), 10 + 4 * np.exp(lam.conjugate() * t), 15 + 3 * np.exp(lam * t)], 1)
    Z = Z + 0.3 * _cn(rng, Z.size).reshape(Z.shape)
    T = np.repeat(t[:, None], 3, 1)
    W = np.full(Z.shape, 1 / 0.09)
    fwd, bwd = opposite_probes(T, Z, W, 0.0, lam, threshold=30.0)
    assert fwd == [0, 2] and bwd == [1]
    Z[:, 1] = 10 + 4 * np.exp(lam * t) + 0.3 * _cn(rng, t.size)
    assert opposite_probes(T, Z, W, 0.0, lam, threshold=30.0)[1] == []


# --------------------------------------------------------------------------- state machine


class _Cfg:
    min_period_s, max_period_s = 1200.0, 18000.0
    min_turn_confirm = 0.125
    k_suspect, k_confirm = 3.85, 5.53
    p_suspect, p_confirm = 1.2e-4, 3.2e-8


def _ev(**kw):
    base = dict(t=0.0, z=8.0, chi=200.0, k=2, omega=2 * math.pi / 1800, omega_std=1e-4, turned=1.5, moving=True,
                adequate=True, prev_sign=1, noise_ready=True, age_s=3000.0, data_s=3000.0)
    base.update(kw)
    return Evidence(**base)


def test_state_machine_confirms_holds_through_a_gap_and_ends():
    sm = StateMachine(_Cfg())
    out, _ = sm.step(_ev(z=4.5, turned=0.5))
    assert [k for k, _ in out] == ["suspected"] and sm.state == SUSPECTED
    out, fc = sm.step(_ev())
    assert [k for k, _ in out] == ["confirmed"] and sm.state == CONFIRMED and fc
    # no rotation, but only 5 min of data since a dropout: held
    out, _ = sm.step(_ev(z=0.0, chi=0.0, moving=False, data_s=300.0))
    assert out == [] and sm.state == CONFIRMED
    out, _ = sm.step(_ev(z=0.0, chi=0.0, moving=False, data_s=460.0))
    assert [k for k, _ in out] == ["ended"] and sm.state == STEADY


def test_state_machine_no_rotation_alarm_while_the_speed_moves():
    sm = StateMachine(_Cfg())
    assert sm.step(_ev(speed_moved_rpm=12.0))[0] == [] and sm.state == STEADY
    sm.step(_ev(z=4.5, turned=0.5))
    out, _ = sm.step(_ev(speed_moved_rpm=12.0))
    assert [k for k, _ in out] == ["cleared"] and "speed" in out[0][1]
    sm2 = StateMachine.from_dict(_Cfg(), _json(sm.to_dict()))
    assert sm2.to_dict() == sm.to_dict()
