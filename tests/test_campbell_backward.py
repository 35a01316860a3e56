"""The fast modal solvers return backward-stable eigenvalues, also next to a close one.

Regression cases (tests/data/README.md): two random machines on which the fast solvers
stopped early, each next to a forward/backward pair split by slight asymmetry. The
projected solver stopped Newton after a step below 1e-6 |lam|, leaving an error of about
step^2 / gap (backward error 8.5e-14); Arnoldi's Ritz pairs of the sparse solver, with
ARPACK's tolerance 1e-12, came out with backward errors of 5e-14 to 5e-13. The backward
error is measured on the dense matrices (:class:`test_properties.Quadratic`, SVD), which
resolves it down to about eps: the same eigenvalues refined by Newton on the dense
quadratic measure 4e-16 there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_properties import Quadratic

from model import load_machine
from model.campbell import BACKWARD_TOL, modes
from model.series import BandedA, operators

DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize("name, speed, method, calls", [
    ("split_pair_projected", 767.8977834913838, "projected", 1),
    # ARPACK's start vector changes from call to call: 5 calls, each failed before the fix
    ("split_pair_sparse", 1.3029036198928623, "sparse", 5),
])
def test_fast_eigenvalues_are_backward_stable_next_to_a_close_one(name, speed, method, calls):
    system = load_machine(DATA / f"{name}.toml")
    quad = Quadratic(system, speed)
    for _ in range(calls):
        fast = modes(system, speed, 6, method)
        assert fast.diagnostics["method"] == method
        berr = np.array([quad.backward_error_and_condition(lam)[0] for lam in fast.eigenvalues])
        # the solver's pair criterion bounds the eigenvalue's backward error by BACKWARD_TOL;
        # the factor 2 covers the measurement's own round-off (about eps)
        assert berr.max() < 2 * BACKWARD_TOL, (fast.eigenvalues, berr)


def test_banded_backward_error_bounds_the_dense_one():
    """BandedA.backward_error uses the largest column norms (each <= the 2-norm, >= the
    2-norm / sqrt(n)): it is at least the 2-norm backward error of the pair computed on
    dense matrices, and at most sqrt(n) times it."""
    system = load_machine(DATA / "split_pair_projected.toml")
    speed = 767.8977834913838
    quad = Quadratic(system, speed)
    dyn = BandedA(operators(system), speed)
    rng = np.random.default_rng(3)
    for lam in (0.0, -3.0 + 400.0j, -20.0 + 5000.0j):
        x = rng.standard_normal(system.n) + 1j * rng.standard_normal(system.n)
        r = (lam * lam * quad.M + lam * quad.C + quad.K) @ x
        a = abs(lam)
        dense = np.linalg.norm(r) / ((a * a * quad.norms[0] + a * quad.norms[1] + quad.norms[2]) * np.linalg.norm(x))
        eta = dyn.backward_error(lam, x)
        assert dense * (1 - 1e-12) <= eta <= np.sqrt(system.n) * dense
