"""Property-based tests (hypothesis): random valid machines never crash, and the fast
solvers agree with the dense references on them (issue 14).

Machines: 2-4 bearings anywhere (overhangs), cross-coupled, tabulated over speed or
constant, in pedestals or grounded; seals (negative direct stiffness allowed); disks;
hot spots anywhere on the shaft, measured from the bearing line or the seat chord,
absolute or relative motion; meshes of 2 to 40 elements over the shaft plus forced nodes.

Tolerance, 1e-8 relative to |lambda|. Both sides are backward stable: the fast
solvers' eigenvalues have a backward error near 1e-17 (Newton on the banded problem
stops after a step below 1e-8 |lambda|, leaving ~1e-16), dense QZ on the equilibrated
first-order pencil about 1e-15 measured on the quadratic. A forward error is then at
most kappa * backward error (first order, Tisseur 2000, Thm 5), kappa the eigenvalue's
relative condition number: for kappa < ~1e6 (most modes) that is far below 1e-8, and
1e-8 still exposes any wrong or missing eigenvalue, which is off by the distance to its
neighbour. Light pedestals under stiff cross-coupled bearings give valid machines with
kappa ~ 1e8, where no double-precision solver can meet 1e-8; there the test checks that
the fast eigenvalue's backward error, computed on the dense matrices, is at round-off
level and that it agrees with the dense one within 2 kappa x the dense reference's own
measured backward error. Thermal eigenvalues (reduced vs dense Eq. 8) are compared at
1e-8 relative.

Runtime: ``SPIRALWATCH_PROPERTY_EXAMPLES`` examples per property (default 12, about
30 s in all on a free core); no shrinking (a failure prints the machine drawn as it
is); ``derandomize`` under CI so a CI run is reproducible.
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from machinegen import Picker, draw_params, machine_toml

from model import load_machine
from model.campbell import _dense_eigs, modes
from model.thermal import MECHANISMS, shared_heat_ratio, thermal_modes
from test_band import assert_layout_covers

SETTINGS = settings(
    max_examples=int(os.environ.get("SPIRALWATCH_PROPERTY_EXAMPLES", "12")),
    deadline=None,
    derandomize=bool(os.environ.get("CI")),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    database=None,
    phases=(Phase.explicit, Phase.generate),
)
RTOL = 1e-8


@st.composite
def machines(draw):
    return draw_params(Picker(draw=draw), max_elements=40)


def _system(tmp_path_factory, params):
    f = tmp_path_factory.mktemp("prop") / "m.toml"
    f.write_text(machine_toml(params))
    return load_machine(f)


def _nearest(lam, ref):
    """The entry of ``ref`` nearest to ``lam``."""
    return ref[np.argmin(np.abs(ref - lam))]


class Quadratic:
    """A(lam) = lam^2 M + lam C + K dense, from ``system.matrices`` (no banded code)."""

    def __init__(self, system, speed):
        M, D, K = (a.toarray() for a in system.matrices(speed))
        self.M, self.C, self.K = M, D + speed * system.G.toarray(), K
        self.norms = [np.linalg.norm(X, 2) for X in (M, self.C, K)]

    def backward_error_and_condition(self, lam):
        """Backward error sigma_min(A(lam)) / (|lam|^2 |M| + |lam| |C| + |K|) of ``lam``, and
        the relative condition number of the eigenvalue near it (Tisseur 2000, Thm 5),
        kappa = (|lam|^2 |M| + |lam| |C| + |K|) / (|lam| |y^H A'(lam) x|), x, y the
        right and left singular vectors of sigma_min."""
        scale = abs(lam) ** 2 * self.norms[0] + abs(lam) * self.norms[1] + self.norms[2]
        u, sv, vh = np.linalg.svd(lam * lam * self.M + lam * self.C + self.K)
        x, y = vh[-1].conj(), u[:, -1]
        return sv[-1] / scale, scale / (abs(lam) * abs(y.conj() @ ((2 * lam) * self.M + self.C) @ x))


def assert_same_eigenvalue(quad, fast, dense):
    """``fast`` is an eigenvalue (backward error at round-off level, checked on the dense
    matrices) and equals the dense one to 1e-8 relative, or, for an ill-conditioned
    eigenvalue, to within what the dense reference's own backward error allows
    (first-order bound kappa * backward error; Tisseur 2000)."""
    berr_fast, kappa = quad.backward_error_and_condition(fast)
    berr_dense, _ = quad.backward_error_and_condition(dense)
    assert berr_fast < 1e-13, (fast, berr_fast)
    rel = abs(fast - dense) / abs(fast)
    assert rel < max(RTOL, 2 * kappa * berr_dense), (fast, dense, rel, kappa, berr_dense)


@SETTINGS
@given(params=machines(), speed=st.floats(0.0, 1000.0))
def test_modes_fast_equal_dense(tmp_path_factory, params, speed):
    system = _system(tmp_path_factory, params)
    assert_layout_covers(system)
    n_modes = 6
    dense = modes(system, speed, n_modes, "dense")
    all_dense = _dense_eigs(system, speed)[0]
    all_dense = all_dense[np.isfinite(all_dense)]
    quad = Quadratic(system, speed)
    for method in ("projected", "sparse"):
        fast = modes(system, speed, n_modes, method)
        assert len(fast.eigenvalues) == len(dense.eigenvalues)
        # every mode the fast solver reports is an eigenvalue of the dense problem ...
        for lam in fast.eigenvalues:
            assert_same_eigenvalue(quad, lam, _nearest(lam, all_dense))
        # ... and none of the lowest lightly damped dense modes is missing
        light = dense.eigenvalues[dense.damping_ratio < 0.5]
        for lam in light[light.imag < fast.eigenvalues.imag.max() * (1 - 1e-6)]:
            assert_same_eigenvalue(quad, _nearest(lam, fast.eigenvalues), lam)


@SETTINGS
@given(params=machines(), speed=st.floats(50.0, 1000.0), mech=st.sampled_from(tuple(MECHANISMS)),
       h=st.floats(0.0, 5.0), q=st.floats(1e-4, 1e-2))
def test_thermal_reduced_equal_dense(tmp_path_factory, params, speed, mech, h, q):
    system = _system(tmp_path_factory, params)
    inputs = shared_heat_ratio(system, speed, mech, h, q)
    fast = thermal_modes(system, speed, inputs, "reduced")
    dense = thermal_modes(system, speed, inputs, "dense")
    a, b = np.sort_complex(fast.eigenvalues), np.sort_complex(dense.eigenvalues)
    assert len(a) == len(b) == len(system.hotspots)
    np.testing.assert_allclose(a, b, rtol=RTOL)


@SETTINGS
@given(params=machines())
def test_any_valid_machine_assembles_and_is_banded(tmp_path_factory, params):
    system = _system(tmp_path_factory, params)
    assert_layout_covers(system)
    lam = 0.3 + 200j
    x = system.dynamic_stiffness(100.0).solve(lam, np.ones(system.n))
    M, D, K = (m.toarray() for m in system.matrices(100.0))
    A = lam**2 * M + lam * (D + 100.0 * system.G.toarray()) + K
    # backward error of a stable banded LU: |A x - b| ~ n eps |A| |x|
    assert np.linalg.norm(A @ x - 1) <= 1e-12 * np.linalg.norm(A, 1) * np.linalg.norm(x)
