"""The series stability chart (one LU per speed) against the exact reduced solver."""

import numpy as np
import pytest
from test_thermal import random_rotor

import model.stability as stability
from model import load_machine
from model.series import expand, operators, tail_estimate
from model.stability import stability_chart
from model.thermal import ReducedProblem

RPM = np.pi / 30


def assert_same_chart(a, b, speeds):
    np.testing.assert_array_equal(np.isnan(a.h_star), np.isnan(b.h_star))
    f = np.isfinite(a.h_star)
    np.testing.assert_allclose(a.h_star[f], b.h_star[f], rtol=5e-9)
    W = np.broadcast_to(speeds[None, :, None], a.h_star.shape)[f]
    assert np.max(np.abs(a.omega_rad_s[f] - b.omega_rad_s[f]) / W) < 1e-11
    np.testing.assert_allclose(a.shapes[f], b.shapes[f], atol=1e-7)


@pytest.mark.parametrize("seed", range(6))
def test_series_of_E_matches_exact_evaluations(seed):
    rng = np.random.default_rng(100 + seed)
    system = random_rotor(rng)
    W = rng.uniform(100, 700)
    prob = ReducedProblem(system, W)
    ser = expand(operators(system), W, 1j * W, prob.B, prob.S)
    for d in (1e-3, 3e-2, 0.3):
        lam = 1j * (W + d)
        exact = prob.E(lam)[0]
        E, dE = ser(lam)
        err = np.linalg.norm(E - exact) / np.linalg.norm(exact)
        est, rho = tail_estimate(ser.E[None], [ser.lam0], [lam])
        assert err < max(1e-11, 10 * est[0])  # the estimate does not hide a larger error
        h = 1e-6 * W
        fd = (prob.E(lam + h)[0] - prob.E(lam - h)[0]) / (2 * h)
        assert np.linalg.norm(dE - fd) <= 1e-5 * np.linalg.norm(fd)


@pytest.mark.parametrize("seed", range(8))
def test_series_chart_equals_exact_chart_on_random_rotors(seed):
    rng = np.random.default_rng(seed)
    system = random_rotor(rng)
    speeds = np.sort(rng.uniform(50, 800, 15))
    q = float(10 ** rng.uniform(-4, -2))
    fast = stability_chart(system, speeds, q=q)
    exact = stability_chart(system, speeds, q=q, method="exact")
    assert fast.diagnostics["exact_cases"] < exact.diagnostics["exact_cases"]
    assert_same_chart(fast, exact, speeds)


def test_series_chart_equals_exact_chart_on_tg450_at_random_speeds():
    system = load_machine("tg450")
    speeds = np.sort(np.random.default_rng(7).uniform(1000, 6000, 24)) * RPM
    # and the critical speeds of the SR modes, where rotor poles come close to iW
    speeds = np.sort(np.concatenate([speeds, np.array([3140.0, 3323.0, 4986.0]) * RPM]))
    fast = stability_chart(system, speeds)
    exact = stability_chart(system, speeds, method="exact")
    assert np.isfinite(fast.h_star).sum() > len(speeds)
    assert_same_chart(fast, exact, speeds)


def test_series_falls_back_to_the_exact_solver_where_it_cannot_certify(monkeypatch):
    system = load_machine("tg450")
    speeds = np.array([2000.0, 3600.0]) * RPM
    monkeypatch.setattr(stability, "SERIES_TOL", 0.0)  # no series root is accepted
    fast = stability_chart(system, speeds)
    with_threshold = int(np.any(np.isfinite(fast.h_star), axis=2).sum())
    assert with_threshold >= 2 and fast.diagnostics["exact_cases"] >= with_threshold
    assert_same_chart(fast, stability_chart(system, speeds, method="exact"), speeds)


def test_series_chart_on_two_processes_is_the_same():
    system = load_machine("tg450")
    speeds = np.linspace(2000, 5000, 9) * RPM
    a = stability_chart(system, speeds, ("velocity",))
    b = stability_chart(system, speeds, ("velocity",), workers=2)
    np.testing.assert_array_equal(a.h_star, b.h_star)


def test_unknown_chart_method_is_named():
    with pytest.raises(stability.ModelError, match="'fast'"):
        stability_chart(load_machine("tg450"), [300.0], method="fast")
