"""Limit cycles of saturating hot spots (model.limit): closed forms, two solvers, statuses,
errors, and the check against long runs of the slow-time simulator."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import model
from model.errors import ModelError
from model.limit import SaturationLaw, compare_limit_cycles, limit_cycle, limit_cycles
from model.thermal import loop_gains, thermal_modes, HeatInput

RPM = math.pi / 30.0


@pytest.fixture(scope="module")
def tg450():
    return model.load_machine("tg450")


@pytest.fixture(scope="module")
def demo():
    return model.load_machine("demo_sr")


# ----------------------------------------------------------------------------- the law


def test_laws_match_the_simulator_definitions():
    r = np.array([0.0, 0.5, 1.0, 3.0])
    assert np.allclose(SaturationLaw("rational", 20.0).factor_r(r), 1 / (1 + r**2))
    assert np.allclose(SaturationLaw("tanh", 20.0).factor_r(r), [1.0, *(np.tanh(r[1:]) / r[1:])])
    assert SaturationLaw("rational", 20.0).factor(20.0) == 0.5
    assert SaturationLaw("tanh", 10.0).factor(10.0) == pytest.approx(math.tanh(1.0))


@pytest.mark.parametrize("law", [SaturationLaw("rational", 20.0), SaturationLaw("tanh", 7.0),
                                 SaturationLaw.table([0, 1, 2, 4], [1, 0.6, 0.6, 0.1], 5.0)])
def test_inverse_is_the_smallest_orbit_with_that_factor(law):
    for y in (0.95, 0.6, 0.3, 0.11):
        r = law.inverse_r(y)
        assert law.factor_r(r) == pytest.approx(y, rel=1e-9)
        assert law.factor_r(r * (1 - 1e-6)) >= y  # nothing smaller reaches y
    assert law.inverse_r(1.0) == 0.0


def test_table_floor_and_hold_beyond_the_end():
    law = SaturationLaw.table([0, 1, 2], [1, 0.5, 0.4], 10.0)
    assert law.floor == 0.4
    assert law.factor_r(50.0) == 0.4
    assert math.isinf(law.inverse_r(0.3))


@pytest.mark.parametrize("kw, match", [
    (dict(kind="rational", s_sat_um_pp=0.0), r"s_sat=0.0 um pp must be finite and > 0"),
    (dict(kind="tanh", s_sat_um_pp=-3.0), r"s_sat=-3.0"),
    (dict(kind="rational", s_sat_um_pp=float("nan")), r"s_sat=nan"),
    (dict(kind="cubic", s_sat_um_pp=1.0), r"saturation law 'cubic': use one of rational, tanh, table"),
    (dict(kind="rational", s_sat_um_pp=1.0, table_r=(0, 1), table_f=(1, 0.5)), r"takes no table"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0, 1, 2), table_f=(1, 0.5, 0.7)),
     r"f rises from 0.5 at r = 1 to 0.7 at r = 2 \(row 3\): a saturation law must not increase"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0, 1), table_f=(1, 1)), r"does not decrease"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0, 1), table_f=(0.9, 0.5)), r"f\(0\) = 0.9 must be 1"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0.5, 1), table_f=(1, 0.5)), r"first row must be r = 0"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0, 2, 1), table_f=(1, 0.5, 0.4)), r"r must strictly increase"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0, 1), table_f=(1, -0.5)), r"must be >= 0"),
    (dict(kind="table", s_sat_um_pp=1.0, table_r=(0,), table_f=(1,)), r"at least 2 rows"),
    (dict(kind="table", s_sat_um_pp=0.0, table_r=(0, 1), table_f=(1, 0.5), source="law.csv"),
     r"s_sat=0.0 um pp must be finite and > 0 \(law.csv\)"),
])
def test_bad_laws_are_refused_with_the_value_and_the_bound(kw, match):
    with pytest.raises(ModelError, match=match):
        SaturationLaw(**kw)


_CI = bool(__import__("os").environ.get("CI"))


@settings(max_examples=60, deadline=None, derandomize=_CI)
@given(steps=st.lists(st.tuples(st.floats(0.01, 3.0), st.floats(0.0, 0.5)), min_size=1, max_size=8),
       y=st.floats(0.01, 0.999))
def test_table_law_inverse_is_the_first_crossing(steps, y):
    """Any non-increasing table: f(inverse(y)) = y where y lies above the floor, and no smaller r reaches y."""
    r = np.concatenate([[0.0], np.cumsum([a for a, _ in steps])])
    f = np.concatenate([[1.0], np.maximum(1.0 - np.cumsum([b for _, b in steps]), 0.0)])
    if f[-1] >= 1.0:
        with pytest.raises(ModelError, match="does not decrease"):
            SaturationLaw.table(r, f, 10.0)
        return
    law = SaturationLaw.table(r, f, 10.0)
    x = law.inverse_r(y)
    if y <= law.floor:
        assert math.isinf(x)
        return
    assert law.factor_r(x) == pytest.approx(y, abs=1e-12)
    grid = np.linspace(0.0, x, 200)[:-1]
    assert np.all(law.factor_r(grid) >= y - 1e-12)


@settings(max_examples=8, deadline=None, derandomize=_CI)
@given(a=st.floats(1.2, 8.0), b=st.floats(1.2, 8.0), kind=st.sampled_from(["rational", "tanh"]))
def test_more_heat_gives_a_larger_stable_cycle(tg450, a, b, kind):
    """The limit orbit grows with h0 (one law, one machine, 3600 rpm) and every cycle is stable."""
    lo, hi = sorted((a, b))
    law = SaturationLaw(kind, 20.0)
    c_lo = limit_cycle(tg450, 3600 * RPM, "velocity", lo, law)
    c_hi = limit_cycle(tg450, 3600 * RPM, "velocity", hi, law)
    assert c_lo.stable and c_hi.stable
    assert np.max(c_hi.orbit_um_pp) >= np.max(c_lo.orbit_um_pp) * (1 - 1e-9)


# ----------------------------------------------------------------------------- physics


@pytest.mark.parametrize("name, rpm, mech", [("tg450", 3600, "velocity"), ("tg450", 3000, "displacement"),
                                             ("demo_sr", 3000, "displacement"), ("demo_sr", 4500, "displacement")])
@pytest.mark.parametrize("kind", ["rational", "tanh"])
def test_one_hot_spot_matches_the_quasi_static_closed_form(name, rpm, mech, kind):
    """One hot spot: alpha(s) = q (h0 f(s/s_sat) Re G - 1), omega = q h Im G (THEORY.md section 6).

    The exact reduced problem and the closed form differ by O(q/W) (~1e-5 here)."""
    system = model.load_machine(name)
    W, q, s_sat = rpm * RPM, 1e-3, 20.0
    G = loop_gains(system, W, mech, ["SR1"])["SR1"]
    assert G.real > 0
    law = SaturationLaw(kind, s_sat)
    h0 = 3.0 / G.real
    lc = limit_cycle(system, W, mech, h0, law, q=q, hotspots=["SR1"])
    assert lc.status == "limit_cycle"
    r = law.inverse_r(1.0 / (h0 * G.real))
    assert lc.orbit_um_pp[0] == pytest.approx(s_sat * r, rel=1e-3)
    if kind == "rational":
        assert lc.orbit_um_pp[0] == pytest.approx(s_sat * math.sqrt(2.0), rel=1e-3)
    assert lc.omega_rad_s == pytest.approx(q * G.imag / G.real, rel=1e-3, abs=1e-3 * q)
    assert lc.h_star == pytest.approx(1.0 / G.real, rel=1e-3)
    # d alpha / d s = q h0 Re G f'(s / s_sat) / s_sat
    eps = 1e-6
    fprime = (law.factor_r(r + eps) - law.factor_r(r - eps)) / (2 * eps)
    assert lc.dalpha_ds == pytest.approx(q * h0 * G.real * fprime / s_sat, rel=1e-2)
    assert lc.stable and lc.dalpha_ds < 0


def test_two_hot_spots_newton_and_fixed_point_agree(tg450):
    law = SaturationLaw("rational", 20.0)
    a = limit_cycle(tg450, 3600 * RPM, "velocity", 6.64, law)
    b = limit_cycle(tg450, 3600 * RPM, "velocity", 6.64, law, method="fixed-point")
    assert a.diagnostics["method"] == "newton" and b.diagnostics["method"] == "fixed-point"
    assert np.allclose(a.orbit_um_pp, b.orbit_um_pp, rtol=1e-6)
    assert np.allclose(a.probe_radius_um_pp, b.probe_radius_um_pp, rtol=1e-6)
    assert a.period_s == pytest.approx(b.period_s, rel=1e-6)


def test_the_cycle_is_neutral_and_self_consistent(tg450):
    """With the reported saturated heat ratios the largest thermal growth rate is zero,
    and the reported orbits are those the saturation law turns into those ratios."""
    W, q = 3600 * RPM, 1e-3
    law = SaturationLaw("tanh", 15.0)
    lc = limit_cycle(tg450, W, "velocity", 4.0, law, q=q)
    assert lc.status == "limit_cycle" and lc.stable and lc.direction == "forward"
    assert np.allclose(lc.heat_ratio_eff, 4.0 * law.factor(lc.orbit_um_pp), rtol=1e-12)
    inputs = [HeatInput(n, "velocity", q, h * q / W**2) for n, h in zip(lc.hotspots, lc.heat_ratio_eff)]
    tm = thermal_modes(tg450, W, inputs)
    assert abs(np.max(tm.alpha_per_s)) < 1e-8 * q
    assert lc.period_s == pytest.approx(2 * math.pi / abs(tm.omega_rad_s[np.argmax(tm.alpha_per_s)]), rel=1e-6)
    assert np.all(lc.orbit_um_pp > 0) and np.all(lc.bow_um > 0)
    big = int(np.argmax(lc.probe_radius_um_pp))
    assert lc.probe_phase_lag_diff_deg[big] == 0.0
    assert np.all(np.abs(lc.probe_phase_lag_diff_deg) <= 180.0)


def test_a_dense_table_reproduces_the_rational_law(tg450):
    r = np.linspace(0.0, 20.0, 4001)
    tab = SaturationLaw.table(r, 1 / (1 + r**2), 20.0)
    a = limit_cycle(tg450, 3600 * RPM, "velocity", 6.64, tab)
    b = limit_cycle(tg450, 3600 * RPM, "velocity", 6.64, SaturationLaw("rational", 20.0))
    assert np.allclose(a.orbit_um_pp, b.orbit_um_pp, rtol=1e-4)


# ----------------------------------------------------------------------------- no limit cycle


def test_below_threshold_says_so(tg450):
    lc = limit_cycle(tg450, 3600 * RPM, "velocity", 0.5, SaturationLaw("rational", 20.0))
    assert lc.status == "below_threshold" and not lc.exists
    assert "below the threshold" in lc.message and "no limit cycle" in lc.message
    assert lc.h_star == pytest.approx(0.9625, rel=1e-3)  # tg450 velocity threshold at 3600 rpm (issue 16 refit; was 0.9657)
    assert np.all(np.isnan(lc.orbit_um_pp)) and np.all(np.isnan(lc.probe_radius_um_pp))
    assert lc.to_dict()["stable"] is None


def test_no_unstable_mode_says_so(demo):
    # velocity heat input at SR1 of demo_sr alone: Re G_b < 0 at 3600 rpm, no threshold at any h
    lc = limit_cycle(demo, 3600 * RPM, "velocity", 50.0, SaturationLaw("rational", 20.0), hotspots=["SR1"])
    assert lc.status == "no_threshold"
    assert "no thermal mode" in lc.message and "grows" in lc.message
    assert math.isnan(lc.h_star)


def test_a_law_whose_floor_stays_above_threshold_is_unbounded(tg450):
    law = SaturationLaw.table([0, 1, 2], [1, 0.6, 0.5], 20.0)
    lc = limit_cycle(tg450, 3600 * RPM, "velocity", 4.0, law)  # 4 * 0.5 > h* = 0.97
    assert lc.status == "unbounded" and "keeps growing" in lc.message
    lc2 = limit_cycle(tg450, 3600 * RPM, "velocity", 1.5, law)  # 1.5 * 0.6 < 0.97 < 1.5
    assert lc2.status == "limit_cycle" and lc2.stable


@pytest.mark.parametrize("args, kw, match", [
    ((0.0, "velocity", 6.64), {}, r"speed=0.0 rad/s must be finite and > 0"),
    ((377.0, "velocity", -1.0), {}, r"h0=-1.0 must be finite and >= 0"),
    ((377.0, "velocity", 6.64), {"q": 0.0}, r"q=0.0 1/s must be finite and > 0"),
    ((377.0, "friction", 6.64), {}, r"unknown heat-input mechanism 'friction'"),
    ((377.0, "velocity", 6.64), {"hotspots": ["SR9"]}, r"SR9"),
    ((377.0, "velocity", 6.64), {"method": "secant"}, r"unknown method 'secant'"),
])
def test_bad_arguments_raise_model_errors(tg450, args, kw, match):
    W, mech, h0 = args
    with pytest.raises(ModelError, match=match):
        limit_cycle(tg450, W, mech, h0, SaturationLaw("rational", 20.0), **kw)


def test_law_must_be_a_saturation_law(tg450):
    with pytest.raises(ModelError, match="must be a SaturationLaw"):
        limit_cycle(tg450, 377.0, "velocity", 6.64, 20.0)


# ----------------------------------------------------------------------------- sweep, what-if


def test_sweep_holds_p_when_given_a_reference_speed(tg450):
    law = SaturationLaw("rational", 20.0)
    sw = limit_cycles(tg450, np.array([3200, 3600]) * RPM, "velocity", 6.64, law, h_reference_speed=3600 * RPM)
    assert sw.cycles[0].h0 == pytest.approx(6.64 * (3200 / 3600) ** 2)
    assert sw.cycles[1].h0 == pytest.approx(6.64)
    assert sw.radius("NDE X").shape == (2,) and np.all(sw.radius("NDE X") > 0)
    text = json.dumps(sw.to_dict(), allow_nan=False)
    assert '"status": "limit_cycle"' in text
    with pytest.raises(ModelError, match="probe 'nope'"):
        sw.radius("nope")


def test_tilting_pad_modification_drops_the_limit_cycle_below_30_percent(tg450):
    """Eckert et al., section 4.5: 'the vibration level is expected to drop to less than
    30 % of the original value' (tg450 -> tg450-modified, velocity model, 3600 rpm)."""
    after = model.load_machine("tg450-modified")
    law = SaturationLaw("rational", 20.0)
    cmp_ = compare_limit_cycles(tg450, after, 3600 * RPM, "velocity", 6.64, law)
    assert cmp_.before.exists and cmp_.after.exists
    assert cmp_.after.h_star > 3 * cmp_.before.h_star
    assert 0 < cmp_.orbit_ratio < 0.3
    assert all(0 < v < 0.3 for v in cmp_.probe_ratio.values())
    assert "% of the original" in cmp_.message and "s_sat = 20 um pp" in cmp_.message
    json.dumps(cmp_.to_dict(), allow_nan=False)
    # low-friction brushes on top (h times 0.1): below the new threshold, nothing left of the spiral
    gone = compare_limit_cycles(tg450, after, 3600 * RPM, "velocity", 6.64, law, heat_factor_after=0.1)
    assert gone.after.status == "below_threshold" and gone.orbit_ratio == 0.0
    assert "no limit cycle" in gone.message


# ----------------------------------------------------------------------------- against the simulator


def _simulated_circle(machine, rpm, law, h0, s_sat, q, hours, orbit_unbalance_um_pp=0.5, h_speed_rpm=None):
    """Run the slow-time simulator (monitor.apps.simulate) to its limit circle.

    A residual unbalance of ``orbit_unbalance_um_pp`` at SR1 (1 % of the limit orbit)
    starts the spiral; the radius at each probe is the mean distance of the noiseless 1x
    phasor (truth table) from its mean over the last turn."""
    from monitor.apps.scenario import parse_scenario
    from monitor.apps.simulate import simulate

    sc = {
        "scenario": {"name": "limit", "machine": machine, "start": "2021-06-15T00:00:00+00:00",
                     "duration": f"{hours} h"},
        "sampling": {"interval_s": 600, "truth_interval_s": 60},
        "unbalance": [{"z": 13.0, "me_kg_m": 0.01}],
        "unbalance_target": {"hotspot": "SR1", "orbit_um_pp": orbit_unbalance_um_pp},
        "hotspot": [{"name": n, "mechanism": "velocity", "q": q, "h": h0, "h_speed_rpm": h_speed_rpm or rpm,
                     "saturation_um_pp": s_sat, "saturation": law} for n in ("SR1", "SR2")],
        "schedule": [{"t": 0, "speed_rpm": rpm}],
    }
    truth = simulate(parse_scenario(sc)).recording.truth
    return truth


def _check_against_simulation(system, machine, rpm, law, h0, s_sat, q, hours):
    lc = limit_cycle(system, rpm * RPM, "velocity", h0, SaturationLaw(law, s_sat), q=q)
    assert lc.status == "limit_cycle" and lc.stable
    truth = _simulated_circle(machine, rpm, law, h0, s_sat, q, hours)
    t = truth["t_s"].to_numpy() - truth["t_s"].iloc[0]
    assert t[-1] > 2 * lc.period_s
    last = t >= t[-1] - lc.period_s
    for j, p in enumerate(lc.probes):
        z = (truth[f"z_re_um[{p}]"] + 1j * truth[f"z_im_um[{p}]"]).to_numpy()[last]
        radius = 2 * np.mean(np.abs(z - z.mean()))
        # the issue asks for 5 %; measured 1e-4 to 3e-4 (O(q/W) model difference and the
        # 1 % unbalance): 1 % still catches a wrong orbit ratio, law or probe scaling
        assert radius == pytest.approx(lc.probe_radius_um_pp[j], rel=0.01), p
    for j, h in enumerate(lc.hotspots):
        orbit = truth[f"orbit_um_pp[{h}]"].to_numpy()[last]
        assert np.mean(orbit) == pytest.approx(lc.orbit_um_pp[j], rel=0.01), h
    # the vector turns at the model's rate: the phase of the rotating part advances by omega t
    p = lc.probes[int(np.argmax(lc.probe_radius_um_pp))]
    z = (truth[f"z_re_um[{p}]"] + 1j * truth[f"z_im_um[{p}]"]).to_numpy()[last]
    turn = np.unwrap(np.angle(z - z.mean()))
    rate = np.polyfit(t[last], turn, 1)[0]
    assert rate == pytest.approx(lc.omega_rad_s, rel=0.01)


def test_limit_circle_matches_a_long_simulation(tg450):
    """tg450, velocity model, h0 = 6.64 and s_sat = 20 um pp (the paper's numbers), 3600 rpm."""
    _check_against_simulation(tg450, "tg450", 3600, "rational", 6.64, 20.0, 1e-3, 8)


@pytest.mark.slow
@pytest.mark.parametrize("rpm", [3200, 3500, 3600])
@pytest.mark.parametrize("law, h0, s_sat", [("rational", 6.64, 20.0), ("tanh", 6.64, 20.0), ("rational", 1.75, 60.0),
                                            ("tanh", 2.0, 30.0)])
def test_limit_circles_match_long_simulations(tg450, rpm, law, h0, s_sat):
    _check_against_simulation(tg450, "tg450", rpm, law, h0, s_sat, 1e-3, 30)


# ----------------------------------------------------------------------------- h0 and s_sat from circles


def _observed(system, rpm, h0, law, q, probe="NDE X", **kw):
    from monitor.diagnosis.limitfit import LimitObservation

    lc = limit_cycle(system, rpm * RPM, "velocity", h0, law, q=q)
    return LimitObservation(rpm, probe, lc.radius(probe), lc.period_s, **kw), lc


def test_fit_from_circles_at_two_speeds_recovers_h0_and_s_sat(tg450):
    from monitor.diagnosis.limitfit import fit_saturation

    law, q = SaturationLaw("rational", 30.0), 5e-4
    o1, _ = _observed(tg450, 3600, 1.75, law, q, direction="forward")
    o2, _ = _observed(tg450, 3200, 1.75 * (3200 / 3600) ** 2, law, q, probe="END Y")
    fit = fit_saturation(tg450, [o1, o2], "velocity")
    assert fit.status == "identified", fit.message
    assert fit.h0 == pytest.approx(1.75, rel=1e-4)
    assert fit.s_sat_um_pp == pytest.approx(30.0, rel=1e-4)
    assert fit.q_per_s == pytest.approx(q, rel=1e-4)
    assert np.allclose(fit.predicted_radius_um_pp, [o1.radius_um_pp, o2.radius_um_pp], rtol=1e-4)
    json.dumps(fit.to_dict(), allow_nan=False)


def test_fit_from_one_circle_and_its_early_growth(tg450):
    from monitor.diagnosis.limitfit import fit_saturation
    import dataclasses

    law, q, h0 = SaturationLaw("tanh", 25.0), 1e-3, 3.0
    o, _ = _observed(tg450, 3600, h0, law, q)
    W = 3600 * RPM
    growth = float(np.max(thermal_modes(tg450, W, model.shared_heat_ratio(tg450, W, "velocity", h0, q)).alpha_per_s))
    fit = fit_saturation(tg450, [dataclasses.replace(o, growth_per_s=growth)], "velocity", law="tanh")
    assert fit.status == "identified", fit.message
    assert fit.h0 == pytest.approx(h0, rel=1e-4)
    assert fit.s_sat_um_pp == pytest.approx(25.0, rel=1e-4)
    assert fit.law == SaturationLaw("tanh", fit.s_sat_um_pp)


def test_one_circle_alone_gives_the_family_and_says_so(tg450):
    from monitor.diagnosis.limitfit import fit_saturation

    law, q = SaturationLaw("rational", 30.0), 5e-4
    o, lc = _observed(tg450, 3600, 1.75, law, q)
    fit = fit_saturation(tg450, [o], "velocity")
    assert fit.status == "family" and math.isnan(fit.h0)
    assert "identifies only" in fit.message
    assert fit.q_per_s == pytest.approx(q, rel=0.03)  # from the period at the threshold shape
    assert np.all(fit.family_h0 > lc.h_star)
    # every member reproduces the circle's orbit (equal-orbit approximation: within the hot spots' spread)
    for s_sat, h in list(zip(fit.family_s_sat_um_pp, fit.family_h0))[::8]:
        other = limit_cycle(tg450, 3600 * RPM, "velocity", h, SaturationLaw("rational", s_sat), q=q)
        assert other.radius("NDE X") == pytest.approx(o.radius_um_pp, rel=0.05)


def test_fit_refuses_a_candidate_that_turns_the_other_way(tg450):
    from monitor.diagnosis.limitfit import fit_saturation

    o, _ = _observed(tg450, 3600, 1.75, SaturationLaw("rational", 30.0), 5e-4, direction="backward")
    fit = fit_saturation(tg450, [o], "velocity")
    assert fit.status == "inconsistent" and "other way" in fit.message


@pytest.mark.parametrize("kw, match", [
    (dict(speed_rpm=3600, probe="NDE X", radius_um_pp=-1.0, period_s=3600), r"radius_um_pp=-1.0 must be finite and > 0"),
    (dict(speed_rpm=3600, probe="NDE X", radius_um_pp=10.0, period_s=float("inf")), r"period_s=inf"),
    (dict(speed_rpm=3600, probe="NDE X", radius_um_pp=10.0, period_s=3600, direction="up"), r"direction='up'"),
    (dict(speed_rpm=3600, probe="NDE X", radius_um_pp=10.0, period_s=3600, growth_per_s=-1e-4), r"growth_per_s"),
])
def test_bad_observations_are_refused(kw, match):
    from monitor.diagnosis.limitfit import LimitFitError, LimitObservation

    with pytest.raises(LimitFitError, match=match):
        LimitObservation(**kw)


def test_fit_checks_probe_law_and_count(tg450):
    from monitor.diagnosis.limitfit import LimitFitError, LimitObservation, fit_saturation

    o = LimitObservation(3600, "NDE Z", 10.0, 3600)
    with pytest.raises(LimitFitError, match=r"probe 'NDE Z'.*have: DE X"):
        fit_saturation(tg450, [o], "velocity")
    with pytest.raises(LimitFitError, match="no limit circles"):
        fit_saturation(tg450, [], "velocity")
    with pytest.raises(LimitFitError, match="law 'cubic'"):
        fit_saturation(tg450, [LimitObservation(3600, "NDE X", 10.0, 3600)], "velocity", law="cubic")


# ----------------------------------------------------------------------------- the command line


def _cli(capsys, *argv):
    from monitor import cli

    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _strict_json(text):
    def bad(token):
        raise AssertionError(f"non-JSON constant {token}")

    assert text.count("\n") == 1
    return json.loads(text, parse_constant=bad)


def test_cli_limit_before_after_json_and_plot(capsys, tmp_path):
    png = tmp_path / "amp.png"
    code, out, err = _cli(capsys, "model", "limit", "tg450", "--mechanism", "velocity", "--h", "6.64",
                          "--saturation-um-pp", "20", "--speeds", "3200,3600", "--compare", "tg450-modified",
                          "--plot", str(png), "--json")
    assert code == 0, err
    d = _strict_json(out)
    assert d["schema"] == "spiralwatch.model.limit/1"
    assert d["saturation"] == {"law": "rational", "s_sat_um_pp": 20.0}
    assert [r["status"] for r in d["results"]] == ["limit_cycle", "limit_cycle"]
    r3600 = d["results"][1]
    assert r3600["speed_rpm"] == 3600.0 and r3600["stable"] is True and r3600["direction"] == "forward"
    assert set(r3600["probes"]) == set(d["probes"]) and r3600["probes"]["NDE X"]["radius_um_pp"] > 0
    ratios = d["compare"]["ratios"]
    assert ratios[0]["orbit_ratio"] == 0.0  # 3200 rpm: below the modified machine's threshold
    assert 0 < ratios[1]["orbit_ratio"] < 0.3 and "% of the original" in ratios[1]["message"]
    assert png.exists() and png.stat().st_size > 10_000 and d["plot"] == str(png)
    code, out, err = _cli(capsys, "model", "limit", "tg450", "--h", "6.64", "--saturation-um-pp", "20",
                          "--compare", "tg450-modified")
    assert code == 0, err
    assert "s_sat = 20 um pp" in out and "% of the original" in out and "stable" in out


def test_cli_limit_modification_file_and_law_table(capsys, tmp_path):
    mod = tmp_path / "brushes.toml"
    mod.write_text('name = "low-friction brushes"\n[heat]\nratio_factor = 0.54\n')
    table = tmp_path / "law.csv"
    r = np.linspace(0, 12, 1201)
    table.write_text("r,f\n# the rational law, tabulated\n" + "".join(f"{a:.6g},{1 / (1 + a * a):.9g}\n" for a in r))
    code, out, err = _cli(capsys, "model", "limit", "tg450", "--h", "6.64", "--saturation-um-pp", "20",
                          "--law-table", str(table), "--modification", str(mod), "--json")
    assert code == 0, err
    d = _strict_json(out)
    assert d["saturation"]["law"] == "table" and d["compare"]["heat_factor"] == 0.54
    direct = compare_limit_cycles(model.load_machine("tg450"), model.load_machine("tg450"), 3600 * RPM, "velocity",
                                  6.64, SaturationLaw("rational", 20.0), heat_factor_after=0.54)
    assert d["compare"]["ratios"][0]["orbit_ratio"] == pytest.approx(direct.orbit_ratio, rel=1e-3)


@pytest.mark.parametrize("extra, match", [
    (["--saturation-um-pp", "0"], "must be > 0"),
    (["--saturation-um-pp", "20", "--law-table", "{bad}"], "must not increase with amplitude"),
    (["--saturation-um-pp", "20", "--law-table", "{missing}"], "cannot read it"),
    (["--saturation-um-pp", "20", "--heat-factor", "0.5"], "--heat-factor needs --compare"),
    (["--saturation-um-pp", "20", "--compare", "tg450-modified", "--modification", "{bad}"], "not both"),
    (["--saturation-um-pp", "20", "--speeds", "0,3600"], "must be > 0"),
    (["--saturation-um-pp", "20", "--plot", "amp.jpg"], "must end in .png"),
])
def test_cli_limit_user_errors_are_one_line(capsys, tmp_path, extra, match):
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1\n1,0.5\n2,0.6\n")
    extra = [a.format(bad=bad, missing=tmp_path / "nope.csv") for a in extra]
    code, out, err = _cli(capsys, "model", "limit", "tg450", "--h", "5", *extra)
    assert code == 2
    assert match in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(("spiralwatch: error:", "spiralwatch model limit: error:"))


def test_cli_limit_no_cycle_is_an_answer_not_an_error(capsys):
    code, out, err = _cli(capsys, "model", "limit", "tg450", "--h", "0.5", "--saturation-um-pp", "20")
    assert code == 0
    assert "below threshold" in out and "no limit cycle" in err


@pytest.mark.slow
def test_fit_recovers_the_simulated_saturation_from_two_simulated_circles(tg450):
    """Independent data: circles measured on simulator runs at 3200 and 3600 rpm (same p, q)."""
    from monitor.diagnosis.limitfit import LimitObservation, fit_saturation

    obs = []
    for rpm in (3600, 3200):
        truth = _simulated_circle("tg450", rpm, "rational", 1.75, 60.0, 1e-3, 30, h_speed_rpm=3600)
        t = truth["t_s"].to_numpy() - truth["t_s"].iloc[0]
        last = t >= t[-1] - 4 * 3600
        z = (truth["z_re_um[NDE X]"] + 1j * truth["z_im_um[NDE X]"]).to_numpy()[last]
        # circle through the points (|z|^2 = 2 Re(conj(c) z) + const, linear least squares): no whole turn needed
        A = np.column_stack([2 * z.real, 2 * z.imag, np.ones(len(z))])
        a, b, k = np.linalg.lstsq(A, np.abs(z) ** 2, rcond=None)[0]
        c = a + 1j * b
        radius = math.sqrt(k + abs(c) ** 2)
        rate = np.polyfit(t[last], np.unwrap(np.angle(z - c)), 1)[0]
        obs.append(LimitObservation(rpm, "NDE X", 2 * radius, 2 * math.pi / abs(rate),
                                    "forward" if rate > 0 else "backward"))
    fit = fit_saturation(tg450, obs, "velocity")
    assert fit.status == "identified", fit.message
    assert fit.h0 == pytest.approx(1.75, rel=0.02)
    assert fit.s_sat_um_pp == pytest.approx(60.0, rel=0.02)
    assert fit.q_per_s == pytest.approx(1e-3, rel=0.02)
