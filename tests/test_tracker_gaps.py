"""Dropouts inside a rotation (issue 12): a rotation is seen, never inferred across a
dropout. After a dropout that could hide 1/8 turn the data after it alone must show the
rotation before it is suspected or confirmed, and a spiral does not end while they show
it. Synthetic recordings (tests/test_tracker_issue12.make) and the state machine alone."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from test_tracker_issue12 import T0, make, run

from monitor.tracking.states import CONFIRMED, STEADY, SUSPECTED, Evidence, PostGap, StateMachine
from monitor.tracking.tracker import TrackerConfig


def _ev(z=30.0, omega=2 * math.pi / 1800, post=None, **kw):
    base = dict(t=T0, z=z, chi=1e3, k=2, omega=omega, omega_std=0.02 * abs(omega), turned=2 * math.pi,
                moving=True, adequate=True, prev_sign=1 if omega > 0 else -1, noise_ready=True, age_s=1e4,
                data_s=1e4, post=post)
    base.update(kw)
    return Evidence(**base)


def test_the_data_after_a_dropout_alone_must_show_the_rotation():
    """A fit across a dropout that turns strongly (z 30) while the data after the dropout
    alone do not (z 1), or turn the other way, or at another rate (an alias across it),
    raises nothing; with them agreeing it is suspected, then confirmed; a new dropout with
    too little seen after it does not clear the suspicion."""
    om = 2 * math.pi / 1800
    sm = StateMachine(TrackerConfig())
    assert sm.step(_ev(post=PostGap(z=1.0, sign=1, omega=om, omega_std=0.1 * om)))[0] == []
    assert sm.state == STEADY
    sm.step(_ev(post=PostGap(z=30.0, sign=-1, omega=-om, omega_std=0.1 * om)))  # the other direction
    assert sm.state == STEADY
    sm.step(_ev(post=PostGap(z=30.0, sign=1, omega=1.9 * om, omega_std=0.05 * om)))  # not the same rate
    assert sm.state == STEADY
    sm.step(_ev(turned=0.5, post=PostGap(z=30.0, sign=1, omega=1.05 * om, omega_std=0.05 * om)))
    assert sm.state == SUSPECTED  # 0.5 rad seen: suspected, too little to confirm
    sm.step(_ev(turned=0.05, z=3.0, post=PostGap(z=0.0, sign=1, omega=om, omega_std=om)))
    assert sm.state == SUSPECTED  # a new dropout, too little seen after it: the suspicion holds
    sm.step(_ev(post=PostGap(z=30.0, sign=1, omega=1.05 * om, omega_std=0.05 * om)))
    assert sm.state == CONFIRMED


def test_a_spiral_does_not_end_while_the_data_after_a_dropout_still_turn():
    """Confirmed; then the regime's fit across a dropout finds no rotation (z 0.5) over more
    than a quarter period of data, but the data after the dropout alone turn the same way
    (z 8): the state holds. Once they do not turn either, the spiral ends."""
    om = 2 * math.pi / 1800
    sm = StateMachine(TrackerConfig())
    sm.step(_ev())
    sm.step(_ev())
    assert sm.state == CONFIRMED
    out, _ = sm.step(_ev(z=0.5, data_s=0.3 * 1800, post=PostGap(z=8.0, sign=1, omega=om, omega_std=0.1 * om)))
    assert out == [] and sm.state == CONFIRMED
    out, _ = sm.step(_ev(z=0.5, data_s=0.3 * 1800, post=PostGap(z=0.5, sign=1, omega=om, omega_std=om)))
    assert [k for k, _ in out] == ["ended"]


def test_back_to_back_dropouts_over_the_onset_neither_alias_nor_end_the_spiral():
    """Issue 12 benchmark case #9 in small: the spiral starts inside the first of three
    dropouts (0.7, 0.6 and 0.45 turn) with one minute of data between them; then 1.3 turns
    of data. The tracker must not confirm a period that the snippets alias across the
    dropouts, and the spiral, once confirmed, never ends."""
    P = 1800.0
    pre = 900.0
    a1 = pre - 300.0
    gaps = [(a1, 0.7 * P)]
    gaps.append((gaps[-1][0] + gaps[-1][1] + 60.0, 0.6 * P))
    gaps.append((gaps[-1][0] + gaps[-1][1] + 60.0, 0.45 * P))
    for seed in (9, 10):
        samples, tru = make(period=P, snr=6.0, dt=10.0, n=3, pre=pre, turns=1.3 + 1.75 - 0.17, gaps=gaps,
                            seed=seed)
        tr, _ = run(samples)
        conf = [x for x in tr.alarms if x.kind == "confirmed"]
        assert conf, [x.kind for x in tr.alarms]
        assert conf[0].t >= T0 + gaps[-1][0] + gaps[-1][1]  # seen after the last dropout
        assert not [x for x in tr.alarms if x.kind == "ended"], [x.reason for x in tr.alarms]


def test_benchmark_case_9_is_confirmed_at_its_period_and_never_ends():
    """The issue-12 benchmark's case #9 (benchmarks/bench_tracker.py): a 3.4 h spiral that
    starts inside the first of three back-to-back dropouts (0.70, 0.61 and 0.47 turn, one
    minute of data between them). It used to be confirmed 10 min after the last dropout
    with a period of 41 min (the fit turned inside the dropouts), then ended. Now it is
    confirmed on the data after the dropouts, with the period's interval holding the truth,
    and does not end."""
    bench = _bench()
    case = bench.build_gap_matrix()[9]
    samples, tru = bench.spiral_samples(case)
    tr, _ = run(samples)
    conf = [x for x in tr.alarms if x.kind == "confirmed"]
    assert conf and not [x for x in tr.alarms if x.kind == "ended"], [x.reason for x in tr.alarms]
    lo, hi = conf[0].estimate.period_interval_s
    assert lo <= case["period_s"] <= hi, conf[0].reason
    assert conf[0].estimate.direction == "forward"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_tracker", Path(__file__).parents[1] / "benchmarks"
                                                  / "bench_tracker.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_the_dense_quiet_stream_of_the_benchmark_raises_no_rotation_alarm():
    """The issue-12 benchmark's quiet stream 'everything, dense' (4 days, 3 probes at 2 s,
    every defect, no rotation): it raised two suspicions (29.8 h and 82.4 h), each a fit
    turning inside a dropout of more than an hour that the data after it alone did not show."""
    bench = _bench()
    spec = next(s for s in bench.no_spiral_streams(1.0) if s["name"] == "everything, dense")
    res = bench.run_stream(spec)
    assert res["alarms"].get("suspected", 0) == 0 and res["alarms"].get("confirmed", 0) == 0, res["alarms"]
