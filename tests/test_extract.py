"""Extraction of 1x vectors from raw waveforms: closed forms, the simulator's truth, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from monitor.apps.rawsim import RawSpec, synthesize
from monitor.apps.simulate import parse_scenario, simulate
from monitor.extract import (FLAGS, ExtractError, ProbeSignal, compensate, detect_edges, extract, parse_slow_roll,
                             revolutions, slow_roll_vectors)
from monitor.extract.order import harmonics

FS = 25600.0


def _notch(theta, rise=0.05, width=0.3):
    """Keyphasor notch whose leading edge (linear, ``rise`` rad) is at theta = 2 pi k."""
    psi = (theta + np.pi) % (2 * np.pi) - np.pi
    return -8.0 - 2.0 * np.clip(0.5 + psi / rise, 0, 1) * np.clip(0.5 + (width - psi) / rise, 0, 1)


def _steady(f_hz=50.0, seconds=2.0, z=20 * np.exp(-1j * np.deg2rad(30)), z2=3 * np.exp(-1j * np.deg2rad(100)), dc=-8.0,
            theta0=0.7):
    t = np.arange(int(seconds * FS)) / FS
    th = 2 * np.pi * f_hz * t + theta0
    x = dc + (z * np.exp(1j * th)).real + (z2 * np.exp(2j * th)).real
    return th, x


# ---------------------------------------------------------------- closed forms


def test_closed_form_steady_speed_1x_2x_gap():
    th, x = _steady()
    ex = extract([ProbeSignal(name="X", data=x, unit="um")], _notch(th), FS)
    p = ex.probe("X")
    assert ex.n == 99 and np.all(p.flags == 0)
    # linear interpolation between samples attenuates by w (1 - w) d^2 / 2 <= d^2 / 8, d = 2 pi / M
    np.testing.assert_allclose(p.amplitude_um_pp, 40.0, rtol=(2 * np.pi / 512) ** 2 / 8)
    np.testing.assert_allclose(p.phase_lag_deg, 30.0, atol=1e-4)
    np.testing.assert_allclose(p.amplitude_2x_um_pp, 6.0, rtol=(4 * np.pi / 512) ** 2 / 8)
    np.testing.assert_allclose(p.phase_2x_lag_deg, 100.0, atol=1e-3)
    np.testing.assert_allclose(p.gap, -8.0, atol=1e-9)
    np.testing.assert_allclose(ex.speed_rpm, 3000.0, rtol=1e-9)
    # the keyphasor events are at theta = 2 pi k: t_k = (2 pi k - theta0) / W
    np.testing.assert_allclose(np.diff(ex.t_start_s), 1 / 50.0, rtol=1e-9)


def test_phase_is_a_lag_to_the_positive_peak():
    """A positive peak 90 degrees of rotation after the keyphasor event reads 90 deg lag."""
    f = 40.0
    t = np.arange(int(FS)) / FS
    th = 2 * np.pi * f * t
    x = np.cos(th - np.pi / 2)  # peak at theta = 90 deg
    ex = extract([ProbeSignal(name="X", data=x)], _notch(th), FS, per_revs=5)
    np.testing.assert_allclose(ex.probe("X").phase_lag_deg, 90.0, atol=1e-3)


def test_run_up_is_order_tracked():
    """Quadratic shaft angle (constant acceleration, 5 -> 25 Hz in 4 s): the cubic spline of
    the events follows it; a linear angle between events would err by about 1 deg at 5 Hz."""
    t = np.arange(int(4 * FS)) / FS
    th = 2 * np.pi * (5.0 * t + 0.5 * 5.0 * t ** 2)
    z = 10 * np.exp(-1j * np.deg2rad(200))
    x = (z * np.exp(1j * th)).real
    ex = extract([ProbeSignal(name="X", data=x)], _notch(th), FS)
    p = ex.probe("X")
    np.testing.assert_allclose(p.amplitude_um_pp, 20.0, rtol=2e-4)
    err = np.abs(p.phase_lag_deg - 200.0)
    assert np.max(err) < 0.15 and np.median(err) < 0.01  # the spline's ends err most
    f_mid = 5.0 + 5.0 * ex.t_s
    np.testing.assert_allclose(ex.speed_rpm, 60 * f_mid, rtol=1e-4)


def test_per_revs_averages_blocks_and_keeps_the_vector():
    th, x = _steady(seconds=3.0)
    e1 = extract([ProbeSignal(name="X", data=x)], _notch(th), FS, per_revs=1)
    e10 = extract([ProbeSignal(name="X", data=x)], _notch(th), FS, per_revs=10)
    assert e10.n == e1.n // 10 and e10.diagnostics["revolutions_left_over"] == e1.n % 10
    np.testing.assert_allclose(e10.probe("X").z1_um, e1.probe("X").z1_um[: 10 * e10.n].reshape(-1, 10).mean(axis=1))
    np.testing.assert_allclose(e10.t_s, 0.5 * (e10.t_start_s + e10.t_end_s))


def test_fixed_points_per_rev_agrees_with_auto():
    th, x = _steady()
    a = extract([ProbeSignal(name="X", data=x)], _notch(th), FS).probe("X")
    b = extract([ProbeSignal(name="X", data=x)], _notch(th), FS, points_per_rev=2048).probe("X")
    np.testing.assert_allclose(a.z1_um, b.z1_um, rtol=1e-5)


def test_harmonics_dense_reference():
    """The vectorised order tracker against a plain per-revolution loop (np.interp + np.fft)."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2, 3000))
    start = np.array([10.3, 410.9, 800.2, 1210.7, 1600.1])
    end = np.append(start[1:], 2001.4)
    valid = np.array([True, True, False, True, True])
    N = np.full(5, 512)
    H = harmonics(x, start, end, valid, N)
    assert np.all(np.isnan(H[:, 2]))
    for a, b in ((0, 2), (3, 5)):  # runs of two revolutions: straight lines between events
        for k in range(a, b):
            pos = start[k] + (end[k] - start[k]) * np.arange(512) / 512
            for p in range(2):
                xs = np.interp(pos, np.arange(3000), x[p])
                ref = np.fft.fft(xs)[:3] / 512
                np.testing.assert_allclose(H[p, k], ref, atol=1e-12)


# ---------------------------------------------------------------- keyphasor


def test_keyphasor_noise_glitch_and_missed_pulse():
    rng = np.random.default_rng(3)
    th, x = _steady(seconds=2.0)
    kp = _notch(th) + 0.05 * rng.standard_normal(th.size)  # noise: 2.5 % of the pulse
    edges = detect_edges(kp)
    assert edges.polarity == "falling" and edges.index.size == 100
    # a glitch (two samples) half-way through revolution 20 and a missed pulse at 60
    i20 = int(edges.index[20] + 256)
    kp[i20: i20 + 3] = -10.0
    i60 = int(edges.index[60])
    kp[i60 - 5: i60 + 200] = -8.0
    e2 = detect_edges(kp)
    r = revolutions(e2, FS)
    assert r.extra_edges == 1
    assert int((~r.valid).sum()) == 1
    ex = extract([ProbeSignal(name="X", data=x)], kp, FS)
    assert ex.n == 100 - 1 - 2  # 99 revolutions, minus the two merged by the missed pulse
    np.testing.assert_allclose(ex.probe("X").amplitude_um_pp, 40.0, rtol=1e-3)
    assert ex.diagnostics["revolutions_invalid"] == 1


def test_rising_pulses_and_explicit_polarity():
    th, x = _steady()
    kp = -16.0 - _notch(th)  # a projection: short positive pulses
    assert detect_edges(kp).polarity == "rising"
    a = extract([ProbeSignal(name="X", data=x)], kp, FS).probe("X")
    np.testing.assert_allclose(a.phase_lag_deg, 30.0, atol=1e-3)


# ---------------------------------------------------------------- against the simulator


@pytest.fixture(scope="module")
def run_up():
    sc = parse_scenario({
        "scenario": {"name": "raw_run_up", "machine": "demo_sr", "start": "2026-03-01T10:00:00Z", "duration": 100},
        "sampling": {"interval_s": 1, "truth_interval_s": 0.25, "min_speed_rpm": 10, "ramp_step_rpm": 10},
        "unbalance": [{"z": 0.5, "me_kg_m": 0.5, "angle_deg": 0}],
        "schedule": [{"t": 0, "speed_rpm": 300}, {"t": 20, "speed_rpm": 3600, "ramp_s": 60}],
        "probes": {"names": ["DE X", "DE Y", "NDE X"], "runout": [3.0, 40.0]},
    }, source="raw_run_up.toml")
    return simulate(sc).recording


def _extract_sim(rs, per_revs):
    raw = rs.raw
    probes = [ProbeSignal(name=c.name, data=c.data, um_per_unit=c.um_per_unit, unit=c.unit) for c in raw.channels[1:]]
    return extract(probes, raw.channels[0].data, raw.sample_rate_hz, t0_s=raw.start_time_s, per_revs=per_revs)


@pytest.mark.parametrize("t0,what", [(2.0, "steady 300 rpm"), (40.0, "ramp near 1400 rpm"), (85.0, "steady 3600 rpm"),
                                     (77.0, "end of the ramp")])
def test_truth_within_1_percent_and_1_degree_at_20_db(run_up, t0, what):
    rs = synthesize(run_up, RawSpec(t_start_s=t0, duration_s=3.0, snr_db=20.0, jitter_s=2e-6, scratch_um=2.0, seed=7))
    ex = _extract_sim(rs, per_revs=4)
    assert ex.n >= 3, what
    for p in ex.probes:
        zt = rs.z_at(p.probe, ex.t_s)
        assert np.all(p.flags == 0)
        np.testing.assert_array_less(np.abs(np.abs(p.z1_um) / np.abs(zt) - 1), 0.01, err_msg=f"{what} {p.probe}")
        np.testing.assert_array_less(np.abs(np.rad2deg(np.angle(p.z1_um / zt))), 1.0, err_msg=f"{what} {p.probe}")
        np.testing.assert_allclose(np.abs(p.z2_um.mean()), np.abs(rs.z2[p.probe]), rtol=0.05)
        np.testing.assert_allclose(p.gap, -8.0, atol=0.01)
    np.testing.assert_allclose(ex.speed_rpm, rs.speed_at(ex.t_s), rtol=1e-3)


@pytest.mark.parametrize("t0,rtol", [(85.0, 2e-5), (40.0, 1e-3)])
def test_noise_free_truth_is_exact(run_up, t0, rtol):
    """Without noise the vectors are the truth: to the interpolation attenuation at steady
    speed; on the ramp to 1e-3, the truth being piecewise linear in time (rows every 0.25 s,
    z moving 0.3 % per turn near the resonance) so a turn's mean differs from its middle value."""
    rs = synthesize(run_up, RawSpec(t_start_s=t0, duration_s=1.0, snr_db=None, kp_noise_v=0.0, seed=1))
    ex = _extract_sim(rs, per_revs=1)
    for p in ex.probes:
        zt = rs.z_at(p.probe, ex.t_s)
        np.testing.assert_allclose(p.z1_um, zt, rtol=rtol)


def test_per_revolution_noise_matches_the_noise_floor(run_up):
    """At 20 dB SNR (noise variance s^2 = A0^2 / 200 for a 1x of A0 0-peak) one revolution of M
    samples gives var(z) = 4 s^2 / M, a relative scatter |dz| / |z| of 1/sqrt(50 M) (0.68 % at
    3600 rpm): the noise of every raw sample is averaged, none is skipped by the resampling."""
    rs = synthesize(run_up, RawSpec(t_start_s=85.0, duration_s=4.0, snr_db=20.0, seed=3))
    ex = _extract_sim(rs, per_revs=1)
    M = FS * 60 / 3600
    for p in ex.probes:
        err = np.abs(p.z1_um - rs.z_at(p.probe, ex.t_s)) / np.abs(rs.z_at(p.probe, ex.t_s))
        rms = np.sqrt(np.mean(err ** 2))
        assert 0.8 / np.sqrt(50 * M) < rms < 1.2 / np.sqrt(50 * M)


def test_slow_roll_removes_the_runout(run_up):
    """Slow roll measured at 300 rpm, subtracted at 3600 rpm: what is left is the truth minus
    the slow-roll truth (runout, scratch and the small response at 300 rpm)."""
    slow_rs = synthesize(run_up, RawSpec(t_start_s=2.0, duration_s=4.0, scratch_um=2.0, seed=2))
    slow = _extract_sim(slow_rs, 1)
    fast_rs = synthesize(run_up, RawSpec(t_start_s=85.0, duration_s=2.0, scratch_um=2.0, seed=4))
    fast = _extract_sim(fast_rs, 8)
    names = np.concatenate([[p.probe] * slow.n for p in slow.probes])
    amp = np.concatenate([p.amplitude_um_pp for p in slow.probes])
    ph = np.concatenate([p.phase_lag_deg for p in slow.probes])
    sr = slow_roll_vectors(names, amp, ph, np.tile(slow.speed_rpm, len(slow.probes)))
    assert set(sr) == {p.probe for p in slow.probes}
    for p in fast.probes:
        a, f = compensate(np.full(fast.n, p.probe, object), p.amplitude_um_pp, p.phase_lag_deg, sr)
        z_c = 0.5 * a * np.exp(-1j * np.deg2rad(f))
        z_sr_true = slow_rs.z_at(p.probe, slow.t_s).mean()
        expect = fast_rs.z_at(p.probe, fast.t_s) - z_sr_true
        np.testing.assert_allclose(z_c, expect, atol=0.02 * np.abs(expect).max())


def test_parse_slow_roll():
    sr = parse_slow_roll("NDE X=12.5@45, NDE Y=3@370")
    assert sr["NDE Y"].phase_lag_deg == 10.0 and sr["NDE X"].amplitude_um_pp == 12.5
    with pytest.raises(ExtractError, match="NAME=AMPLITUDE@PHASE"):
        parse_slow_roll("NDE X=12")


# ---------------------------------------------------------------- bad input


def test_no_keyphasor_edges_is_one_clear_error():
    th, x = _steady()
    with pytest.raises(ExtractError, match="no keyphasor edges in channel 'KP'.*flat"):
        extract([ProbeSignal(name="X", data=x)], np.zeros_like(x), FS, keyphasor_name="KP")


def test_mismatched_lengths():
    th, x = _steady()
    with pytest.raises(ExtractError, match=r"channel 'X' has 51199 samples, keyphasor 'keyphasor' has 51200"):
        extract([ProbeSignal(name="X", data=x[:-1])], _notch(th), FS)


def test_flat_and_clipped_channels_are_flagged_not_hidden():
    th, x = _steady()
    clipped = np.minimum(x, x.max() - 5.0)  # flat tops
    ex = extract([ProbeSignal(name="zero", data=np.zeros_like(x)), ProbeSignal(name="clip", data=clipped),
                  ProbeSignal(name="ok", data=x), ProbeSignal(name="fs", data=x, full_scale=(-30.0, 10.0))],
                 _notch(th), FS)
    assert np.all(ex.probe("zero").flags & FLAGS["no_signal"])
    assert np.all(ex.probe("clip").flags == FLAGS["clipped"])
    assert np.all(ex.probe("ok").flags == 0)
    assert np.all(ex.probe("fs").flags == FLAGS["clipped"])  # the signal reaches +12 > 10
    assert set(ex.probe("clip").quality) == {"bad"} and set(ex.probe("ok").quality) == {"good"}


def test_sample_rate_too_low_and_speed_range_flags():
    fs = 1000.0
    t = np.arange(int(2 * fs)) / fs
    th = 2 * np.pi * 50 * t  # 20 samples per turn
    x = np.cos(th)
    ex = extract([ProbeSignal(name="X", data=x)], _notch(th, rise=0.7, width=1.5), fs, speed_range_rpm=(100, 2000))
    assert np.all(ex.probe("X").flags == FLAGS["sample_rate_low"] | FLAGS["speed_out_of_range"])


def test_bad_settings():
    th, x = _steady()
    for kw, msg in (({"per_revs": 0}, "per_revs"), ({"points_per_rev": 4}, "points_per_rev")):
        with pytest.raises(ExtractError, match=msg):
            extract([ProbeSignal(name="X", data=x)], _notch(th), FS, **kw)
    with pytest.raises(ExtractError, match="sample rate"):
        extract([ProbeSignal(name="X", data=x)], _notch(th), 0.0)


def test_apply_slow_roll_to_a_recording(run_up):
    from monitor.extract.slowroll import apply_slow_roll, slow_roll_spec

    rec = apply_slow_roll(run_up, slow_roll_spec(window="250:350"))
    sr = rec.metadata.extra["slow_roll"]
    assert set(sr) == {"DE X", "DE Y", "NDE X"} and sr["DE X"]["source"] == "measured 250-350 rpm"
    s0, s1 = run_up.samples, rec.samples
    z0 = 0.5 * s0["amplitude_um_pp"] * np.exp(-1j * np.deg2rad(s0["phase_lag_deg"]))
    z1 = 0.5 * s1["amplitude_um_pp"] * np.exp(-1j * np.deg2rad(s1["phase_lag_deg"]))
    for p, v in sr.items():
        m = (s0["probe"] == p).to_numpy()
        z_sr = 0.5 * v["amplitude_um_pp"] * np.exp(-1j * np.deg2rad(v["phase_lag_deg"]))
        np.testing.assert_allclose(z1[m], z0[m] - z_sr, atol=1e-9)
    assert "slow_roll" not in run_up.metadata.extra  # the input is not changed
    given = apply_slow_roll(run_up, slow_roll_spec(given="DE X=3@40"))
    assert given.metadata.extra["slow_roll"]["DE X"]["source"] == "given"
    with pytest.raises(ExtractError, match="no probe has 3 good vectors between 5000 and 6000 rpm"):
        apply_slow_roll(run_up, (5000.0, 6000.0))
    with pytest.raises(ExtractError, match="not both"):
        slow_roll_spec("DE X=3@40", "1:2")


def test_the_core_imports_only_io_numpy_scipy():
    """monitor/extract is pure numerics: numpy, scipy, the standard library and monitor.io."""
    import ast
    import sys
    from pathlib import Path

    allowed = {"numpy", "scipy", "monitor", "__future__"} | set(sys.stdlib_module_names)
    for f in (Path(__file__).resolve().parents[1] / "monitor" / "extract").glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            for n in names:
                assert n.split(".")[0] in allowed, f"{f.name} imports {n}"
                if n.startswith("monitor."):
                    assert n.startswith(("monitor.io", "monitor.extract")), f"{f.name} imports {n}"
