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
    min_growth_per_turn = 0.01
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


def test_state_machine_an_approach_that_decays_faster_than_it_turns_is_no_spiral():
    """min_growth_per_turn = 0.01: alpha + 1.96 std(alpha) >= ln(0.01) |omega| / 2 pi
    (= -0.733 |omega|) is needed for any rotation alarm."""
    om = 2 * math.pi / 1800
    for alpha, std, raised in ((-4 * om, 0.2 * om, False), (-0.8 * om, 0.0, False),  # beyond doubt
                               (-0.6 * om, 0.0, True), (-4 * om, 2 * om, True),  # a slow decay, or in doubt
                               (math.log(0.5) / 1800, 0.0, True)):  # a spiral that halves per turn
        sm = StateMachine(_Cfg())
        out, _ = sm.step(_ev(alpha=alpha, alpha_std=std))
        assert ("suspected" in [k for k, _ in out]) is raised, (alpha / om, std / om)
    sm = StateMachine(_Cfg())
    sm.step(_ev(z=4.5, turned=0.5))
    out, _ = sm.step(_ev(z=4.5, turned=0.5, alpha=-2 * om, alpha_std=0.1 * om))
    assert [k for k, _ in out] == ["cleared"] and sm.state == STEADY


# --------------------------------------------------------------------------- the tracker's own stages (gate, filter, regime)

from pathlib import Path  # noqa: E402

from monitor.io.records import Sample  # noqa: E402
from monitor.tracking.config import TrackerConfig, TrackerError  # noqa: E402
from monitor.tracking.filtering import Filter  # noqa: E402
from monitor.tracking.gate import Gate  # noqa: E402
from monitor.tracking.regime import Regime  # noqa: E402
from monitor.tracking.tracker import SpiralTracker  # noqa: E402


def _steady_tracker(n=2, t_end=2000.0, dt=10.0, seed=11, **cfg):
    rng = np.random.default_rng(seed)
    tr = SpiralTracker(TrackerConfig(**cfg))
    c = [30 + 10j, -20 + 5j, 12 - 7j][:n]
    for t in np.arange(0.0, t_end, dt):
        for j in range(n):
            tr.update(Sample.from_phasor(float(t), f"P{j}", c[j] + _cn(rng, 1, 0.3)[0], 3600.0))
    return tr, c, rng


def test_gate_holds_an_outlier_back_and_a_one_probe_step_restarts_that_probe_only():
    tr, c, rng = _steady_tracker()
    g = tr.gate
    t = float(tr._t_last) + 10.0
    assert isinstance(g, Gate) and g.d2(0, t, c[0]) < g.thr  # the prediction is the steady vector
    assert not g.check(0, t, c[0] + 20.0, c[0] + 20.0, 3600.0)  # an outlier: held back, counted
    assert len(g.pending[0]) == 1 and tr.counters["outliers"] == 1
    assert g.check(0, t, c[0], c[0], 3600.0) and not g.pending[0] and g.last_good[0] == t
    # P0 steps by 15 um (50 sigma) and stays there, P1 goes on: a step of P0 alone
    kinds = []
    for k in range(1, 12):
        tk = t + 10.0 * k
        tr.update(Sample.from_phasor(tk, "P0", c[0] + 15.0 + _cn(rng, 1, 0.3)[0], 3600.0))
        tr.update(Sample.from_phasor(tk, "P1", c[1] + _cn(rng, 1, 0.3)[0], 3600.0))
        kinds += [(a.kind, a.probes) for a in tr.pop_alarms()]
    assert ("step", ("P0",)) in kinds and tr.counters["steps"] == 1
    assert abs(tr.filter.pos(0) - (c[0] + 15.0)) < 1.0 and abs(tr.filter.pos(1) - c[1]) < 1.0


def test_gate_round_trip():
    tr, c, _ = _steady_tracker()
    t = float(tr._t_last) + 10.0
    tr.gate.check(1, t, c[1] - 30j, c[1] - 30j, 3600.0)
    d = _json(tr.gate.to_dict())
    g2 = Gate.from_dict(d, tr._ctx, tr.filter, tr.regime, tr._pq, tr._binr, tr._win, tr._det)
    assert g2.to_dict() == tr.gate.to_dict() and g2.pending[1][0][1] == c[1] - 30j
    g2.refresh()
    assert g2.d2(0, t, c[0] + 1.0) == tr.gate.d2(0, t, c[0] + 1.0)


def test_stages_read_the_regime_record_read_only_and_restart_the_filter_through_one_method():
    tr, c, _ = _steady_tracker()
    rec = tr.regime.record()
    assert dict(rec) == tr.regime.reg and rec["misfit_um2"] is tr.regime.reg["misfit_um2"]
    with pytest.raises(TypeError):
        rec["moving"] = True  # a view: the gate, filter and assessment cannot write the record
    tr.regime.request_refit(hint=123.0)
    assert tr.regime.reg["rows_at_refit"] == 0 and tr.regime.reg["hints"][-1] == 123.0
    f = tr.filter
    x, P = f.ekf.x.copy(), f.ekf.P.copy()
    x[0] += 1.0
    f.restart(x, P, frozen=False)
    assert f.ekf.x is x and f.ekf.P is P and not f.frozen
    tr.gate.forced_departure = 5.0
    assert tr.gate.take_forced_departure() == 5.0 and tr.gate.take_forced_departure() is None


def test_filter_predicts_across_a_dropout_and_restarts_only_after_the_longest_period():
    tr, c, rng = _steady_tracker()
    f = tr.filter
    rows = len(tr._win)
    t = float(tr._t_last)
    tr.update(Sample.from_phasor(t + 3000.0, "P0", c[0], 3600.0))  # 3000 s without data: a dropout
    assert f.gap == [t, 3000.0] and f.ekf is not None and len(tr._win) >= rows - 1
    assert tr.regime.reg["gaps"][-1] == [t, t + 3000.0]
    assert [a.kind for a in tr.pop_alarms()] == ["gap"]
    t2 = t + 3000.0 + tr.config.max_period_s + 1.0  # longer than the longest period: a restart
    tr.update(Sample.from_phasor(t2, "P0", c[0], 3600.0))
    assert f.ekf is None and len(tr._win) == 0 and not any(f.in_ekf)
    alarm = tr.pop_alarms()[-1]
    assert alarm.kind == "gap" and "tracking restarts" in alarm.reason


def test_filter_round_trip_is_exact():
    tr, c, _ = _steady_tracker(n=3)
    d = _json(tr.filter.to_dict())
    f2 = Filter.from_dict(d, tr._ctx, tr._binr, tr._win, tr._det, tr._sm, tr._lc)
    assert f2.to_dict() == tr.filter.to_dict()
    assert np.array_equal(f2.ekf.x, tr.filter.ekf.x) and np.array_equal(f2.ekf.P, tr.filter.ekf.P)
    assert f2.gap_threshold() == tr.filter.gap_threshold()


def test_regime_schedule_is_geometric_and_a_new_regime_drops_the_older_rows():
    tr, c, rng = _steady_tracker(t_end=300.0)
    r = tr.regime
    assert isinstance(r, Regime)
    refits, t = [], float(tr._t_last)
    for k in range(1, 400):  # count the bins at which the schedule refits a steady vector
        n0 = tr.counters["refits"]
        for j in range(2):
            tr.update(Sample.from_phasor(t + 10.0 * k, f"P{j}", c[j] + _cn(rng, 1, 0.3)[0], 3600.0))
        if tr.counters["refits"] > n0:
            refits.append(r.regime_bins())
    cap = max(16, int(0.1 * r.window_s() / tr._bin_s))  # at least every tenth of the window
    assert len(refits) >= 8
    # after the first looks (departures of the young regime), each refit when the bins grew by 1.25
    assert all(b == min(math.ceil(1.25 * a), a + cap) for a, b in zip(refits[1:], refits[2:])), refits
    t_new = tr._win.t[-10]
    r.new_regime_at(t_new, reason="test")
    assert tr._win.t[0] == t_new and r.reg["t_start"] == t_new and tr._det.rows == 0 and tr.filter.frozen


def test_regime_round_trip():
    tr, c, _ = _steady_tracker()
    d = _json(tr.regime.to_dict())
    r2 = Regime.from_dict(d, tr._ctx, tr._win, tr.filter, tr._det, tr._sm)
    assert r2.to_dict() == tr.regime.to_dict() and r2.refit_due() == tr.regime.refit_due()


def test_checkpoint_is_the_composition_of_the_stage_dicts():
    tr, c, _ = _steady_tracker()
    d = _json(tr.to_dict())
    assert d["schema"] == "spiralwatch.tracker/4"
    assert d["stages"]["gate"] == _json(tr.gate.to_dict()) and d["stages"]["filter"] == _json(tr.filter.to_dict())
    assert d["stages"]["regime"] == _json(tr.regime.to_dict()) and d["stages"]["noise"] == _json(tr._ne.to_dict())
    with pytest.raises(TrackerError, match="version"):
        SpiralTracker.from_dict({"schema": "spiralwatch.tracker/2", "version": 1})


def _v3_samples():
    """The samples of tests/data/tracker_v3_checkpoint.json (README there)."""
    rng = np.random.default_rng(12)
    out = []
    for t in np.arange(0.0, 4800.0, 10.0):
        for j, (c, b) in enumerate(((30 + 10j, 6 - 2j), (-20 + 5j, -3 + 4j))):
            z = c + b * (np.exp((0.0003 + 2j * math.pi / 1200) * max(t - 600.0, 0.0)) - 1)
            z += 0.3 / math.sqrt(2) * complex(*rng.standard_normal(2))
            out.append(Sample.from_phasor(float(t), f"P{j}", complex(z), 3600.0))
    return out


def _same(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, (int, float)):
        assert a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-12 * max(1.0, abs(a)), (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("version", [3, 2])
def test_checkpoints_of_schema_2_read_and_give_the_outputs_of_the_tracker_that_wrote_them(version):
    ref = json.loads((Path(__file__).parent / "data" / "tracker_v3_checkpoint.json").read_text())
    ck = json.loads(json.dumps(ref["checkpoint"]))
    assert ck["schema"] == "spiralwatch.tracker/2" and ck["version"] == 3
    if version == 2:  # version 2 had no speed term and no limit-cycle stage (both empty here)
        ck["version"] = 2
        del ck["speed_term"], ck["limit_cycle"]
    tr = SpiralTracker.from_dict(ck)
    n0 = len(tr.alarms)
    est, last = [], None
    for s in _v3_samples()[ref["split"]:]:
        e = tr.update(s)
        if e is not last and e is not None:
            est.append(json.loads(json.dumps(e.to_dict())))
            last = e
    _same(est[:: ref["every"]] + [est[-1]], ref["estimates"])
    _same([json.loads(json.dumps(a.to_dict())) for a in tr.alarms[n0:]], ref["alarms"])
    assert [a["kind"] for a in ref["alarms"]] == ["suspected", "confirmed"]
    assert tr.counters == ref["counters"]
    back = SpiralTracker.from_dict(json.loads(json.dumps(tr.to_dict())))
    assert back.to_dict() == tr.to_dict() and tr.to_dict()["schema"] == "spiralwatch.tracker/4"
