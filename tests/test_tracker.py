"""Spiral tracker, batch estimator and Cramer-Rao bound (issue 5).

Tiers: closed forms (CRB), two methods that must agree (batch vs scipy least squares,
online vs batch), the tracker's detection states on each kind of data defect, the
save/restore contract, edge cases and error messages.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from monitor.tracking.batch import dphi, fit_spiral, noise_sigma, phi
from monitor.tracking.crb import crb, crb_known_centre, fisher_information
from monitor.io.records import Event, Sample
from monitor.tracking.tracker import CONFIRMED, STEADY, SUSPECTED, SpiralTracker, TrackerConfig, TrackerError, transition, transition_jacobian

T0 = 1.7e9


# --------------------------------------------------------------------------- helpers


def spiral(period=1800.0, direction=1, growth=1.0, snr=10.0, dt=10.0, n=1, sigma=0.5, pre=900.0, turns=1.5,
           seed=0, jitter=0.4, speed=3600.0):
    """Samples of a steady vector that starts to turn at T0 + pre, and the truth."""
    rng = np.random.default_rng(seed)
    om = direction * 2 * math.pi / period
    al = math.log(growth) / period
    ts = T0 + pre
    k = int((pre + turns * period) / dt)
    t = T0 + np.cumsum(dt * (1 + jitter * rng.uniform(-1, 1, k)))
    c0 = rng.uniform(30, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b = snr * sigma * np.r_[1.0, rng.uniform(0.5, 1.0, n - 1)] * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    c = c0 - b
    out = []
    for tk in t:
        for j in range(n):
            z = c0[j] if tk < ts else c[j] + b[j] * np.exp(complex(al, om) * (tk - ts))
            z += sigma / math.sqrt(2) * complex(rng.standard_normal(), rng.standard_normal())
            out.append(Sample.from_phasor(tk, f"P{j}", z, speed))
    return out, {"ts": ts, "omega": om, "alpha": al, "b": b, "c": c, "t": t, "period": period}


def run(samples, tracker=None, events=()):
    tr = tracker or SpiralTracker()
    ev = sorted(events, key=lambda e: e.t)
    est = None
    for s in samples:
        while ev and ev[0].t <= s.t:
            tr.event(ev.pop(0))
        est = tr.update(s)
    return tr, est


def kinds(tr):
    return [a.kind for a in tr.alarms]


def line_samples(u, t, sigma=0.5, seed=0, speed=3600.0, n=1):
    """Samples moving along a fixed line per probe: z_j = base_j + dir_j u(t)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(30, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    d = np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    out = []
    for tk, uk in zip(t, u):
        for j in range(n):
            z = base[j] + d[j] * uk + sigma / math.sqrt(2) * complex(rng.standard_normal(), rng.standard_normal())
            out.append(Sample.from_phasor(tk, f"P{j}", z, speed))
    return out


# --------------------------------------------------------------------------- Cramer-Rao bound


def test_crb_rife_boorstyn_closed_form():
    """c known, alpha = 0, unit spacing: var(omega) = 6 sigma^2 / (|b|^2 N (N^2 - 1))."""
    for N in (10, 57, 200):
        t = np.arange(float(N))
        r = crb(t, b=3.0 * np.exp(0.7j), alpha=0.0, omega=0.05, sigma=0.8, c_unknown=False)
        expect = 6 * 0.8**2 / (9.0 * N * (N**2 - 1))
        assert r.var_omega == pytest.approx(expect, rel=1e-9)
        assert r.var_alpha == pytest.approx(r.var_omega, rel=1e-9)


def test_crb_yao_pandit_closed_form_with_growth():
    t = np.sort(np.random.default_rng(3).uniform(0, 3000, 150))
    for alpha in (-4e-4, 0.0, 3e-4):
        r = crb(t, b=2.0, alpha=alpha, omega=2 * np.pi / 1500, sigma=0.5, c_unknown=False)
        assert r.var_omega == pytest.approx(crb_known_centre(t, 2.0, alpha, 0.5), rel=1e-8)


def test_crb_unknown_centre_is_larger_and_alpha_equals_omega():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 5000, 300))
    b = np.array([4.0, 2.0j, -1.5 + 1j])
    mask = rng.random((t.size, 3)) > 0.3  # missing samples per probe
    known = crb(t, b, 1e-4, -2 * np.pi / 2500, [0.5, 0.7, 0.6], mask=mask, c_unknown=False)
    full = crb(t, b, 1e-4, -2 * np.pi / 2500, [0.5, 0.7, 0.6], mask=mask)
    assert full.var_omega > known.var_omega
    assert full.var_alpha == pytest.approx(full.var_omega, rel=1e-7)
    assert full.cov.shape == (14, 14) and full.names[-2:] == ("alpha", "omega")
    assert abs(full.cov_alpha_omega[0, 1]) < 1e-6 * full.var_omega
    F = fisher_information(t, b, 1e-4, -2 * np.pi / 2500, [0.5, 0.7, 0.6], mask=mask)
    np.testing.assert_allclose(F, F.T, rtol=1e-9, atol=1e-12 * np.abs(F).max())


def test_crb_errors():
    with pytest.raises(ValueError, match="sigma"):
        crb(np.arange(10.0), 1.0, 0.0, 0.1, sigma=0.0)
    with pytest.raises(ValueError, match="mask has shape"):
        crb(np.arange(10.0), [1.0, 2.0], 0.0, 0.1, 1.0, mask=np.ones((10, 3), bool))
    with pytest.raises(ValueError, match="singular"):
        crb(np.arange(10.0), 0.0, 0.0, 0.1, 1.0)


# --------------------------------------------------------------------------- batch estimator


def test_phi_and_derivative():
    tau = np.array([0.0, 1e-6, 3.0, 400.0, 5000.0])
    for lam in (0j, 1e-9 + 1e-9j, -3e-4 + 2e-3j, 5e-4 - 1e-3j):
        f = phi(lam, tau)
        exact = tau if lam == 0 else np.expm1(lam * tau) / lam
        np.testing.assert_allclose(f, exact, rtol=1e-9, atol=1e-12)
        h = 1e-9
        fd = (phi(lam + h, tau) - phi(lam - h, tau)) / (2 * h)
        np.testing.assert_allclose(dphi(lam, tau), fd, rtol=1e-5, atol=1e-6)


def test_noise_sigma_robust():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(5, 15, 3000))
    z = 0.7 / math.sqrt(2) * (rng.standard_normal(t.size) + 1j * rng.standard_normal(t.size))
    z += 0.01 * t * np.exp(0.3j)  # a drift: invisible to second differences
    z[1500:] += 20.0  # a step: one large difference, ignored by the median
    z[::97] += 50.0  # outliers
    assert noise_sigma(t, z)[0] == pytest.approx(0.7, rel=0.08)


@pytest.mark.parametrize("direction", [1, -1])
def test_fit_spiral_noiseless_exact(direction):
    t = np.sort(np.random.default_rng(0).uniform(0, 5000, 400))
    lam = complex(2e-4, direction * 2 * np.pi / 2000)
    c = np.array([30 + 10j, -20 + 5j])
    b = np.array([8 * np.exp(1j), 4j])
    z = c + b * np.exp(lam * (t - t[0]))[:, None]
    z[::7, 1] = np.nan  # missing samples of one probe
    fit = fit_spiral(t, z, sigma=0.1)
    assert fit.omega_rad_s == pytest.approx(lam.imag, rel=1e-8)
    assert fit.alpha_per_s == pytest.approx(lam.real, rel=1e-6, abs=1e-12)
    np.testing.assert_allclose(fit.centre_um, c, atol=1e-6)
    np.testing.assert_allclose(fit.b_um, b, atol=1e-6)
    assert fit.direction == ("forward" if direction > 0 else "backward")
    # with the noise level given, the standard error is the Cramer-Rao bound (c unknown)
    mask = np.isfinite(z)
    r = crb(t, b, lam.real, lam.imag, 0.1, mask=mask)
    assert fit.omega_std == pytest.approx(r.std_omega, rel=1e-3)
    assert fit.alpha_std == pytest.approx(r.std_alpha, rel=1e-3)


def test_fit_spiral_agrees_with_scipy_least_squares():
    """Variable projection vs a plain least-squares fit of all real parameters."""
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0, 4000, 300))
    lam = complex(-1e-4, 2 * np.pi / 1700)
    z = 20 - 3j + (6 + 2j) * np.exp(lam * t) + 0.4 / math.sqrt(2) * (rng.standard_normal(300) + 1j * rng.standard_normal(300))
    fit = fit_spiral(t, z)

    def res(p):
        m = complex(p[0], p[1]) + complex(p[2], p[3]) * np.exp(complex(p[4], p[5]) * t)
        return np.concatenate([(z - m).real, (z - m).imag])

    p0 = [20, -3, 6, 2, lam.real * 1.1, lam.imag * 1.02]
    ls = least_squares(res, p0, x_scale=[1, 1, 1, 1, 1e-4, 1e-4], xtol=1e-14, ftol=1e-14)
    assert fit.omega_rad_s == pytest.approx(ls.x[5], rel=1e-6)
    assert fit.alpha_per_s == pytest.approx(ls.x[4], rel=1e-4, abs=1e-9)


def test_fit_spiral_monte_carlo_efficiency():
    """RMS error over 60 noisy records is close to the CRB (the batch is the reference)."""
    rng = np.random.default_rng(9)
    t = np.sort(rng.uniform(0, 3600, 200))
    lam = complex(np.log(1.5) / 3600, -2 * np.pi / 3600)
    b = 4.0
    eo, ea = [], []
    for _ in range(60):
        z = 40 + b * np.exp(lam * t) + 1 / math.sqrt(2) * (rng.standard_normal(200) + 1j * rng.standard_normal(200))
        f = fit_spiral(t, z, sigma=1.0)
        eo.append(f.omega_rad_s - lam.imag)
        ea.append(f.alpha_per_s - lam.real)
    r = crb(t, b, lam.real, lam.imag, 1.0)
    assert 0.7 < np.sqrt(np.mean(np.square(eo))) / r.std_omega < 1.4
    assert 0.7 < np.sqrt(np.mean(np.square(ea))) / r.std_alpha < 1.4


def test_fit_spiral_onset_auto():
    samples, tr = spiral(period=1800, snr=20, dt=10, pre=1200, turns=1.2, seed=4)
    t = np.array([s.t for s in samples])
    z = np.array([s.z for s in samples])
    fit = fit_spiral(t, z, onset="auto")
    assert abs(fit.onset_s - tr["ts"]) < 60
    assert fit.period_s == pytest.approx(1800, rel=0.02)


def test_fit_spiral_errors():
    with pytest.raises(ValueError, match=">= 3 samples"):
        fit_spiral([0.0, 1.0], [1j, 2j])
    with pytest.raises(ValueError, match="onset="):
        fit_spiral(np.arange(10.0), np.ones(10) + 0j, onset="later")


# --------------------------------------------------------------------------- filter mathematics


def test_transition_is_exact_and_jacobian_matches():
    x = np.array([3.0, -1.0, 0.02, 0.01, 1.0, 2.0, -0.01, 0.03, 2e-4, 3e-3])
    dt = 37.0
    lam = complex(x[-2], x[-1])
    y = transition(x, dt, 2)
    v0 = complex(x[2], x[3])
    assert complex(y[2], y[3]) == pytest.approx(v0 * np.exp(lam * dt))
    assert complex(y[0], y[1]) == pytest.approx(complex(3, -1) + v0 * (np.exp(lam * dt) - 1) / lam)
    F = transition_jacobian(x, dt, 2)
    h = 1e-7
    Fd = np.column_stack([(transition(x + h * e, dt, 2) - transition(x - h * e, dt, 2)) / (2 * h)
                          for e in np.eye(x.size) * np.maximum(np.abs(x), 1e-3)]) / np.maximum(np.abs(x), 1e-3)
    np.testing.assert_allclose(F, Fd, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- detection states


@pytest.mark.parametrize("direction", [1, -1])
def test_spiral_confirmed_with_direction(direction):
    samples, tr = spiral(direction=direction, seed=1)
    trk, est = run(samples)
    assert est.state == CONFIRMED
    assert est.direction == ("forward" if direction > 0 else "backward")
    ks = kinds(trk)
    assert ks.index("suspected") <= ks.index("confirmed")
    conf = next(a for a in trk.alarms if a.kind == "confirmed")
    assert conf.t > tr["ts"]  # never before the onset
    assert (conf.t - tr["ts"]) / tr["period"] < 0.5
    assert conf.state == CONFIRMED and conf.probes == ("P0",) and "spiral confirmed" in conf.reason
    assert conf.estimate.direction == est.direction
    assert conf.estimate.direction_probability > 0.999
    assert est.period_s == pytest.approx(1800, rel=0.01)
    assert est.period_interval_s[0] < 1800 < est.period_interval_s[1]
    assert abs(est.omega_rad_s - tr["omega"]) < 4 * est.omega_std
    assert abs(est.t0 - tr["ts"]) < 60
    # centre and rotating part with their uncertainties
    assert abs(est.centre_um[0] - tr["c"][0]) < 4 * est.centre_std_um[0] + 0.2
    assert abs(est.b_um[0] - tr["b"][0]) < 4 * est.b_std_um[0] + 0.2


@pytest.mark.parametrize("growth,expect", [(2.0, "growing"), (0.5, "decaying"), (1.0, "limit cycle")])
def test_growth_classification(growth, expect):
    samples, tr = spiral(growth=growth, snr=25, dt=5, turns=1.6, seed=2)
    _, est = run(samples)
    assert est.state == CONFIRMED
    assert est.growth == expect
    assert est.growth_per_turn == pytest.approx(growth, rel=0.1)


def test_steady_noise_never_alarms():
    rng = np.random.default_rng(7)
    t = T0 + np.cumsum(rng.uniform(5, 15, 4000))
    samples = line_samples(np.zeros(t.size), t, n=2)
    trk, est = run(samples)
    assert est.state == STEADY and trk.alarms == ()
    assert est.direction == "none" and math.isnan(est.omega_rad_s)
    assert est.noise_um[0] == pytest.approx(0.5, rel=0.2)


def test_rotation_suspected_before_confirmed():
    """With confirmation held back until a full turn, the tracker sits in 'rotation suspected'."""
    samples, tr = spiral(snr=8, dt=20, seed=11, turns=1.3)
    trk = SpiralTracker(TrackerConfig(min_turn_confirm=1.0))
    seen = []
    for s in samples:
        e = trk.update(s)
        if e is not None and (not seen or seen[-1][1] != e.state):
            seen.append(((s.t - tr["ts"]) / tr["period"], e.state, e.direction))
    states = [x[1] for x in seen]
    assert states == [STEADY, SUSPECTED, CONFIRMED]
    t_s, _, d = seen[1]
    assert 0 < t_s < 0.6 and d == "forward"
    assert seen[2][0] >= 1.0
    assert kinds(trk) == ["suspected", "confirmed"]


def test_forecast_of_a_growing_spiral():
    samples, tr = spiral(growth=2.0, snr=20, dt=5, turns=1.3, seed=3, period=1800)
    limit = 2 * (abs(tr["c"][0]) + abs(tr["b"][0]) * 2.0**3)  # reached in the fourth turn or so
    trk, est = run(samples, SpiralTracker(TrackerConfig(amplitude_limit_um_pp=limit, limit_warning_s=86400)))
    f = est.forecast
    assert f is not None and f.limit_um_pp == limit and f.probe == "P0"
    # the true first crossing
    tt = np.arange(est.t, est.t + 20 * 1800, 5.0)
    amp = 2 * np.abs(tr["c"][0] + tr["b"][0] * np.exp(complex(tr["alpha"], tr["omega"]) * (tt - tr["ts"])))
    t_true = tt[np.argmax(amp >= limit)]
    assert f.t_lo_s - 1800 <= t_true <= f.t_hi_s + 1800
    assert f.t_lo_s <= f.t_s <= f.t_hi_s
    assert "limit" in kinds(trk)


# --------------------------------------------------------------------------- data defects


def test_irregular_sampling_gaps_and_explicit_dropout():
    samples, tr = spiral(dt=15, jitter=0.9, seed=5, turns=1.5)
    # two gaps of 5 minutes in the spiral
    keep = [s for s in samples if not (tr["ts"] + 300 < s.t < tr["ts"] + 600 or tr["ts"] + 1500 < s.t < tr["ts"] + 1800)]
    trk, est = run(keep)
    assert est.state == CONFIRMED and est.direction == "forward"
    e1 = trk.predict(keep[-1].t)  # closes the open bin
    e2 = trk.predict(e1.t + 3600.0)  # an hour without data: predict only
    assert e2.t == pytest.approx(e1.t + 3600.0)
    assert e2.centre_std_um[0] > e1.centre_std_um[0] * 0.999
    assert e2.omega_std == pytest.approx(e1.omega_std, rel=1e-6)
    assert e2.state == CONFIRMED


def test_outliers_are_gated_and_counted():
    samples, tr = spiral(seed=6, snr=12)
    rng = np.random.default_rng(0)
    bad = set(rng.choice(np.arange(30, len(samples)), 25, replace=False).tolist())
    noisy = [Sample.from_phasor(s.t, s.probe, s.z + (40 * np.exp(1j * rng.uniform(0, 6.3)) if i in bad else 0),
                                s.speed_rpm) for i, s in enumerate(samples)]
    trk, est = run(noisy)
    assert est.state == CONFIRMED
    assert trk.counters["outliers"] >= 20
    assert est.n_outliers >= 20
    assert "step" not in kinds(trk)
    # an outlier as the very first sample: the filter starts there, the next samples form a
    # run at the true level, a step re-centres it
    first = [Sample.from_phasor(samples[0].t - 5, "P0", samples[0].z + 40, 3600.0)] + noisy
    trk2, est2 = run(first)
    assert est2.state == CONFIRMED and kinds(trk2)[0] == "step"


def test_quality_nan_and_time_backwards_rejected():
    samples, _ = spiral(seed=8, turns=0.2)
    trk = SpiralTracker()
    for s in samples[:50]:
        trk.update(s)
    trk.update(Sample(samples[50].t, "P0", 50.0, 10.0, 3600.0, "bad"))
    trk.update(Sample(samples[50].t, "P0", float("nan"), 10.0, 3600.0))
    trk.update(Sample(samples[10].t, "P0", 50.0, 10.0, 3600.0))
    trk.update(Sample(samples[50].t, "P0", -1.0, 10.0, 3600.0))
    r = trk.counters["rejected"]
    assert r == {"quality bad": 1, "nan": 1, "time backwards": 1, "negative amplitude": 1}
    restricted = SpiralTracker(TrackerConfig(probes=("A",)))
    restricted.update(samples[0])
    assert restricted.counters["rejected"] == {"unknown probe": 1}


def test_probe_failing_and_coming_back():
    samples, tr = spiral(n=3, seed=9, snr=12, turns=1.5)
    # probe P1 fails for 20 minutes during the spiral, then returns on the same trajectory
    gone = [s for s in samples if not (s.probe == "P1" and tr["ts"] + 200 < s.t < tr["ts"] + 1400)]
    trk, est = run(gone)
    assert est.state == CONFIRMED and "step" not in kinds(trk)
    assert est.probes == ("P0", "P1", "P2")
    # P2 comes back with an offset of 10 um: a step on that probe only, the spiral stays confirmed
    off = [Sample.from_phasor(s.t, s.probe, s.z + (10.0 if s.probe == "P2" and s.t > tr["ts"] + 1500 else 0),
                              s.speed_rpm) for s in gone if not (s.probe == "P2" and tr["ts"] + 1000 < s.t < tr["ts"] + 1500)]
    trk2, est2 = run(off)
    steps = [a for a in trk2.alarms if a.kind == "step"]
    assert steps and steps[0].probes == ("P2",)
    assert est2.state == CONFIRMED


def test_speed_change_starts_a_segment_and_reconverges():
    a, tr = spiral(seed=10, turns=1.3, speed=3600.0)
    b, tr2 = spiral(seed=11, turns=1.5, speed=3000.0, direction=-1, period=2400)
    shift = a[-1].t - b[0].t + 10.0
    b = [Sample(s.t + shift, s.probe, s.amplitude_um_pp, s.phase_lag_deg, s.speed_rpm) for s in b]
    trk, est = run(a + b)
    seg = [x for x in trk.alarms if x.kind == "segment"]
    assert len(seg) == 1 and "3600 -> 3000 rpm" in seg[0].reason
    assert est.segment == 1 and est.speed_rpm == 3000.0
    assert trk.segments[0].segment == 0 and trk.segments[0].state == CONFIRMED
    assert trk.segments[0].direction == "forward"
    assert est.state == CONFIRMED and est.direction == "backward"
    assert est.period_s == pytest.approx(2400, rel=0.02)
    # small speed noise within the tolerance does not split a segment
    c = [Sample(s.t, s.probe, s.amplitude_um_pp, s.phase_lag_deg, 3600 + 5 * math.sin(i)) for i, s in enumerate(a)]
    trk3, _ = run(c)
    assert "segment" not in kinds(trk3)


def test_brush_events_accepted():
    samples, tr = spiral(seed=12, turns=1.2)
    trk, est = run(samples, events=[Event(t=tr["ts"], kind="brushes_in")])
    assert est.state == CONFIRMED
    assert abs(est.t0 - tr["ts"]) < 60


def spiral_then_off(period=1200.0, direction=1, growth=2.0, snr=20.0, dt=10.0, n=2, sigma=0.5, pre=600.0,
                    turns_on=1.0, tau_turns=0.1, turns_after=0.6, seed=0, jitter=0.4):
    """A spiral whose heat input stops turns_on after its onset: the rotation stops and each
    vector returns along a straight line to where it started (time constant tau_turns x period),
    as after brushes out in the paper test. Returns (samples, t_off)."""
    rng = np.random.default_rng(seed)
    lam = complex(math.log(growth) / period, direction * 2 * math.pi / period)
    ts = T0 + pre
    t_off = ts + turns_on * period
    q = 1.0 / (tau_turns * period)
    k = int((pre + (turns_on + turns_after) * period) / dt)
    t = T0 + np.cumsum(dt * (1 + jitter * rng.uniform(-1, 1, k)))
    c0 = rng.uniform(30, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b = snr * sigma * np.r_[1.0, rng.uniform(0.5, 1.0, n - 1)] * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    c = c0 - b
    z_off = c + b * np.exp(lam * (t_off - ts))
    out = []
    for tk in t:
        for j in range(n):
            if tk < ts:
                z = c0[j]
            elif tk < t_off:
                z = c[j] + b[j] * np.exp(lam * (tk - ts))
            else:
                z = c0[j] + (z_off[j] - c0[j]) * math.exp(-q * (tk - t_off))
            z += sigma / math.sqrt(2) * complex(rng.standard_normal(), rng.standard_normal())
            out.append(Sample.from_phasor(tk, f"P{j}", z, 3600.0))
    return out, t_off


@pytest.mark.parametrize("kw", [{}, {"growth": 1.0, "direction": -1, "seed": 3},
                                {"period": 3600.0, "growth": 9.5, "snr": 10.0, "dt": 15.0, "n": 3, "tau_turns": 0.11,
                                 "turns_after": 0.45, "seed": 5}])
def test_spiral_end_is_found_soon_after_the_heat_input_stops(kw):
    """Once the vector returns on a line, the end is found within the quarter-period
    hysteresis plus a little: the change is dated and a new regime starts there (before,
    a large spiral absorbed the straight return until it was nearly over, ~0.9 turn)."""
    samples, t_off = spiral_then_off(**kw)
    period = kw.get("period", 1200.0)
    trk, est = run(samples)
    conf = [a for a in trk.alarms if a.kind == "confirmed"]
    ends = [a for a in trk.alarms if a.kind == "ended"]
    assert conf and conf[0].t < t_off
    assert ends, kinds(trk)
    assert t_off <= ends[0].t <= t_off + 0.35 * period, (ends[0].t - t_off) / period
    assert est.state == STEADY and len(conf) == 1  # no new confirmation after the end


@pytest.mark.parametrize("kind", ["ramp", "exponential", "steps", "oscillation"])
def test_motion_along_a_line_is_not_a_spiral(kind):
    rng = np.random.default_rng(13)
    t = T0 + np.cumsum(rng.uniform(5, 15, 5000))
    s = t - T0
    if kind == "ramp":
        u = 15 * np.clip((s - 5000) / 15000, 0, 1)
    elif kind == "exponential":
        u = 20 * np.where(s > 4000, 1 - np.exp(-(s - 4000) / 3000), 0)
    elif kind == "steps":
        u = 8.0 * (s > 10000) - 5.0 * (s > 25000) + 12.0 * (s > 35000)
    else:
        u = 6 * np.sin(2 * np.pi * s / 5400) + 4 * np.sin(2 * np.pi * s / 16000)
    trk, est = run(line_samples(u, t, n=2, seed=3))
    assert "confirmed" not in kinds(trk), [a.reason for a in trk.alarms]
    if kind == "steps":
        assert "step" in kinds(trk)


# --------------------------------------------------------------------------- state, contract


def _same(e1, e2):
    d1, d2 = e1.to_dict(), e2.to_dict()
    assert d1 == d2


def test_save_restore_exact_round_trip():
    samples, _ = spiral(n=2, seed=14, turns=1.3, snr=8)
    half = len(samples) // 2
    ref = SpiralTracker(TrackerConfig(amplitude_limit_um_pp=300.0))
    for s in samples[:half]:
        ref.update(s)
    state = ref.to_dict()
    text = json.dumps(state, allow_nan=False)  # strict JSON
    restored = SpiralTracker.from_dict(json.loads(text))
    assert restored.to_dict() == state
    for s in samples[half:]:
        e1 = ref.update(s)
        e2 = restored.update(s)
    _same(e1, e2)
    assert [a.to_dict() for a in ref.alarms] == [a.to_dict() for a in restored.alarms]
    # mid-bin and mid-suspicion restores too: save at every 97th sample of a short run
    base = SpiralTracker()
    cur = SpiralTracker()
    for i, s in enumerate(samples[: half // 2]):
        if i % 97 == 0:
            cur = SpiralTracker.from_dict(json.loads(json.dumps(cur.to_dict())))
        ea, eb = base.update(s), cur.update(s)
        if ea is not None:
            _same(ea, eb)


def test_clone_reset_and_determinism():
    samples, _ = spiral(seed=15, turns=1.2)
    a = SpiralTracker()
    for s in samples[:150]:
        a.update(s)
    b = a.clone()
    for s in samples[150:]:
        ea = a.update(s)
    assert b.estimate.t < ea.t  # the clone did not move
    for s in samples[150:]:
        eb = b.update(s)
    _same(ea, eb)
    c, ec = run(samples)
    _same(ec, ea)  # same input, same output
    a.reset()
    assert a.estimate is None and a.alarms == () and a.probes == ()


def test_online_agrees_with_batch():
    samples, tr = spiral(n=2, seed=16, snr=10, turns=1.5, pre=10.0)
    trk, est = run(samples)
    t = np.array(sorted({s.t for s in samples}))
    Z = np.full((t.size, 2), np.nan + 0j)
    idx = {v: i for i, v in enumerate(t)}
    for s in samples:
        Z[idx[s.t], int(s.probe[1])] = s.z
    fit = fit_spiral(t, Z)
    assert abs(est.omega_rad_s - fit.omega_rad_s) < 2 * fit.omega_std
    assert abs(est.alpha_per_s - fit.alpha_per_s) < 2 * fit.alpha_std
    assert est.omega_std == pytest.approx(fit.omega_std, rel=0.3)


def test_config_and_state_errors():
    with pytest.raises(TrackerError, match="max_period_s=.* must be > min_period_s"):
        TrackerConfig(min_period_s=3600, max_period_s=1200)
    with pytest.raises(ValueError, match="gate_probability"):
        TrackerConfig(gate_probability=0.9)
    with pytest.raises(TrackerError, match="unknown keys"):
        TrackerConfig.from_dict({"bogus": 1})
    with pytest.raises(TrackerError, match="schema"):
        SpiralTracker.from_dict({"schema": "other"})
    cfg = TrackerConfig()
    assert TrackerConfig.from_dict(cfg.to_dict()) == cfg
    # thresholds derive from the false-alarm rates
    assert cfg.k_confirm > cfg.k_suspect > 3
    assert cfg.p_confirm == pytest.approx(0.1 * cfg.bin / (365.25 * 86400))


def test_period_beyond_the_configured_range_is_not_confirmed():
    """A clear rotation with a period twice the longest configured one may be suspected but
    is not confirmed; the same rotation inside the range is."""
    cfg = dict(min_period_s=600.0, max_period_s=3600.0)
    slow, _ = spiral(period=7000.0, snr=20.0, turns=0.8, seed=3)
    trk, est = run(slow, SpiralTracker(TrackerConfig(**cfg)))
    assert "confirmed" not in kinds(trk) and est.state != CONFIRMED
    inside, _ = spiral(period=3000.0, snr=20.0, turns=0.8, seed=3)
    trk, est = run(inside, SpiralTracker(TrackerConfig(**cfg)))
    assert "confirmed" in kinds(trk)
