"""Diagnosis (issue 6): inversion of measured thermal eigenvalues, ranking, verdicts, what-ifs, CLI."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import model
from model.thermal import shared_heat_ratio, thermal_modes
from monitor.diagnosis.diagnosis import (
    NONE,
    DiagnosisError,
    SegmentObservation,
    candidates,
    diagnose,
    hotspot_families,
    unstable_ranges,
)

ROOT = Path(__file__).resolve().parents[1]
RPM = math.pi / 30


@pytest.fixture(scope="module")
def demo():
    return model.load_machine("demo_sr")


def observe(system, hotspots, mech, h_rated, q, rpm, probes=None, rel=0.01, turns=1.5, rng=None, amp=20.0):
    """A synthetic segment from the model's own thermal mode (small noise)."""
    rng = rng or np.random.default_rng(0)
    W = rpm * RPM
    k = model.MECHANISMS[mech]
    p = h_rated * q / system.rated_speed ** (k + 1)
    h = p * W ** (k + 1) / q
    tm = thermal_modes(system, W, shared_heat_ratio(system, W, mech, h, q, hotspots))
    a, om = float(tm.alpha_per_s[0]), float(tm.omega_rad_s[0])
    ph = dict(zip(tm.probes, tm.probe_phasors[0] * amp))
    probes = probes or list(tm.probes)
    b = np.array([ph[x] for x in probes])
    bs = np.full(len(b), rel * amp)
    b = b + bs / math.sqrt(2) * (rng.normal(size=len(b)) + 1j * rng.normal(size=len(b)))
    s = 0.02 * abs(om)
    dur = turns * 2 * math.pi / abs(om)
    obs = SegmentObservation(rpm, 0.0, dur, a + s * rng.normal(), s, om + s * rng.normal(), s, turns,
                             tuple(probes), tuple(b), tuple(bs))
    return obs, {"alpha": a, "omega": om, "h": h, "p": p}


# --------------------------------------------------------------------------- input


def test_observation_validation():
    ok = dict(speed_rpm=3600, t_start=0, t_end=3600, alpha_per_s=1e-4, alpha_std=1e-5, omega_rad_s=1e-3,
              omega_std=1e-5, turns_observed=0.6, probes=("A", "B"), b=(1 + 1j, 2), b_std=(0.1, 0.1))
    o = SegmentObservation(**ok)
    assert o.direction == "forward" and o.growth_label == "growing"
    with pytest.raises(DiagnosisError, match="alpha_std"):
        SegmentObservation(**{**ok, "alpha_std": 0.0})
    with pytest.raises(DiagnosisError, match="same length"):
        SegmentObservation(**{**ok, "b_std": (0.1,)})
    with pytest.raises(DiagnosisError, match="growth"):
        SegmentObservation(**{**ok, "growth": "exploding"})
    assert SegmentObservation(**{**ok, "growth": "limit cycle"}).growth == "limit_circle"
    assert SegmentObservation(**{**ok, "heat_input": False}).growth_label == "heat_off"


def test_families_and_candidates(demo):
    assert hotspot_families(["SR1", "SR2", "NDE journal"]) == [("SR1", "SR2"), ("NDE journal",)]
    assert hotspot_families(["SR1", "SR2"], "none") == [("SR1",), ("SR2",)]
    c = candidates(demo)
    assert len(c) == 9  # (SR1+SR2, SR1, SR2) x 3 mechanisms
    assert {x.family for x in c} == {"SR1+SR2"}


def test_unstable_ranges_interpolates():
    rpm = np.array([1000.0, 2000.0, 3000.0, 4000.0])
    r = unstable_ranges(rpm, [1.0, 1.0, 4.0, 4.0], [2.0, 2.0, 2.0, np.nan], ["forward"] * 4)
    assert len(r) == 1 and 2000 < r[0][0] < 3000 and r[0][1] > 3000 and r[0][2] == "forward"


# --------------------------------------------------------------------------- inversion and ranking


def test_inversion_recovers_q_and_h(demo):
    o, tr = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600, rel=1e-4)
    o = replace(o, alpha_per_s=tr["alpha"], omega_rad_s=tr["omega"])  # exact eigenvalue
    d = diagnose(demo, [o], summarize=False)
    r = next(x for x in d.ranking if x.candidate is not None and x.candidate.key == "SR1+SR2 / velocity")
    assert r.q == pytest.approx(1e-3, rel=1e-3)
    assert r.h[0] == pytest.approx(tr["h"], rel=1e-3)
    assert r.segments[0].feasible


def test_two_speeds_identify_and_summarize(demo):
    rng = np.random.default_rng(3)
    obs = [observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, rpm, rng=rng)[0] for rpm in (3000, 3600)]
    d = diagnose(demo, obs)
    assert d.identifiable, d.reason
    assert d.answer[0] == "SR1+SR2" and d.answer[1] == "velocity" and d.answer[2] > 0.9
    s = d.summary
    assert s.direction == "forward"
    assert s.unstable_ranges and s.unstable_ranges[-1][2] == "forward"
    assert s.governing_mode is not None and s.governing_mode["orientation"] == "horizontal"
    assert 3000 < s.governing_mode["frequency_cpm"] < 3600  # the horizontal slip-ring mode
    assert s.margin is not None and s.margin < 1.0  # h = 12 above the threshold at 3600 rpm
    js = d.to_dict()
    json.dumps(js, allow_nan=False)
    names = [e["test"] for e in js["ranking"][0]["evidence"]]
    assert any(n.startswith("probe pattern") for n in names) and "cross-speed p, q" in names


def test_wrong_direction_fails_the_candidate(demo):
    o, _ = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600)
    flipped = replace(o, omega_rad_s=-o.omega_rad_s)  # backward: velocity turns forward here
    d = diagnose(demo, [flipped], summarize=False, mechanisms=["velocity"])
    vel = [r for r in d.ranking if r.candidate is not None]
    assert all(any(e.test.startswith("direction") and e.passed is False for e in r.evidence) for r in vel)
    assert d.ranking[0].candidate is None  # "none of these" wins


def test_less_than_a_quarter_turn_is_not_identifiable(demo):
    o, _ = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600)
    d = diagnose(demo, [replace(o, turns_observed=0.1)])
    assert not d.identifiable and "quarter turn" in d.reason and d.answer is None


def test_one_probe_one_speed_is_not_identifiable(demo):
    o, _ = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600, probes=["NDE X"])
    d = diagnose(demo, [o])
    assert not d.identifiable
    assert "one probe" in d.reason and "one speed" in d.reason
    assert any(e.passed is None and e.test.startswith("probe pattern") for e in d.ranking[0].evidence)


def test_straight_return_measures_q(demo):
    o, tr = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600)
    off = replace(o, alpha_per_s=-1.0e-3, alpha_std=2e-5, omega_rad_s=0.0, omega_std=2e-5, turns_observed=0.0,
                  heat_input=False)
    d = diagnose(demo, [o, off], summarize=False)
    top = d.winner
    assert top is not None and top.mechanism == "velocity"
    assert top.q == pytest.approx(1e-3, rel=0.05)
    assert any(e.test.startswith("straight return") for e in top.evidence)


def test_hidden_location_is_not_a_confident_answer():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_diagnosis as B

    system = B.build_machine("sr_bench")
    assert len(hotspot_families([h.name for h in system.hotspots])) >= 4
    rng = np.random.default_rng(5)
    obs = [observe(system, ["H2 seal"], "displacement", 1.0, 2e-3, rpm, rng=rng, rel=0.01)[0] for rpm in (2400, 3400)]
    d = diagnose(system, obs, summarize=False)
    assert d.answer is not None and d.answer[0] == "H2 seal" and d.answer[1] == "displacement"
    d2 = diagnose(system, obs, hotspots=[n for n in (h.name for h in system.hotspots) if n != "H2 seal"],
                  summarize=False)
    assert d2.answer is None or d2.answer[2] < 0.9 or d2.families[0][0] == NONE


def test_benchmark_smoke():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_diagnosis as B

    rows, _ = B.run(8, seed=7)
    m = B.metrics(rows)
    assert m["cases"] == 8 and m["thin_wrong_confident"] == 0


# --------------------------------------------------------------------------- what-if


def test_whatif_heat_and_bearings(demo):
    from monitor.diagnosis.whatif import WhatIfError, parse_modification, what_if

    q, p = 1e-3, 12.0 * 1e-3 / demo.rated_speed**2
    mod = parse_modification({"heat": {"ratio_factor": 0.5}, "analysis": {"speeds_rpm": [1000, 5000, 9]}})
    r = what_if("demo_sr", demo, ["SR1", "SR2"], "velocity", q, p, mod)
    assert r.after["h_rated"] == pytest.approx(0.5 * r.before["h_rated"])
    assert r.after["h_star_rated"] == pytest.approx(r.before["h_star_rated"])
    stiff = parse_modification({"bearing": [{"name": "END", "kxx_factor": 5.0}],
                                "pedestal": [{"bearing": "END", "kx_factor": 5.0}],
                                "analysis": {"speeds_rpm": [1000, 5000, 9]}})
    r2 = what_if("demo_sr", demo, ["SR1", "SR2"], "velocity", q, p, stiff)
    assert r2.after["h_star_rated"] > 1.5 * r2.before["h_star_rated"]  # SR mode moved away from rated speed
    json.dumps(r2.to_dict(), allow_nan=False)
    with pytest.raises(WhatIfError, match="unknown key"):
        parse_modification({"bearing": [{"name": "END", "kx_factor": 2}]})
    with pytest.raises(WhatIfError, match="no such bearing"):
        what_if("demo_sr", demo, ["SR1"], "velocity", q, p, parse_modification({"bearing": [{"name": "X", "kxx": 1.0}]}))


def test_whatif_span(demo):
    from monitor.diagnosis.whatif import apply_modification, parse_modification

    mod = parse_modification({"span": {"bearing": "END", "shift_m": 0.5}})
    new, notes, unavailable = apply_modification("demo_sr", mod)
    assert not unavailable and notes
    assert new.nodes_z[-1] == pytest.approx(demo.nodes_z[-1] + 0.5)
    assert new.probe("END X").z == pytest.approx(demo.probe("END X").z + 0.5)
    _, _, unavailable = apply_modification("compressor_seal", parse_modification({"span": {"bearing": "Bearing 13",
                                                                                           "shift_m": 0.1}}))
    assert unavailable and "ROSS" in unavailable[0]


def test_dump_toml_round_trip(tmp_path):
    import tomllib

    from monitor.diagnosis.whatif import dump_toml

    src = model.MACHINES_DIR / "demo_sr.toml"
    text = dump_toml(tomllib.loads(src.read_text()))
    p = tmp_path / "m.toml"
    p.write_text(text)
    a, b = model.load_machine(src), model.load_machine(p)
    assert a.n == b.n
    assert np.allclose(a.hotspot("SR1").um_per_K, b.hotspot("SR1").um_per_K)


# --------------------------------------------------------------------------- segmentation and CLI


def test_segmentation_helpers():
    from monitor.diagnosis.observe import heat_state, pieces, steady_segments
    from monitor.io.records import Event

    t = np.arange(0.0, 4 * 3600, 60.0)
    sp = np.where(t < 7200, 3200.0, 3600.0) + np.random.default_rng(0).normal(0, 1, t.size)
    sp[(t > 7000) & (t < 7400)] = np.linspace(3200, 3600, ((t > 7000) & (t < 7400)).sum())
    segs = steady_segments(t, sp)
    assert len(segs) == 2 and abs(segs[0][2] - 3200) < 2 and abs(segs[1][2] - 3600) < 2
    ev = [Event(1800.0, "brushes_in"), Event(5400.0, "brushes_out")]
    assert heat_state(ev, 100.0) is False and heat_state(ev, 2000.0) is True and heat_state(ev, 6000.0) is False
    pcs = pieces(segs, ev)
    assert [p["heat"] for p in pcs][:3] == [False, True, False]


def test_cli_diagnose_recording(tmp_path):
    from monitor.cli import main

    rec = ROOT / "recordings" / "displacement_backward.mcap"
    if not rec.exists():
        pytest.skip("recordings/displacement_backward.mcap not generated")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["diagnose", str(rec), "--machine", "compressor_seal", "--json"])
    assert rc == 0
    d = json.loads(buf.getvalue())
    assert d["schema"] == "spiralwatch.diagnose/2"
    ans = d["diagnosis"]["answer"]
    assert d["identifiable"] and ans["mechanism"] == "displacement" and ans["direction"] == "backward"


def test_cli_errors(tmp_path):
    from monitor.cli import main

    assert main(["diagnose", str(tmp_path / "missing.mcap"), "--machine", "demo_sr"]) == 2
    bad = tmp_path / "mod.toml"
    bad.write_text("[heat]\nratio = 2\n")
    rec = tmp_path / "r.csv"
    rec.write_text("x\n")
    assert main(["diagnose", str(rec), "--machine", "demo_sr", "--whatif", str(bad)]) == 2


def _shipped(name, machine="tg450"):
    rec = ROOT / "recordings" / f"{name}.mcap"
    if not rec.exists() or machine not in model.available_machines():
        pytest.skip(f"recordings/{name}.mcap or machine {machine} not shipped")
    import contextlib
    import io

    from monitor.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["diagnose", str(rec), "--machine", machine, "--json"]) == 0
    return json.loads(buf.getvalue())


def test_paper_test_recording():
    d = _shipped("paper_test_3600rpm")
    ans = d["diagnosis"]["answer"]
    assert d["identifiable"] and ans["kind"] == "slip rings" and ans["mechanism"] == "velocity"
    assert ans["direction"] == "forward"
    w = d["diagnosis"]["winner"]
    assert w["operating_speed_rpm"] == pytest.approx(3600) and w["margin_operating"] < 1  # growing at 3600 rpm
    assert any(s["observed"] == "growing" and abs(s["speed_rpm"] - 3600) < 5 for s in w["segments"])


def test_speed_survey_recording():
    d = _shipped("speed_survey")
    ans = d["diagnosis"]["answer"]
    assert d["identifiable"] and ans["mechanism"] == "velocity" and ans["direction"] == "forward"
    speeds = {round(o["speed_rpm"]) for o in d["diagnosis"]["observations"]}
    assert {3200, 3500, 3600} <= speeds


def test_no_probe_in_the_model_is_named_not_one_probe(demo):
    o, _ = observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, 3600, probes=["NDE X", "NDE Y"])
    o = replace(o, probes=("brg7 X", "brg7 Y"))  # the recording's names, none in demo_sr
    d = diagnose(demo, [o])
    assert not d.identifiable
    assert "no probe of the recording (brg7 X, brg7 Y) is in the machine model" in d.reason
    assert "one probe only" not in d.reason


def test_none_of_these_does_not_win_over_a_candidate_passing_all_its_tests(demo):
    obs = [observe(demo, ["SR1", "SR2"], "velocity", 12.0, 1e-3, rpm, rng=np.random.default_rng(i))[0]
           for i, rpm in enumerate((3200, 3400, 3600))]
    d = diagnose(demo, obs, prior={"none": 1e30}, summarize=False)  # a prior that makes "none" most probable
    none = next(r for r in d.ranking if r.candidate is None)
    clean = [r for r in d.ranking if r.candidate is not None and r.failed == 0 and r.passed > 0]
    assert clean and none.probability > max(r.probability for r in clean)
    assert d.families[0][0] != NONE
    assert (d.families[0][0], d.families[0][1]) in {(r.candidate.family, r.candidate.mechanism) for r in clean}
    assert "for every candidate" not in d.reason
    assert any("is not the verdict" in n for n in d.notes)
