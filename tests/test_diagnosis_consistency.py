"""Consistency of the diagnosis verdicts (issue 16): none of these, family vs member, growth vs h*,
spirals that saturate within one piece. Recordings are simulated here (monitor.apps.simulate),
so the tests do not depend on the shipped recordings."""

from __future__ import annotations

import math
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import model
from model.thermal import shared_heat_ratio, thermal_modes
from monitor.apps.simulate import parse_scenario, simulate
from monitor.diagnosis.diagnosis import NONE, SegmentObservation, diagnose
from monitor.diagnosis.observe import observations_from_recording

RPM = math.pi / 30

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_diagnosis import SURVEY_EVENTS, SURVEY_SCHEDULE, tg450_scenario  # noqa: E402


def simulate_tg450(schedule, events, **kw):
    """A simulated tg450 recording (bench_diagnosis.tg450_scenario: velocity heat input)."""
    if "tg450" not in model.available_machines():
        pytest.skip("machine tg450 not shipped")
    text = tg450_scenario(schedule, events, **kw)
    return simulate(parse_scenario(tomllib.loads(text), source="test.toml")).recording


@pytest.fixture(scope="module")
def one_slip_ring():
    """The issue's case: a 3-speed recording of one slip ring (SR1) with velocity heat input."""
    rec = simulate_tg450(SURVEY_SCHEDULE, SURVEY_EVENTS, duration="12 h", seed=16)
    system = model.load_machine("tg450")
    obs, rows, _ = observations_from_recording(rec)
    return system, diagnose(system, obs)


def test_none_of_these_does_not_win_the_issue_case(one_slip_ring):
    _, d = one_slip_ring
    clean = [r for r in d.ranking if r.candidate is not None and r.failed == 0 and r.passed > 0]
    assert clean, [(r.label, r.passed, r.failed) for r in d.ranking]
    assert d.families[0][0] != NONE
    assert "for every candidate" not in d.reason


def test_family_verdict_and_member_are_named_apart(one_slip_ring):
    _, d = one_slip_ring
    assert d.identifiable and d.winner_family == "SR1+SR2" and d.winner.mechanism == "velocity"
    assert d.winner.hotspots == ("SR1",)  # the member that explains the data
    assert "family SR1+SR2 / velocity" in d.reason
    assert "identified member: SR1 / velocity" in d.reason
    labels = [r.label for r in d.ranking]
    assert "SR1+SR2 together / velocity" in labels and "SR1+SR2 / velocity" not in labels
    ans = d.to_dict()["answer"]
    assert ans["family_label"] == "family SR1+SR2 / velocity" and ans["member"] == "SR1 / velocity"
    assert "SR1 alone" in d.summary.sentence and "family SR1+SR2" in d.summary.sentence


def _obs(system, mech, h_rated, q, rpm, seed):
    """A segment from the model's own thermal mode (as tests/test_diagnosis.py)."""
    rng = np.random.default_rng(seed)
    W = rpm * RPM
    k = model.MECHANISMS[mech]
    p = h_rated * q / system.rated_speed ** (k + 1)
    tm = thermal_modes(system, W, shared_heat_ratio(system, W, mech, p * W ** (k + 1) / q, q, ["SR1", "SR2"]))
    a, om = float(tm.alpha_per_s[0]), float(tm.omega_rad_s[0])
    b = tm.probe_phasors[0] * 20.0
    s = 0.02 * abs(om)
    return SegmentObservation(rpm, 0.0, 3 * math.pi / abs(om), a + s * rng.normal(), s, om + s * rng.normal(), s,
                              1.5, tuple(tm.probes), tuple(b), tuple(np.full(len(b), 0.2)))


def test_growth_label_must_agree_with_h_against_h_star():
    demo = model.load_machine("demo_sr")
    obs = [_obs(demo, "velocity", 25.0, 1e-3, rpm, i) for i, rpm in enumerate((3200, 3400, 3600))]
    assert all(o.growth_label == "growing" for o in obs)
    d = diagnose(demo, obs)
    ev = {e.test: e for e in d.winner.evidence}
    for rpm in (3200, 3400, 3600):
        assert ev[f"growth vs h* @{rpm} rpm"].passed is True
    # the same data with one segment labelled "decaying": h > h* there, so the label disagrees
    bad = obs[:2] + [replace(obs[2], growth="decaying")]
    d2 = diagnose(demo, bad, summarize=True)
    r = next(x for x in d2.ranking if x.candidate is not None and x.candidate.key == d.winner.candidate.key)
    e = next(x for x in r.evidence if x.test == "growth vs h* @3600 rpm")
    assert e.passed is False and "disagrees" in e.detail and e.value > 1  # h / h*
    if d2.summary is not None:
        seg = [s for s in d2.summary.segments if abs(s["speed_rpm"] - 3600) < 1][0]
        assert seg["observed"] == "decaying" and seg["model_growth"] == "growing"


ONE_RUN = ([(0, 3600)], [(40, "brushes_in"), (75, "brushes_out")])


def test_a_spiral_saturating_within_its_piece_is_not_read_as_decaying():
    """The shipped survey's 3600 rpm run: the heat ratio falls 1.7 -> 1.0 within 35 min (s_sat 150 um pp);
    the plain single-exponential fit calls it decaying, which biased h low (issue 16). The piece
    must be labelled saturating with its onset growth rate closer to the truth; the same run
    without saturation must not be."""
    sat = simulate_tg450(*ONE_RUN, duration="3 h", seed=5, hotspots=("SR1", "SR2"), saturation_um_pp=150)
    lin = simulate_tg450(*ONE_RUN, duration="3 h", seed=5, hotspots=("SR1", "SR2"))
    truth = lin.truth
    alpha_true = float(truth["alpha_per_s"][truth["alpha_per_s"] > 0].iloc[0])
    obs_s, rows_s, _ = observations_from_recording(sat)
    obs_l, rows_l, _ = observations_from_recording(lin)
    on_s = [o for o in obs_s if o.heat_input]
    on_l = [o for o in obs_l if o.heat_input]
    assert len(on_s) == 1 and len(on_l) == 1
    assert on_l[0].growth_label == "growing"
    assert abs(on_l[0].alpha_per_s / alpha_true - 1) < 0.05
    o = on_s[0]
    assert o.growth_label == "saturating" and o.alpha_per_s > 0
    plain = next(r for r in rows_s if r.get("saturation"))
    assert abs(o.alpha_per_s - alpha_true) < abs(plain["alpha_per_s"] - alpha_true)


def test_saturating_survey_heat_ratio_is_not_biased_low():
    """The shipped speed survey's physics (both slip rings, velocity, h = 1.75 at 3600 rpm, heat ratio
    halved at a 150 um pp orbit), simulated here: the old single-exponential reading gave h(3600) 24 %
    low and called the 3600 rpm run decaying. Now the brush runs that saturate within their piece are
    labelled so, every growth label agrees with the winner's h vs h*, and h at 3600 rpm is within
    10 % of the truth (what remains is the saturation inside the early windows)."""
    rec = simulate_tg450(SURVEY_SCHEDULE, SURVEY_EVENTS, duration="12 h", seed=3200, hotspots=("SR1", "SR2"),
                         saturation_um_pp=150)
    system = model.load_machine("tg450")
    obs, _, _ = observations_from_recording(rec)
    d = diagnose(system, obs)
    assert d.identifiable and d.winner.mechanism == "velocity" and d.summary is not None
    assert not any(o.heat_input and o.growth_label == "decaying" for o in obs)
    assert all(e.passed for e in d.winner.evidence if e.test.startswith("growth vs h*"))
    h3600 = d.summary.h_operating
    assert d.summary.operating_speed_rpm == pytest.approx(3600) and abs(h3600 / 1.75 - 1) < 0.10, h3600
