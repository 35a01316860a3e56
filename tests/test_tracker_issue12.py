"""The tracker on imperfect plant data (issue 12): dropouts, a noise estimate that must not
lock, bad probes, growth labels, speed changes through a resonance, probes recorded with
opposite phase conventions, and a bounded checkpoint. Synthetic recordings; each test
states the behaviour it checks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monitor.io.records import Sample
from monitor.tracking.tracker import CONFIRMED, STEADY, SpiralTracker, TrackerConfig

T0 = 1.7e9


def _noise(rng, sigma):
    return sigma / math.sqrt(2) * complex(rng.standard_normal(), rng.standard_normal())


def spiral_z(t, ts, c0, b, lam):
    """Steady at c0 until ts, then c0 - b + b exp(lam (t - ts))."""
    return c0 if t < ts else c0 - b + b * np.exp(lam * (t - ts))


def make(period=1800.0, growth=1.0, snr=12.0, dt=10.0, n=2, sigma=0.5, pre=900.0, turns=1.5, seed=0, gaps=(),
         direction=1, after=None, speed=3600.0):
    """Samples of a steady vector that starts to turn at T0 + pre, without samples in the
    ``gaps`` ([start, length] s after T0); ``after`` (t) stops the rotation: from then on the
    vector stays where it is."""
    rng = np.random.default_rng(seed)
    lam = complex(math.log(growth) / period, direction * 2 * math.pi / period)
    ts = T0 + pre
    c0 = rng.uniform(30, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b = snr * sigma * np.r_[1.0, rng.uniform(0.6, 1.0, n - 1)] * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    out = []
    t = T0
    t_end = T0 + pre + turns * period + sum(g[1] for g in gaps)
    while t < t_end:
        if not any(T0 + a <= t < T0 + a + L for a, L in gaps):
            for j in range(n):
                tt = min(t, after) if after is not None else t
                out.append(Sample.from_phasor(t, f"P{j}", spiral_z(tt, ts, c0[j], b[j], lam) + _noise(rng, sigma), speed))
        t += dt * (1 + 0.3 * rng.uniform(-1, 1))
    return out, {"ts": ts, "lam": lam, "period": period}


def run(samples, tracker=None, check=None):
    tr = tracker or SpiralTracker()
    est = None
    for s in samples:
        est = tr.update(s)
        if check is not None and est is not None:
            check(est)
    return tr, est


def kinds(tr):
    return [a.kind for a in tr.alarms]


def _finite_when_confirmed(est):
    if est.state == CONFIRMED:
        assert math.isfinite(est.period_s) and math.isfinite(est.omega_rad_s) and math.isfinite(est.omega_std)
        assert not any(math.isnan(x) for x in est.period_interval_s)  # inf: an open interval
        assert est.direction in ("forward", "backward")


# --------------------------------------------------------------------------- dropouts


@pytest.mark.parametrize("gap_turns", [0.1, 0.4, 0.7])
def test_a_dropout_never_ends_a_spiral(gap_turns):
    """A confirmed spiral, a dropout of up to 0.7 turn, the spiral goes on: the state holds,
    a gap alarm and the estimate name the dropout and its length, no 'ended'."""
    P = 1800.0
    a, L = 900.0 + 0.6 * P, gap_turns * P
    samples, _ = make(period=P, gaps=[(a, L)], turns=1.6, seed=1)
    before = [s for s in samples if s.t < T0 + a]
    tr, est = run(before, check=_finite_when_confirmed)
    assert est.state == CONFIRMED
    states = []
    tr, est = run([s for s in samples if s.t >= T0 + a], tr, check=lambda e: (_finite_when_confirmed(e),
                                                                              states.append(e.state)))
    assert "ended" not in kinds(tr) and set(states) == {CONFIRMED}
    gap = [x for x in tr.alarms if x.kind == "gap"]
    assert len(gap) == 1
    assert abs(float(gap[0].reason.split("no data for ")[1].split(" s")[0]) - L) < 30
    assert gap[0].state == CONFIRMED and est.gap_s == pytest.approx(L, abs=30)


def test_end_after_a_dropout_needs_a_quarter_period_of_data():
    """The rotation stops during a dropout: 'ended' comes only after a quarter of the
    period of data after it, never at the first refit after the dropout."""
    P = 1800.0
    a, L = 900.0 + 0.9 * P, 0.3 * P
    samples, tru = make(period=P, gaps=[(a, L)], turns=2.2, seed=2, after=T0 + a + 1)
    tr, est = run(samples, check=_finite_when_confirmed)
    ends = [x for x in tr.alarms if x.kind == "ended"]
    assert ends, kinds(tr)
    assert ends[0].t >= T0 + a + L + 0.25 * P - 60


def test_a_dropout_longer_than_the_longest_period_restarts_but_holds_the_state():
    cfg = TrackerConfig(min_period_s=600.0, max_period_s=2400.0)
    P = 1200.0
    a, L = 600.0 + 1.0 * P, 3000.0
    samples, _ = make(period=P, gaps=[(a, L)], turns=2.0, seed=3, pre=600.0)
    seen = []
    tr, est = run(samples, SpiralTracker(cfg), check=lambda e: (_finite_when_confirmed(e), seen.append(e)))
    gap = [x for x in tr.alarms if x.kind == "gap"]
    assert gap and "restarts" in gap[0].reason
    after = [e for e in seen if e.t > T0 + a + L]
    assert after and after[0].state == CONFIRMED  # held through the restart, with finite estimates
    assert "ended" not in kinds(tr)


def test_a_dropout_before_the_first_period_estimate_keeps_the_data_before_it():
    """A dropout a few minutes after the onset (before any period is known) does not
    restart the regime: the fit keeps the data before it (its onset lies before the
    dropout). A rotation is not inferred across it: after a dropout that could hide 1/8
    turn the rotation is seen again on a quarter turn of data, then confirmed."""
    P = 2400.0
    a, L = 1200.0 + 0.04 * P, 0.15 * P
    gapped, tru = make(gaps=[(a, L)], period=P, snr=10.0, dt=10.0, n=2, pre=1200.0, turns=1.2, seed=4)
    tr, _ = run(gapped)
    conf = [x for x in tr.alarms if x.kind == "confirmed"]
    assert conf and tr.counters["gaps"] == 1
    assert conf[0].estimate.t0 < T0 + a  # the onset was fitted on the data before the dropout
    delay = (conf[0].t - tru["ts"]) / P
    assert 0.04 + 0.15 + 0.25 - 0.02 <= delay <= 0.04 + 0.15 + 0.25 + 0.15


# --------------------------------------------------------------------------- noise and data quality


def test_noise_estimate_cannot_lock():
    """An almost noiseless start (one tiny second difference used to be the first noise
    estimate, at the floor) and then real noise with a 15-sigma spiral: the noise estimate
    follows the data, the samples are not gated out, the spiral is confirmed."""
    rng = np.random.default_rng(5)
    P, sig = 1800.0, 1.0
    samples = []
    for k in range(int((600 + 1.3 * P) / 10)):
        t = T0 + 10.0 * k
        z = 40 + 10j + (15 * sig * (np.exp(2j * math.pi * (t - T0 - 600) / P) - 1) if t > T0 + 600 else 0)
        z = z + (_noise(rng, 0.005) if k < 6 else _noise(rng, sig))
        samples.append(Sample.from_phasor(t, "X", z, 3600.0))
    tr, est = run(samples)
    assert est.noise_um[0] == pytest.approx(sig, rel=0.3)
    assert tr.counters["outliers"] < 0.05 * len(samples)
    assert "confirmed" in kinds(tr)


def test_no_gate_before_the_noise_is_known():
    rng = np.random.default_rng(6)
    samples = [Sample.from_phasor(T0 + 10 * k, "X", 30 + _noise(rng, 0.5) + (80 if k == 2 else 0), 3600.0)
               for k in range(5)]
    tr, _ = run(samples)
    assert tr.counters["outliers"] == 0


def test_a_mostly_rejected_probe_raises_a_data_quality_alarm():
    """After a clean half hour three of four samples of a probe become wild (a failing
    transducer; the noise is configured): the gate rejects them, and a data-quality alarm
    names the probe; the other probe is fine."""
    rng = np.random.default_rng(7)
    samples = []
    for k in range(600):
        t = T0 + 10.0 * k
        samples.append(Sample.from_phasor(t, "GOOD", 40 + _noise(rng, 0.5), 3600.0))
        z = 30j + (_noise(rng, 0.5) if k % 4 == 0 or k < 200 else rng.uniform(20, 60) * np.exp(1j * rng.uniform(0, 6.3)))
        samples.append(Sample.from_phasor(t + 1, "BAD", z, 3600.0))
    tr, _ = run(samples, SpiralTracker(TrackerConfig(noise_um=0.5)))
    data = [a for a in tr.alarms if a.kind == "data"]
    assert data and data[0].probes == ("BAD",) and "rejected" in data[0].reason
    assert not any(a.kind in ("suspected", "confirmed") for a in tr.alarms)


# --------------------------------------------------------------------------- estimates and labels


@pytest.mark.parametrize("growth", [0.5, 2.0])
def test_confirmed_estimates_are_finite_and_the_growth_label_is_honest(growth):
    """'spiral confirmed' never carries NaN estimates, and its growth label is 'growing' or
    'decaying' only when the 99 % interval of alpha excludes zero (and has the true sign)."""
    k = 2.576
    for seed in range(3):
        samples, tru = make(growth=growth, snr=8.0, seed=10 + seed, gaps=[(900.0 + 300.0, 200.0)], turns=1.3)
        labels = []

        def check(e):
            _finite_when_confirmed(e)
            if e.state == CONFIRMED:
                labels.append(e.growth)
                if e.growth == "growing":
                    assert e.alpha_per_s - k * e.alpha_std > 0
                elif e.growth == "decaying":
                    assert e.alpha_per_s + k * e.alpha_std < 0
                else:
                    assert e.growth in ("unknown", "limit cycle")
        run(samples, check=check)
        assert labels
        wrong = "decaying" if growth > 1 else "growing"
        assert wrong not in labels


# --------------------------------------------------------------------------- speed changes


def _resonance(W, Wn, zeta):
    r = W / Wn
    return r * r / (1.0 - r * r + 2j * zeta * r)


@pytest.mark.parametrize("rate,kind", [(1.0, "drift"), (5.0, "drift"), (20.0, "ramp")])
def test_a_vector_turning_with_the_speed_raises_no_rotation_alarm(rate, kind):
    """Through a resonance the 1x vector turns with the speed. A drift of the speed inside
    one segment (3600 -> 3630 -> 3600 rpm, a sharp mode at 3615 rpm) or a run-up through a
    mode, with speed scatter, raises no 'rotation suspected' nor 'spiral confirmed'."""
    rng = np.random.default_rng(int(rate))
    rps = rate / 60.0
    if kind == "drift":
        leg = 30.0 / rps
        D, Wn, zeta = 4 * leg + 3600.0, 3615.0, 0.01

        def speed(t):
            ph = min(max(t - 1800.0, 0.0), 4 * leg) / leg
            return 3600.0 + 30.0 * ((ph % 1.0) if int(ph) % 2 == 0 else 1.0 - ph % 1.0) * (ph < 4)
    else:
        D, Wn, zeta = 600.0 / rps + 3600.0, 3300.0, 0.05

        def speed(t):
            return 3000.0 + 600.0 * min(max((t - 1800.0) * rps / 600.0, 0.0), 1.0)
    U = [25 * np.exp(1j), 18 * np.exp(2.5j)]
    samples = []
    dt = 5.0
    for k in range(int(D / dt)):
        t = T0 + k * dt
        W = speed(t - T0)
        for j in range(2):
            z = 4 + U[j] * _resonance(W, Wn, zeta) + _noise(rng, 0.4)
            samples.append(Sample.from_phasor(t, f"P{j}", z, W + rng.normal(0, 1.5)))
    tr, _ = run(samples)
    assert not any(a.kind in ("suspected", "confirmed") for a in tr.alarms), [a.reason for a in tr.alarms][:3]


def test_a_spiral_at_steady_speed_with_speed_scatter_is_still_confirmed():
    rng = np.random.default_rng(9)
    samples, _ = make(seed=9, snr=10.0)
    noisy = [Sample(s.t, s.probe, s.amplitude_um_pp, s.phase_lag_deg, 3600.0 + rng.normal(0, 2.0)) for s in samples]
    tr, est = run(noisy)
    assert "confirmed" in kinds(tr)


# --------------------------------------------------------------------------- probe conventions


def test_probes_turning_opposite_ways_raise_a_data_quality_alarm():
    """One probe's phase recorded as a lead: its vector turns the other way. A data-quality
    alarm names it and the likely cause."""
    samples, _ = make(n=3, snr=15.0, seed=11, turns=1.0)
    flipped = [Sample(s.t, s.probe, s.amplitude_um_pp, (360.0 - s.phase_lag_deg) % 360.0, s.speed_rpm)
               if s.probe == "P2" else s for s in samples]
    tr, _ = run(flipped)
    data = [a for a in tr.alarms if a.kind == "data"]
    assert data and "P2" in data[0].probes and "lead" in data[0].reason
    assert "likely the phase of P2" in data[0].reason
    tr, _ = run(samples)
    assert not any(a.kind == "data" for a in tr.alarms)


# --------------------------------------------------------------------------- checkpoint


def test_checkpoint_of_a_steady_tracker_stays_small():
    """8 probes at 1 Hz for 3 hours of a quiet machine drifting along a line: the checkpoint
    stays below the 64 kB of issue 12 (the window is compacted while nothing rotates), and a
    restored tracker gives the same future."""
    rng = np.random.default_rng(12)
    base = 40 * np.exp(1j * rng.uniform(0, 6.3, 8))
    tr = SpiralTracker()

    def feed(trs, t0, t1):
        for k in range(int(t0), int(t1)):
            swing = 3.0 * math.sin(2 * math.pi * k / 86400.0) * np.exp(0.7j)  # the daily swing along a line
            zs = base + swing + 0.4 / math.sqrt(2) * (rng.standard_normal(8) + 1j * rng.standard_normal(8))
            for j in range(8):
                s = Sample.from_phasor(T0 + k, f"P{j}", zs[j], 3600.0)
                out = [x.update(s) for x in trs]
        return out

    feed([tr], 0, 3 * 3600)
    text = json.dumps(tr.to_dict(), allow_nan=False)
    assert len(text) <= 64 * 1024
    r = SpiralTracker.from_dict(json.loads(text))
    e1, e2 = feed([tr, r], 3 * 3600, 3 * 3600 + 600)
    assert e1.to_dict() == e2.to_dict() and tr.to_dict() == r.to_dict()
    assert e1.state == STEADY
