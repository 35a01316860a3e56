"""The growth label "limit cycle" with its radius and period (issue 19, tracker part):
monitor.tracking.limitcycle, checked against the simulator's saturation law."""

import json
import math

import numpy as np
import pytest

from monitor.io.records import Sample
from monitor.tracking.limitcycle import BLOCKS, LIMIT_CYCLE, LimitCycle
from monitor.tracking.results import estimate_from_dict
from monitor.tracking.tracker import SpiralTracker, TrackerConfig

T0 = 1.7e9


def _saturating_recording(hours=12.0):
    from monitor.apps.scenario import parse_scenario
    from monitor.apps.simulate import simulate

    sc = {"scenario": {"name": "limit", "machine": "tg450", "start": "2021-06-15T00:00:00+00:00",
                       "duration": f"{hours} h"},
          "sampling": {"interval_s": 60, "truth_interval_s": 60},
          "probes": {"noise_um_pp": 0.5},
          "unbalance": [{"z": 13.0, "me_kg_m": 0.01}],
          "unbalance_target": {"hotspot": "SR1", "orbit_um_pp": 0.5},
          "hotspot": [{"name": n, "mechanism": "velocity", "q": 1e-3, "h": 6.64, "h_speed_rpm": 3600,
                       "saturation_um_pp": 20.0, "saturation": "rational"} for n in ("SR1", "SR2")],
          "schedule": [{"t": 0, "speed_rpm": 3600}]}
    return simulate(parse_scenario(sc)).recording


def test_a_saturating_spiral_is_a_limit_cycle_with_the_simulated_radius():
    """tg450, velocity model, h0 = 6.64, s_sat = 20 um pp (rational law), 3600 rpm: the
    spiral grows for about 1.5 h and levels off (period about 3.3 h). Once two turns
    are seen the tracker calls it a limit cycle; its radius at every probe is within 10 %
    of the simulated one (the mean distance of the noiseless 1x vector from its mean over
    the last simulated turn), and its period within 5 % of the turning rate's."""
    from monitor.apps.replay import _events_and_samples

    rec = _saturating_recording()
    t_first = rec.samples["t_s"].iloc[0]
    tr = SpiralTracker(TrackerConfig())
    late = []
    for _, kind, obj in _events_and_samples(rec):
        if kind == "sample":
            e = tr.update(obj)
            if e is not None and e.t - t_first > 9 * 3600:
                late.append(e)
    truth = rec.truth
    tt = truth["t_s"].to_numpy()
    per = 2 * math.pi / abs(late[-1].omega_rad_s)
    last = tt >= tt[-1] - per
    radius, rate = {}, {}
    for p in late[-1].probes:
        z = (truth[f"z_re_um[{p}]"] + 1j * truth[f"z_im_um[{p}]"]).to_numpy()[last]
        radius[p] = 2 * np.mean(np.abs(z - z.mean()))
        rate[p] = np.polyfit(tt[last], np.unwrap(np.angle(z - z.mean())), 1)[0]
    lc = [e for e in late if e.growth == LIMIT_CYCLE]
    assert all(e.state == "spiral confirmed" for e in late)
    assert len(lc) >= 0.5 * len(late)
    gov = max(radius, key=radius.get)
    for e in lc:
        for j, p in enumerate(e.probes):
            assert e.limit_cycle_um_pp[j] == pytest.approx(radius[p], rel=0.10), p
        assert e.limit_cycle_max_um_pp == pytest.approx(radius[gov], rel=0.10)
        assert e.limit_cycle_period_s == pytest.approx(2 * math.pi / abs(rate[gov]), rel=0.05)
        json.dumps(e.to_dict(), allow_nan=False)
    back = estimate_from_dict(json.loads(json.dumps(lc[-1].to_dict())))
    np.testing.assert_array_equal(back.limit_cycle_um_pp, lc[-1].limit_cycle_um_pp)
    # the checkpoint keeps the stage's history: a restored tracker gives the same labels
    tr2 = SpiralTracker.from_dict(json.loads(json.dumps(tr.to_dict())))
    assert tr2._lc.to_dict() == tr._lc.to_dict()


@pytest.mark.parametrize("growth", [2**0.5, 0.7])
def test_a_growing_or_decaying_spiral_is_never_a_limit_cycle(growth):
    rng = np.random.default_rng(7)
    P = 1800.0
    lam = complex(math.log(growth) / P, 2 * math.pi / P)
    tr = SpiralTracker(TrackerConfig())
    labels = set()
    for t in np.arange(0.0, 600.0 + 3.2 * P, 10.0):
        r = 8.0 * (np.exp(lam * max(t - 600.0, 0.0)) - 1)
        for j, (c, u) in enumerate(((40 + 10j, 1.0), (-20 + 30j, 0.6 + 0.3j))):
            z = c + u * r + 0.4 / math.sqrt(2) * complex(*rng.standard_normal(2))
            e = tr.update(Sample.from_phasor(T0 + t, f"P{j}", z, 3600.0))
            if e is not None:
                labels.add(e.growth)
                assert not np.isfinite(e.limit_cycle_um_pp).any() and math.isnan(e.limit_cycle_period_s)
    assert LIMIT_CYCLE not in labels
    assert ("growing" if growth > 1 else "decaying") in labels


def test_limit_cycle_stage_on_an_ellipse_and_a_spiral():
    """An elliptical orbit (forward and backward parts, as anisotropic bearings make it)
    is a limit cycle of the right mean radius; the same growing by 20 % a turn is not."""
    P = 3600.0
    for g, expect in ((1.0, LIMIT_CYCLE), (1.2, "growing"), (1 / 1.2, "decaying")):
        lc = LimitCycle()
        al = math.log(g) / P
        for t in np.arange(0.0, 2.2 * P, 30.0):
            amp = math.exp(al * t)
            z = 50 + amp * (10 * np.exp(2j * math.pi * t / P) + 3 * np.exp(-2j * math.pi * t / P))
            lc.add(t, {0: [3, t, z.real, z.imag]}, lambda j: 0.1, P)
        assert 2 * BLOCKS <= len(lc.blocks) <= 3 * BLOCKS
        assert lc.assess(2.2 * P, 1, P, kg=2.576, tol=0.1) == expect
        if expect == LIMIT_CYCLE:
            th = np.linspace(0, 2 * math.pi, 4001)[:-1]
            mean_r = np.mean(np.abs(10 * np.exp(1j * th) + 3 * np.exp(-1j * th)))
            assert lc.radius_um_pp[0] == pytest.approx(2 * mean_r, rel=0.01)
        back = LimitCycle.from_dict(json.loads(json.dumps(lc.to_dict())))
        assert back.to_dict() == lc.to_dict()


def test_estimates_of_version_2_checkpoints_read_without_the_new_fields():
    tr = SpiralTracker(TrackerConfig(noise_um=0.3))
    for k in range(200):
        e = tr.update(Sample.from_phasor(T0 + 10.0 * k, "X", 30 + 0.1j * k, 3600.0))
    d = e.to_dict()
    del d["limit_cycle_um_pp"], d["limit_cycle_period_s"]
    old = estimate_from_dict(d)
    assert old.limit_cycle_um_pp.shape == (1,) and math.isnan(old.limit_cycle_period_s)
