"""Thermal modes of several hot spots with (nearly) one eigenvalue: the reduced solver
returns all of them, equal to the dense Eq. 8 reference (THEORY.md sections 5-6).

With a heat ratio far below any threshold (h <~ 1e-8) every hot spot's mode is
-q + iW + O(h q): m roots of F(lam) = 0 within round-off, whose eigenvectors F does not
separate in double precision. Newton from each hot spot's start then converged to one
of them every time and the solver raised "two thermal modes converged to the same
eigenvalue" (tests/data/thermal_cluster3.toml, found by the thermal property test).
"""

from pathlib import Path

import numpy as np
import pytest
from test_properties import _refined_on_pencil

import model.system
from model import load_machine
from model.errors import SolverError
from model.thermal import (
    ReducedProblem, _dense_fallback, _duplicates, _initial_guesses, _prepare, _resolve_clusters,
    augmented_matrices, shared_heat_ratio, thermal_modes,
)

DATA = Path(__file__).parent / "data"
Q = 0.005030647815610601


@pytest.fixture(scope="module")
def cluster3():
    return load_machine(DATA / "thermal_cluster3.toml")


def _dense_refined(system, W, inputs):
    F, E = augmented_matrices(system, W, inputs)
    return np.sort_complex([_refined_on_pencil(F, E, lam) for lam in thermal_modes(system, W, inputs, "dense").eigenvalues])


@pytest.mark.parametrize("W, mech, h", [
    (708.9008298372161, "velocity", 1e-9),  # three modes within 2e-12 1/s
    (217.40299956289863, "velocity", 1e-200),  # three modes equal to round-off
])
def test_nearly_equal_modes_of_three_hot_spots_all_found(cluster3, W, mech, h):
    inputs = shared_heat_ratio(cluster3, W, mech, h, Q)
    fast = thermal_modes(cluster3, W, inputs)
    assert fast.diagnostics["method"] == "reduced" and "fallback" not in fast.diagnostics
    assert len(fast.eigenvalues) == 3
    np.testing.assert_allclose(np.sort_complex(fast.eigenvalues), _dense_refined(cluster3, W, inputs), rtol=1e-8)
    # one independent hot-spot shape per mode (a semisimple multiple eigenvalue)
    assert np.linalg.svd(fast.hotspot_shape, compute_uv=False)[-1] > 1e-3


@pytest.mark.parametrize("mech", ["velocity", "acceleration"])
@pytest.mark.parametrize("h", [5.0, 1.0, 1e-3])
def test_one_simple_root_found_twice_is_separated(cluster3, mech, h):
    """Two starts that went to one simple root (a start-value failure; well-separated
    modes here, so it is forced): the linearisation at that root, skipping the root found
    from the third start, or else deflated Newton (from the solver's starts, in its order,
    so some lie on roots already known and are skipped, then from the roots linearised
    there) gives back all three modes."""
    W = 708.9008298372161
    inputs = shared_heat_ratio(cluster3, W, mech, h, Q)
    ref = thermal_modes(cluster3, W, inputs)
    _, _, _, q, p, k = _prepare(cluster3, inputs)
    prob = ReducedProblem(cluster3, W, ref.hotspots)
    guesses = _initial_guesses(prob, q, p * W, k)[0]
    for i, j in [(0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)]:
        lams, X = np.array(ref.eigenvalues), np.array(ref.hotspot_shape)
        lams[j], X[j] = lams[i], X[i]
        groups = _duplicates(lams, X, np.zeros(3), W)
        assert groups == [sorted((i, j))]
        got, Xg, steps, _ = _resolve_clusters(prob, lams, X, np.zeros(3), groups, guesses, q, p * W, k)
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(ref.eigenvalues), rtol=1e-12)


def test_dense_fallback_is_reported_and_too_large_is_an_honest_error(cluster3, monkeypatch):
    W = 708.9008298372161
    inputs = shared_heat_ratio(cluster3, W, "velocity", 1.0, Q)
    out = _dense_fallback(cluster3, W, inputs, "test reason")
    assert out.diagnostics["method"] == "dense" and out.diagnostics["fallback"] == "dense: test reason"
    np.testing.assert_allclose(np.sort_complex(out.eigenvalues), _dense_refined(cluster3, W, inputs), rtol=1e-8)
    monkeypatch.setattr(model.system, "MAX_DENSE_ORDER", 10)
    with pytest.raises(SolverError, match=r"hot spots \['H0', 'H1', 'H2'\] at W=708.901 rad/s.*test reason"):
        _dense_fallback(cluster3, W, inputs, "test reason")


@pytest.fixture(scope="module")
def near_rotor_mode():
    return load_machine(DATA / "thermal_near_rotor_mode.toml")


@pytest.mark.parametrize("mech", ["displacement", "velocity", "acceleration"])
@pytest.mark.parametrize("h", [2.0, 0.8175330557762696, 1e-11])
def test_thermal_mode_next_to_a_rotor_mode(near_rotor_mode, mech, h):
    """A lightly damped rotor mode 0.2 rad/s from iW (-0.189 + 254.110j at W = 254.004 rad/s)
    spoils the start of one of the two thermal modes: Newton from it went to the other one
    (found by the property test). With h = 1e-11 the two modes are 5e-12 1/s apart with
    nearly parallel vectors (distinct roots, not one found twice)."""
    W = 254.00430437232245
    inputs = shared_heat_ratio(near_rotor_mode, W, mech, h, 0.01)
    fast = thermal_modes(near_rotor_mode, W, inputs)
    assert fast.diagnostics["method"] == "reduced" and "fallback" not in fast.diagnostics
    np.testing.assert_allclose(np.sort_complex(fast.eigenvalues), _dense_refined(near_rotor_mode, W, inputs), rtol=1e-8)
