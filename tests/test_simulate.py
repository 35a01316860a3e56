"""The slow-time hot-spot simulator: consistency with the model and with Eq. 8, scenarios, historian.

Tiers (STYLE.md): (1) the simulated spiral has the model's thermal eigenvalue; (2) a full
time integration of the augmented system (Eckert et al., Eq. 8) agrees with the slow-time
(revolution-averaged) simulation; (4) scenario errors, storage by exception, dropouts,
determinism; (5) the CLI.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import model
from model.response import (
    averaged_thermal_matrix,
    bow_response,
    forward_part,
    rotor_to_stationary,
    unbalance_force,
    unbalance_response,
)
from model.thermal import augmented_matrices, shared_heat_ratio, thermal_modes
from monitor import cli
from monitor.apps.simulate import ScenarioError, _advance_linear, fit_spiral, parse_scenario, phasors, simulate

RPM = math.pi / 30

# A small two-bearing rotor (anisotropic, cross-coupled, damped bearings) with a hot spot
# between the bearings, for the fast-time check of Eq. 8 (accelerated thermal constants).
SMALL = """
[machine]
name = "small_hot"
rated_speed_rpm = 2000
[materials.steel]
E = 211e9
poisson = 0.3
rho = 7850
[mesh]
max_element_length = 0.2
[[shaft]]
z0 = 0.0
length = 1.2
od = 0.05
material = "steel"
[[disk]]
name = "disk"
z = 0.5
od = 0.3
id = 0.05
width = 0.05
material = "steel"
[[bearing]]
name = "A"
z = 0.0
kxx = 2e6
kyy = 3e6
cxx = 3000
cyy = 4000
[[bearing]]
name = "B"
z = 1.0
kxx = 2e6
kyy = 3e6
kxy = 2e5
kyx = -2e5
cxx = 3000
cyy = 4000
[[hotspot]]
name = "RING"
z0 = 0.6
z1 = 0.7
diameter = 0.05
[[probe]]
name = "P X"
z = 0.5
angle_deg = 45
[[probe]]
name = "P Y"
z = 0.5
angle_deg = 135
[[probe]]
name = "R X"
z = 1.2
angle_deg = 0
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    p = tmp_path_factory.mktemp("m") / "small_hot.toml"
    p.write_text(SMALL)
    return model.load_machine(p)


@pytest.fixture(scope="module")
def demo():
    return model.load_machine("demo_sr")


def scenario(extra: str = "", *, machine="demo_sr", duration="3 h", hot=True, storage=False, noise=False):
    """A scenario dict: 3600 rpm, SR1 (displacement, h = 3, q = 1e-3) heated from 0.5 h to 2 h."""
    text = f"""
    [scenario]
    name = "t"
    machine = "{machine}"
    start = "2021-06-15T16:15:00+02:00"
    duration = "{duration}"
    seed = 7
    [sampling]
    interval_s = 10
    [[unbalance]]
    z = 2.5
    me_kg_m = 0.05
    angle_deg = 30
    [[schedule]]
    t = 0
    speed_rpm = 3600
    """
    if hot:
        text += """
    [[hotspot]]
    name = "SR1"
    mechanism = "displacement"
    q = 1e-3
    h = 3.0
    active = false
    [[event]]
    t = "30 min"
    kind = "brushes_in"
    [[event]]
    t = "2 h"
    kind = "brushes_out"
    """
    if storage:
        text += """
    [storage]
    deadband_um_pp = 1.0
    deadband_deg = 1.0
    heartbeat_s = 300
    """
    if noise:
        text += """
    [probes]
    noise_um_pp = 0.5
    noise_deg = 0.5
    """
    import tomllib

    return tomllib.loads(textwrap.dedent(text) + textwrap.dedent(extra))


def run(d, **kw):
    return simulate(parse_scenario(d, source="test.toml"), **kw)


# =========================================================================== response


def test_rotor_axes_and_forward_part_round_trip():
    v = np.array([0.3, -1.2])
    c = rotor_to_stationary(v)
    assert np.allclose(c, [0.3 - 1.2j, -0.3j - 1.2])
    assert np.isclose(forward_part(c), 0.3 - 1.2j)
    # a backward stationary motion has no forward part
    assert abs(forward_part(np.array([1.0, 1.0j]))) < 1e-15


def test_bow_response_v_column_is_i_times_h_column(demo):
    br = bow_response(demo, 3600 * RPM)
    assert np.allclose(br.probe[:, 1::2], 1j * br.probe[:, 0::2])
    # hotspot_rotor is the forward part of hotspot, column by column
    for col in range(br.hotspot.shape[1]):
        for j in range(len(br.hotspots)):
            f = forward_part(br.hotspot[2 * j : 2 * j + 2, col])
            assert np.allclose(br.hotspot_rotor[2 * j : 2 * j + 2, col], [f.real, f.imag])
    # its diagonal is the loop gain g of THEORY.md section 6
    g = model.loop_gains(demo, 3600 * RPM, "displacement")
    assert np.allclose(np.diag(br.forward), [g["SR1"], g["SR2"]], rtol=1e-12)


def test_bow_response_is_the_exact_1x_response_of_a_rotating_bow(small):
    """Time-domain check: a bow fixed in the rotor gives X = H(iW) K_R T c (anisotropic bearings)."""
    W = 170.0
    hs = small.hotspot("RING")
    br = bow_response(small, W)
    v = np.array([1e-5, 0.4e-5])
    M, D, K = (a.toarray() for a in small.matrices(W))
    C = D + W * small.G.toarray()
    n = small.n
    c = rotor_to_stationary(v)
    f_c = small.K_R @ hs.T @ c  # complex amplitude of the thermal load
    X = np.linalg.solve(-(W**2) * M + 1j * W * C + K, f_c)
    z = np.array([p.c for p in small.probes]) @ X
    assert np.allclose(z, br.probe @ v, rtol=1e-10, atol=1e-18)
    assert n == small.M.shape[0]


def test_unbalance_angle_turns_the_response(demo):
    W = 3000 * RPM
    a = unbalance_response(demo, W, [(2.5, 0.01, 0.0)]).probe
    b = unbalance_response(demo, W, [(2.5, 0.01, 90.0)]).probe
    assert np.allclose(b, 1j * a)
    nd = int(np.argmin(np.abs(np.asarray(demo.nodes_z) - 2.5)))
    node = unbalance_response(demo, W, [(nd, 0.01, 0.0)]).probe
    assert np.allclose(node, a)  # a float is z (nearest node), an int a node index
    with pytest.raises(model.ModelError, match="unbalance #1"):
        unbalance_response(demo, W, [(99.0, 0.01, 0.0)])


# =========================================================================== (a) eigenvalue


@pytest.mark.parametrize("mech, h", [("displacement", 3.0), ("velocity", 12.0)])
def test_spiral_period_and_growth_match_thermal_eigenvalue(demo, mech, h):
    """Noiseless simulated phasors fitted with z = c + b exp((alpha + i omega) t): the model's eigenvalue."""
    d = scenario()
    d["hotspot"][0]["mechanism"] = mech
    d["hotspot"][0]["h"] = h
    d["hotspot"][0]["q"] = 5e-4
    sim = run(d)
    W = 3600 * RPM
    hs = d["hotspot"][0]
    tm = thermal_modes(demo, W, shared_heat_ratio(demo, W, mech, h, 5e-4, ["SR1"]))
    lam = tm.eigenvalues[0] - 1j * W
    tr = sim.recording.truth
    t0 = sim.recording.metadata.start_time
    sel = (tr["t_s"] > t0 + 1800 + 1) & (tr["t_s"] < t0 + 7200)
    for probe in ("NDE X", "END Y"):
        z = tr[f"z_re_um[{probe}]"][sel].to_numpy() + 1j * tr[f"z_im_um[{probe}]"][sel].to_numpy()
        fit = fit_spiral(tr["t_s"][sel].to_numpy(), z)
        assert abs(fit.omega_rad_s - lam.imag) < 0.01 * abs(lam.imag), (fit, lam)
        assert abs(fit.alpha_per_s - lam.real) < 0.01 * abs(lam), (fit, lam)
        assert fit.direction == tm.direction[0]
    # the truth table carries the same eigenvalue during the heated segment
    seg = [s for s in sim.segments if s["active"] == ["SR1"]][0]
    assert np.isclose(seg["alpha_per_s"], lam.real) and np.isclose(seg["omega_rad_s"], lam.imag)
    assert abs(seg["sim_omega_rad_s"] - lam.imag) < 1e-3 * abs(lam)
    assert hs["name"] == "SR1"


def test_averaged_matrix_eigenvalues_match_reduced_problem_two_hotspots(demo):
    W = 3600 * RPM
    q = 1e-3
    for mech in ("displacement", "velocity", "acceleration"):
        inp = shared_heat_ratio(demo, W, mech, 6.64, q)
        ex = np.sort_complex(thermal_modes(demo, W, inp).eigenvalues - 1j * W)
        av = np.sort_complex(np.linalg.eigvals(averaged_thermal_matrix(bow_response(demo, W), [i.p for i in inp], q, mech)))
        assert np.all(np.abs(av - ex) < 1e-3 * np.abs(ex))  # O(q/W) ~ 3e-6 relative here


# =========================================================================== (b) Eq. 8 in fast time


def _fast_time(system, W, inputs, unb, duration, per_rev=32):
    """Eq. 8 with unbalance forcing, integrated exactly over fixed steps (matrix exponential).

    z = (x, x', x_T), E z' = F z + f(t), f = Re(f_c e^{iWt}): z = Re(Z e^{iWt}) + d(t) with the
    harmonic particular solution Z and d advanced by expm(E^-1 F dt). Starts from the
    unbalance response with no bow. Returns revolution-mid times and the 1x probe phasors
    demodulated per revolution: z_k = (2/T) int y e^{-iWt} dt.
    """
    F, E = augmented_matrices(system, W, inputs)
    n, N = system.n, F.shape[0]
    rhs = np.zeros(N, complex)
    rhs[n : 2 * n] = unbalance_force(system, W, unb)
    Phi = np.linalg.solve(E, F)
    Z = np.linalg.solve(1j * W * np.eye(N) - Phi, np.linalg.solve(E, rhs))
    X0 = unbalance_response(system, W, unb).x
    z0 = np.zeros(N)
    z0[:n], z0[n : 2 * n] = X0.real, (1j * W * X0).real
    d = z0 - Z.real
    T = 2 * np.pi / W
    dt = T / per_rev
    P = sla.expm(Phi * dt)
    nrev = int(duration / T)
    t = np.arange(nrev * per_rev) * dt
    Dn = np.empty((len(t), n))
    for k in range(len(t)):
        Dn[k] = d[:n]
        d = P @ d
    C = np.array([p.c for p in system.probes])
    y = ((Z[None, :n] * np.exp(1j * W * t)[:, None]).real + Dn) @ C.T
    zk = (2.0 / per_rev) * (y * np.exp(-1j * W * t)[:, None]).reshape(nrev, per_rev, -1).sum(axis=1)
    return (np.arange(nrev) + 0.5) * T - dt / 2, zk


@pytest.mark.parametrize("mech, W, h", [("velocity", 100.0, 1.5), ("displacement", 150.0, 1.0)])
def test_eq8_time_integration_agrees_with_slow_time(small, mech, W, h):
    q = 0.5  # accelerated: thermal time constant 2 s, the spiral turns in seconds
    inputs = shared_heat_ratio(small, W, mech, h, q)
    unb = [(0.5, 1e-4, 0.0)]
    t, zf = _fast_time(small, W, inputs, unb, duration=8.0)
    # the slow-time simulator's model: averaged bow equation, exact between events
    br, ur = bow_response(small, W), unbalance_response(small, W, unb)
    k = model.MECHANISMS[mech]
    A = averaged_thermal_matrix(br, [inputs[0].p], q, mech)
    b = inputs[0].p * W * (1j * W) ** k * np.asarray(ur.forward) * 1e6
    w = _advance_linear(A, b, np.zeros(1, complex), 0.0, t)
    zs = ur.probe[None, :] * 1e6 + w @ br.probe_complex.T
    zf = zf * 1e6
    excursion = np.abs(zs - zs[0]).max(axis=0)
    err = np.abs(zf - zs).max(axis=0) / excursion
    assert np.all(err < 0.03), err
    # the fast-time spiral has the exact (reduced-problem) thermal eigenvalue
    lam = thermal_modes(small, W, inputs).eigenvalues[0] - 1j * W
    fit = fit_spiral(t, zf[:, 0], omega0=lam.imag, alpha0=lam.real)
    assert abs(fit.alpha_per_s + 1j * fit.omega_rad_s - lam) < 0.005 * abs(lam)


# =========================================================================== physics of the scenarios


def test_brushes_out_vector_returns_straight_to_the_start(demo):
    sim = run(scenario())
    tr = sim.recording.truth
    t0 = sim.recording.metadata.start_time
    z = tr["z_re_um[NDE X]"].to_numpy() + 1j * tr["z_im_um[NDE X]"].to_numpy()
    t = tr["t_s"].to_numpy() - t0
    start = z[0]
    assert np.allclose(z[t < 1800], start)  # no heat: the unbalance response, stable
    after = (t > 7200) & (t < 10800)
    e = z[after] - start
    e_dir = e / np.abs(e)
    assert np.allclose(e_dir, e_dir[0], atol=1e-9)  # a straight line back ...
    assert np.all(np.diff(np.abs(e)) < 0)  # ... toward the start
    assert np.isclose(np.abs(e[-1]) / np.abs(e[0]), math.exp(-1e-3 * (t[after][-1] - t[after][0])), rtol=1e-6)


def test_saturation_gives_a_limit_circle(demo):
    d = scenario(duration="10 h")
    d["hotspot"][0]["saturation_um_pp"] = 20.0
    d["event"] = [{"t": 0, "kind": "brushes_in"}]
    sim = run(d)
    tr = sim.recording.truth
    bow = np.abs(tr["bow_h_um[SR1]"].to_numpy() + 1j * tr["bow_v_um[SR1]"].to_numpy())
    late = bow[len(bow) * 3 // 4 :]
    assert late.max() - late.min() < 0.02 * late.mean()  # settled on a circle
    assert late.mean() > 1.0


def test_load_change_moves_the_vector_along_a_line_with_lag(demo):
    extra = """
    [load]
    initial = 300
    tau_s = 1200
    [[event]]
    t = "1 h"
    kind = "load"
    value = 400
    [probe."NDE X"]
    load_sensitivity = [0.2, 60]
    """
    sim = run(scenario(extra, hot=False))
    tr = sim.recording.truth
    t = tr["t_s"].to_numpy() - sim.recording.metadata.start_time
    z = tr["z_re_um[NDE X]"].to_numpy() + 1j * tr["z_im_um[NDE X]"].to_numpy()
    dz = z - z[0]
    k = 0.1 * np.exp(-1j * np.deg2rad(60))  # 0.2 um pp per MW at 60 deg lag, as a phasor
    expect = k * 100 * np.where(t >= 3600, 1 - np.exp(-(t - 3600) / 1200), 0)
    assert np.allclose(dz, expect, atol=1e-9)
    assert [e.kind for e in sim.recording.events] == ["speed", "load"]


# =========================================================================== historian


def test_storage_by_exception_keeps_changes_and_heartbeats(demo):
    d = scenario(storage=True, noise=True)
    sim = run(d)
    s = sim.recording.samples
    x = s[s["probe"] == "NDE X"]
    t = x["t_s"].to_numpy()
    assert len(x) < 0.8 * (3 * 360 + 1)
    assert np.max(np.diff(t)) <= 300 + 10 + 1e-6  # heartbeat
    a = x["amplitude_um_pp"].to_numpy()
    p = x["phase_lag_deg"].to_numpy()
    # every stored sample differs from the previous stored one by > a deadband, or is a heartbeat
    dp = np.abs((np.diff(p) + 180) % 360 - 180)
    ok = (np.abs(np.diff(a)) > 1.0) | (dp > 1.0) | (np.diff(t) >= 300 - 1e-6)
    assert ok.all()
    # without storage every scan is kept
    full = run(scenario(noise=True)).recording.samples
    assert (full["probe"] == "NDE X").sum() == 3 * 360 + 1


def test_dropouts_outages_and_bad_quality(demo):
    extra = """
    [probes]
    names = ["NDE X", "NDE Y"]
    dropout_fraction = 0.1
    [probe."NDE Y"]
    bad_fraction = 0.05
    [[outage]]
    probes = ["NDE Y"]
    start = "17:00"
    end = "17:30"
    """
    sim = run(scenario(extra))
    s = sim.recording.samples
    assert set(s["probe"]) == {"NDE X", "NDE Y"}
    nx = (s["probe"] == "NDE X").sum()
    assert 0.85 * 1081 < nx < 0.95 * 1081
    y = s[s["probe"] == "NDE Y"]
    t0 = sim.recording.metadata.start_time
    ty = y["t_s"].to_numpy() - t0
    assert not np.any((ty >= 2700) & (ty < 4500))  # 17:00-17:30 is 45-75 min after 16:15
    assert 0.01 < (y["quality"] == "bad").mean() < 0.1
    assert set(s["quality"]) <= {"good", "bad"}


def test_noise_statistics_runout_and_jitter(demo):
    extra = """
    [probes]
    noise_um_pp = 0.5
    noise_deg = 0.5
    [probe."NDE X"]
    runout = [4.0, 200.0]
    """
    d = scenario(extra, hot=False)
    d["sampling"]["jitter_s"] = 2.0
    clean = run(scenario(hot=False)).recording
    sim = run(d)
    s = sim.recording.samples
    x = s[s["probe"] == "NDE X"]
    c = clean.samples[clean.samples["probe"] == "NDE X"]
    dt_ = np.diff(x["t_s"].to_numpy())
    assert dt_.min() > 10 - 4 - 1e-9 and dt_.max() < 10 + 4 + 1e-9 and dt_.std() > 0.5
    zc = 0.5 * c["amplitude_um_pp"].to_numpy()[0] * np.exp(-1j * np.deg2rad(c["phase_lag_deg"].to_numpy()[0]))
    zr = zc + 2.0 * np.exp(-1j * np.deg2rad(200.0))
    tz, z = phasors(s, "NDE X")
    amp = 2 * np.abs(z)
    assert abs(amp.mean() - 2 * abs(zr)) < 0.1
    assert 0.4 < amp.std() < 0.6
    lag = np.rad2deg(-np.angle(z * np.exp(1j * np.angle(zr))))
    assert 0.4 < lag.std() < 0.6


def test_same_seed_same_recording_other_seed_differs(demo):
    d = scenario(noise=True, storage=True)
    a = run(d).recording
    b = run(d).recording
    assert a.samples.equals(b.samples) and a.truth.equals(b.truth)
    d["scenario"]["seed"] = 8
    c = run(d).recording
    assert not a.samples.equals(c.samples)
    assert np.allclose(a.truth["z_re_um[NDE X]"], c.truth["z_re_um[NDE X]"])  # physics unchanged


def test_ramp_schedule_and_speed_events(demo):
    extra = """
    [[schedule]]
    t = "1 h"
    speed_rpm = 3200
    ramp_s = 600
    """
    sim = run(scenario(extra, hot=False))
    tr = sim.recording.truth
    t = tr["t_s"].to_numpy() - sim.recording.metadata.start_time
    sp = tr["speed_rpm"].to_numpy()
    assert np.allclose(sp[t <= 3600], 3600) and np.allclose(sp[t >= 4200], 3200)
    mid = np.argmin(np.abs(t - 3900))
    assert abs(sp[mid] - 3400) < 1e-6
    ev = [e for e in sim.recording.events if e.kind == "speed"]
    assert [e.value for e in ev] == [3600, 3200]
    s = sim.recording.samples
    assert np.allclose(s[s["t_s"] - sim.recording.metadata.start_time > 4300]["speed_rpm"], 3200)


def test_unbalance_target_sets_the_initial_vector(demo):
    extra = """
    [unbalance_target]
    probe = "NDE X"
    amplitude_um_pp = 30
    phase_lag_deg = 120
    """
    sim = run(scenario(extra, hot=False))
    tr = sim.recording.truth
    z = tr["z_re_um[NDE X]"][0] + 1j * tr["z_im_um[NDE X]"][0]
    assert np.isclose(2 * abs(z), 30) and np.isclose(np.rad2deg(-np.angle(z)) % 360, 120)


def test_unbalance_target_by_hotspot_orbit_and_h_eff_truth(demo):
    d = scenario("""
    [unbalance_target]
    hotspot = "SR1"
    orbit_um_pp = 20
    """)
    d["hotspot"][0]["saturation_um_pp"] = 40.0
    sim = run(d)
    tr = sim.recording.truth
    t = tr["t_s"].to_numpy() - sim.recording.metadata.start_time
    orbit = tr["orbit_um_pp[SR1]"].to_numpy()
    assert np.isclose(orbit[0], 20.0)  # no bow yet: the unbalance orbit
    h_eff = tr["h_eff[SR1]"].to_numpy()
    assert np.all(h_eff[t < 1800] == 0)  # brushes out
    on = (t >= 1800) & (t < 7200)
    assert np.allclose(h_eff[on], 3.0 / (1 + (orbit[on] / 40.0) ** 2))


def test_q_period_s_chooses_q_for_the_period(demo):
    from monitor.apps.simulate import resolve_q

    d = scenario()
    hs = d["hotspot"][0]
    del hs["q"]
    hs["q_period_s"] = 5400.0
    sc = resolve_q(parse_scenario(d, source="t.toml"), demo)
    h = sc.hotspots[0]
    W = 3600 * RPM
    tm = thermal_modes(demo, W, shared_heat_ratio(demo, W, "displacement", 3.0, h.q, ["SR1"]))
    assert np.isclose(tm.period_s[0], 5400.0, rtol=1e-8)
    assert np.isclose(h.p, 3.0 * h.q / W)
    sim = run(d)
    assert np.isclose([s_ for s_ in sim.segments if s_["active"]][0]["period_s"], 5400.0, rtol=1e-8)


# =========================================================================== scenario errors


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d["scenario"].pop("machine"), "missing required key 'machine'"),
        (lambda d: d["scenario"].update(duration="3 weeks"), "duration='3 weeks'"),
        (lambda d: d["scenario"].update(start="yesterday"), "start='yesterday'"),
        (lambda d: d["sampling"].update(intervall_s=5), "unknown key 'intervall_s' (did you mean 'interval_s'?)"),
        (lambda d: d["sampling"].update(jitter_s=6), "jitter_s=6"),
        (lambda d: d["hotspot"][0].update(mechanism="friction"), "mechanism='friction'"),
        (lambda d: d["hotspot"][0].update(q=-1.0), "q=-1 1/s must be > 0"),
        (lambda d: d["hotspot"][0].update(p=1e-6), "exactly one of 'h'"),
        (lambda d: d["hotspot"][0].update(q_period_s=3600), "exactly one of 'q'"),
        (lambda d: d["event"][0].update(kind="brush_in"), "did you mean 'brushes_in'"),
        (lambda d: d["event"][0].update(hotspots=["SR9"]), "'SR9' is not a simulated [[hotspot]]"),
        (lambda d: d["event"][0].update(t="09:00"), "before the scenario start"),
        (lambda d: d["schedule"][0].update(t=10), "first schedule entry must be at t = 0"),
        (lambda d: d.update(probez={}), "unknown table or key 'probez'"),
        (lambda d: d["unbalance"][0].pop("me_kg_m"), "me_kg_m"),
        (lambda d: d.update(event=[{"t": 10, "kind": "speed", "value": 1}]), "go in [[schedule]]"),
        (lambda d: d.update(unbalance_target={"probe": "NDE X", "hotspot": "SR1"}), "exactly one of 'probe'"),
        (lambda d: d["schedule"].append({"t": 60, "speed_rpm": 3000, "ramp_s": 1e6}), "after the scenario ends"),
    ],
)
def test_scenario_errors_name_the_key(edit, needle):
    d = scenario()
    edit(d)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(d, source="x.toml")
    assert needle in str(err.value)
    assert "x.toml" in str(err.value)


def test_unknown_probe_or_hotspot_of_machine_is_named():
    d = scenario('[probe."NDE Z"]\nnoise_deg = 1\n')
    with pytest.raises(ScenarioError, match="'NDE Z' is not a probe of machine 'demo_sr'"):
        run(d)
    d = scenario()
    d["hotspot"][0]["name"] = "SR3"
    d["event"] = []
    with pytest.raises(model.ModelError, match="SR3"):
        run(d)


# =========================================================================== CLI


def _write(tmp_path, d):
    """Write a scenario dict (tables and arrays of tables of scalars) back as TOML."""
    lines = []

    def val(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    for k, v in d.items():
        if isinstance(v, list):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {val(vv)}" for kk, vv in item.items()]
        else:
            lines.append(f"[{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    p = tmp_path / "s.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_cli_simulate_json_and_read_back(tmp_path, capsys):
    read_mcap = pytest.importorskip("monitor.io.mcapfile").read_mcap
    p = _write(tmp_path, scenario(noise=True, storage=True))
    out = tmp_path / "o.mcap"
    code = cli.main(["simulate", str(p), "-o", str(out), "--json"])
    o, e = capsys.readouterr()
    assert code == 0, e
    doc = json.loads(o)
    assert doc["schema"] == "spiralwatch.simulate/1"
    assert doc["output_bytes"] == out.stat().st_size
    assert [s["active"] for s in doc["segments"]] == [[], ["SR1"], []]
    rec = read_mcap(out)
    assert len(rec.samples) == doc["samples"]
    assert rec.metadata.machine == "demo_sr"
    assert "NDE X" in rec.metadata.probe_names()
    assert rec.truth is not None and "z_re_um[NDE X]" in rec.truth.columns
    assert [e.kind for e in rec.events] == ["speed", "brushes_in", "brushes_out"]


def test_cli_simulate_errors(tmp_path, capsys):
    p = _write(tmp_path, scenario())
    code = cli.main(["simulate", str(p), "-o", str(tmp_path / "nodir" / "o.mcap")])
    _, e = capsys.readouterr()
    assert code == 2 and "does not exist" in e
    d = scenario()
    d["hotspot"][0]["mechanism"] = "friction"
    p = _write(tmp_path, d)
    code = cli.main(["simulate", str(p), "-o", str(tmp_path / "o.mcap")])
    _, e = capsys.readouterr()
    assert code == 2 and "mechanism='friction'" in e and "[[hotspot]] #1 'SR1'" in e


# =========================================================================== shipped recordings

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


@pytest.mark.parametrize("name", sorted(p.stem for p in RECORDINGS.glob("*.toml")))
def test_shipped_scenarios_parse_and_recordings_read_back(name):
    from monitor.apps.simulate import load_scenario

    sc = load_scenario(RECORDINGS / f"{name}.toml")
    assert sc.name == name
    mcap = RECORDINGS / f"{name}.mcap"
    assert mcap.exists(), f"regenerate with: python recordings/make_recordings.py {name}"
    assert mcap.stat().st_size < 5_000_000
    read_mcap = pytest.importorskip("monitor.io.mcapfile").read_mcap
    rec = read_mcap(mcap)
    assert rec.report.n_rejected == 0 and not rec.report.truncated
    assert rec.metadata.extra["scenario"] == name and rec.truth is not None
