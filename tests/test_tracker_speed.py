"""The speed term of the tracker (monitor.tracking.speedterm, monitor.tracking.projection):
a 1x vector that turns because the speed changes is not a hot spot (issue 12)."""

import csv
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import LinAlgWarning

from monitor.io.records import Sample
from monitor.tracking.batch import fit_window
from monitor.tracking.projection import _Problem
from monitor.tracking.speedterm import SpeedTerm, speed_design
from monitor.tracking.tracker import SpiralTracker, TrackerConfig

T0 = 1.7e9


def _cells(rng, K=80, n=3):
    T = np.sort(rng.uniform(0, 3000, K))[:, None] * np.ones((1, n)) + rng.uniform(0, 5, (K, n))
    W = rng.uniform(0.5, 2, (K, n))
    W[rng.random((K, n)) < 0.2] = 0.0
    X = np.column_stack([np.sin(T[:, 0] / 300), (T[:, 0] / 3000) ** 2])
    return T, W, X


def test_projected_solve_equals_least_squares_with_the_columns():
    """Frisch-Waugh-Lovell: the solve with the nuisance columns profiled out gives the
    p, v, residuals and RSS of the weighted least squares with [1, phi, X] per probe."""
    rng = np.random.default_rng(1)
    T, W, X = _cells(rng)
    K, n = T.shape
    Z = (rng.standard_normal((K, n)) + 1j * rng.standard_normal((K, n))) * 3 + 10
    lam, onset = complex(-1e-4, 2e-3), 500.0
    pr = _Problem(T, Z, W, onset, X=X)
    s = pr.solve(lam, grad=True)
    res = pr.residual(s)
    for j in range(n):
        ok = W[:, j] > 0
        tau = np.maximum(T[:, j] - onset, 0)
        A = np.column_stack([np.ones(K), (np.exp(lam * tau) - 1) / lam, X])[ok] * np.sqrt(W[ok, j])[:, None]
        c, *_ = np.linalg.lstsq(A, Z[ok, j] * np.sqrt(W[ok, j]), rcond=None)
        assert abs(c[0] - (s["p"][j] + pr.zc[j])) < 1e-10 * abs(c[0])
        assert abs(c[1] - s["v"][j]) < 1e-10 * max(abs(c[1]), 1e-3)
        np.testing.assert_allclose(pr.nuisance(s)[:, j], c[2:], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res[ok, j], Z[ok, j] - (A @ c) / np.sqrt(W[ok, j]), atol=1e-9)
    assert s["rss"] == pytest.approx(float((W * np.abs(res) ** 2).sum()), rel=1e-10)


def test_fit_window_separates_a_spiral_from_the_speed_term():
    """Noiseless spiral plus a quadratic speed term: the fit with the speed columns
    recovers lambda and the coefficients; without them it does not."""
    rng = np.random.default_rng(2)
    T, W, X = _cells(rng, K=160)
    lam = complex(2e-5, 2 * math.pi / 2400)
    onset = 400.0
    p0 = np.array([20 + 5j, -10 + 3j, 4 - 8j])
    b = np.array([3 + 1j, 2 - 2j, -1 + 2.5j])
    d = np.array([[4 - 2j, 1 + 1j, -3 + 0j], [2 + 2j, -1 + 0j, 0.5 + 1j]])
    Z = p0 + b * (np.exp(lam * np.maximum(T - onset, 0)) - 1) + X @ d
    bounds = (-1e-2, 1e-2, 1e-2)
    fit = fit_window(T, Z, W, onset=onset, starts=[complex(0, 2e-3)], bounds=bounds, X=X)
    assert abs(fit.lam - lam) < 1e-9
    np.testing.assert_allclose(fit.d_x, d, atol=1e-7)
    plain = fit_window(T, Z, W, onset=onset, starts=[complex(0, 2e-3)], bounds=bounds)
    assert abs(plain.lam - lam) > 1e-5 and plain.rss > 1e6 * fit.rss


def test_speed_design_only_when_the_speed_moves():
    sp = np.full(40, 3600.0)
    assert speed_design(sp, np.ones(40), 0.3, 0.2) is None  # within its scatter
    X, ref, scale = speed_design(3600.0 + np.linspace(0, 20, 40), np.ones(40), 20.0, 0.5)
    assert X.shape == (40, 2) and ref == pytest.approx(3610.0) and scale == pytest.approx(10.0)
    assert speed_design(3600.0 + np.linspace(0, 20, 10), np.ones(10), 20.0, 0.5)[0].shape == (10, 1)


def test_speed_design_no_square_when_the_speed_sat_at_two_levels():
    """u^2 against (1, u) inflated beyond 100 gets the linear term only (the square and
    the constant would leave p_j unidentified): a run-up's rows merged into one row before
    a long hold (the window compacts old rows), or a speed alternating between two levels."""
    merged = np.r_[3486.0, np.full(69, 3500.0)]
    assert speed_design(merged, np.r_[60.0, np.full(69, 10.0)], 14.0, 0.5)[0].shape == (70, 1)
    two = np.tile([3600.0, 3620.0], 20)
    assert speed_design(two, np.ones(40), 20.0, 0.5)[0].shape == (40, 1)
    ramp = np.r_[3465.0 + 7.0 * np.arange(5), np.full(60, 3500.0)]  # five speeds: u^2 is identified
    assert speed_design(ramp, np.full(65, 10.0), 35.0, 0.5)[0].shape == (65, 2)


def test_a_run_up_into_a_hold_keeps_the_filter_covariance_bounded():
    """tests/data/runup_into_hold.csv (tests/data/README.md): the filter used to restart
    from a refit with position variances of up to 3e16 um^2; every variance of a probe in
    the filter now stays below (1 mm)^2."""
    rows = list(csv.DictReader((Path(__file__).parent / "data" / "runup_into_hold.csv").open()))
    tr = SpiralTracker()
    worst = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", LinAlgWarning)
        for r in rows:
            tr.update(Sample(float(r["t_s"]), r["probe"], float(r["amplitude_um_pp"]), float(r["phase_lag_deg"]),
                             float(r["speed_rpm"])))
            flt = tr.filter
            if flt.ekf is not None:
                d = np.diag(flt.ekf.P)
                worst = max([worst] + [float(d[4 * j: 4 * j + 4].max()) for j in range(flt.ekf.n) if flt.in_ekf[j]])
    assert tr.counters["samples"] == len(rows) and tr.counters["segments"] >= 2
    assert worst < 1e6, worst


def test_speed_term_round_trip():
    st = SpeedTerm.from_fit(3600.0, 10.0, np.array([[1 + 2j, 3 - 1j], [0.5j, 0.0]]))
    st2 = SpeedTerm.from_dict(json.loads(json.dumps(st.to_dict())))
    for j in range(2):
        assert st2.correction(j, 3605.0) == st.correction(j, 3605.0)
    assert st.correction(0, 3605.0) == pytest.approx((1 + 2j) * 0.5 + 0.5j * 0.25)
    assert SpeedTerm.from_dict(None).correction(0, 3700.0) == 0j and not SpeedTerm().active


def _resonance(W, Wn, zeta):
    r = W / Wn
    return r * r / (1.0 - r * r + 2j * zeta * r)


def test_a_drift_inside_a_segment_through_a_sharp_mode_raises_no_rotation_alarm():
    """3600 -> 3630 -> 3600 rpm at 20 rpm/min, four times, within one segment, next to a
    mode at 3615 rpm (damping 0.01), 1.5 rpm of speed scatter: the vector swings along
    arcs of its resonance circle."""
    rng = np.random.default_rng(130)
    rate, leg = 20.0 / 60.0, 90.0
    t = np.cumsum(1.0 + 0.3 * rng.uniform(-1, 1, 8000))
    t = t[t < 8 * leg + 7200.0]
    ph = np.clip(t - 3600.0, 0.0, 8 * leg) / leg
    W = 3600.0 + 30.0 * np.where(ph >= 8, 0.0, np.where(np.floor(ph) % 2 == 0, ph % 1.0, 1.0 - ph % 1.0))
    assert rate * leg == pytest.approx(30.0)
    U = np.array([25 * np.exp(1j), 18 * np.exp(2.5j)])
    H = _resonance(W, 3615.0, 0.01)
    Wm = W + 1.5 * rng.standard_normal(t.size)
    tr = SpiralTracker(TrackerConfig())
    for k in range(t.size):
        for j in range(2):
            z = 3 + U[j] * H[k] + 0.4 / math.sqrt(2) * complex(*rng.standard_normal(2))
            tr.update(Sample.from_phasor(T0 + t[k], f"P{j}", z, float(Wm[k])))
    kinds = [a.kind for a in tr.alarms]
    assert "suspected" not in kinds and "confirmed" not in kinds
    assert kinds.count("step") == 0


def _spiral(speed_scatter, seed=4):
    rng = np.random.default_rng(seed)
    tr = SpiralTracker(TrackerConfig())
    P, ts = 1800.0, 1800.0
    lam = complex(0.0, 2 * math.pi / P)
    for t in np.arange(0.0, ts + 0.6 * P, 2.0):
        z = 40 + 6 * (np.exp(lam * max(t - ts, 0.0)) - 1) + 0.4 / math.sqrt(2) * complex(*rng.standard_normal(2))
        tr.update(Sample.from_phasor(T0 + t, "X", z, 3600.0 + speed_scatter * rng.standard_normal()))
    conf = [a for a in tr.alarms if a.kind == "confirmed"]
    return (conf[0].t - T0 - ts) / P if conf else math.inf


def test_a_spiral_at_constant_speed_is_confirmed_as_fast_with_a_scattered_speed_reading():
    """The speed term stays off at a constant speed whose reading scatters (1.5 rpm):
    the confirmation delay is the one with an exact speed."""
    exact, noisy = _spiral(0.0), _spiral(1.5)
    assert exact < 0.3
    assert noisy == pytest.approx(exact, abs=0.02)


def test_gated_samples_keep_their_speed():
    """Samples held back by the gate and later used as data carry their speed into the
    bin: the speed guard and the speed term see the speed exactly where the vector moved
    fastest (they used to come without one)."""
    tr = SpiralTracker(TrackerConfig(noise_um=0.3))
    t = 0.0
    for k in range(400):
        t = 2.0 * k
        tr.update(Sample.from_phasor(T0 + t, "X", 30 + 0.3 * math.sin(k), 3600.0))
    for k in range(1, 40):  # the vector leaves quickly (gated out, then a departure)
        tr.update(Sample.from_phasor(T0 + t + 2.0 * k, "X", 30 + 0.8 * k, 3610.0))
    rows = [(sp, sum(c[0] for c in cells.values())) for sp, cells in zip(tr._win.speed, tr._win.cells)]
    assert tr.counters["outliers"] < 39  # the run became data
    assert all(sp[0] == n for sp, n in rows)
    assert tr._win.speed[-1][1] == pytest.approx(3610.0)


def test_rss_of_many_lambdas_equals_one_solve_each():
    """The vectorised screen (_Problem.rss_many) is the per-lambda solve, with and
    without the speed columns."""
    from monitor.tracking.batch import lambda_grid

    rng = np.random.default_rng(3)
    T, W, X = _cells(rng, K=120)
    Z = (rng.standard_normal(T.shape) + 1j * rng.standard_normal(T.shape)) * 3 + 10
    grid = np.r_[lambda_grid(3000.0, 0.01, n_max=60), 1e-9j]  # also one lambda on the series branch
    for cols in (None, X):
        pr = _Problem(T, Z, W, 500.0, X=cols)
        one = np.array([pr.solve(complex(g))["rss"] for g in grid])
        np.testing.assert_allclose(pr.rss_many(grid), one, rtol=1e-12)


def test_a_probe_the_speed_columns_absorb_has_no_parameters():
    """One cell and two speed columns: the columns explain the probe's constant exactly, so
    the fit gives it no position or velocity (it used to get the rounding residue of
    a = sum w - X^T W X part, 1e-13, and a variance of 1e13 um^2, in 3 of 5 draws)."""
    K, n = 40, 2
    t = np.arange(K) * 10.0
    T = np.repeat(t[:, None], n, 1)
    lam = complex(1e-4, 2 * math.pi / 3000)
    W = np.full((K, n), 400.0)
    W[:-1, 1] = 0.0  # probe 1: its last cell only
    for seed in range(5):
        rng = np.random.default_rng(seed)
        Z = np.stack([20 + 5 * (np.exp(lam * t) - 1), 30 + 0j * t], 1) + 0.05 * (
            rng.standard_normal((K, n)) + 1j * rng.standard_normal((K, n)))
        X = np.column_stack([np.linspace(-1, 1, K), np.linspace(-1, 1, K) ** 2 + 0.1 * np.sin(t)])
        X = X + 0.01 * rng.standard_normal(X.shape)
        assert _Problem(T, Z, W, 0.0, X=X).a[1] == 0.0
        fit = fit_window(T, Z, W, onset=0.0, starts=[lam], bounds=(-1e-2, 1e-2, 1e-2), X=X)
        assert 1 not in fit.index["p"] and 1 not in fit.index["v"]
        alone = fit_window(T[:, :1], Z[:, :1], W[:, :1], onset=0.0, starts=[lam], bounds=(-1e-2, 1e-2, 1e-2), X=X)
        assert abs(fit.lam - alone.lam) < 1e-9 * abs(alone.lam)  # probe 1 changes nothing
