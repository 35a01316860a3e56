"""Property-based tests (hypothesis): random valid machines never crash, and the fast
solvers agree with the dense references on them (issue 14).

Machines: 2-4 bearings anywhere (overhangs), cross-coupled, tabulated over speed or
constant, in pedestals or grounded; seals (negative direct stiffness allowed); disks;
hot spots anywhere on the shaft, measured from the bearing line or the seat chord,
absolute or relative motion; meshes of 2 to 40 elements over the shaft plus forced nodes.

Tolerance, 1e-8 relative to |lambda|. The fast solvers refine every reported pair by
Newton on the banded problem until the pair's backward error is at most
``model.campbell.BACKWARD_TOL`` = 1e-14, which bounds the eigenvalue's; dense QZ on the
equilibrated first-order pencil is backward stable for the pencil, not for the quadratic
(Higham, Li, Tisseur 2007): measured on the quadratic its backward error is 1e-15 for
most modes and up to ~1e-10 on badly scaled machines. A forward error is at most
kappa * backward error (first order, Tisseur 2000, Thm 5), kappa the eigenvalue's
relative condition number: for kappa < ~1e6 (most modes) that is far below 1e-8, and
1e-8 still exposes any wrong or missing eigenvalue, which is off by the distance to its
neighbour. Light pedestals under stiff cross-coupled bearings give valid machines with
kappa ~ 1e8 and more, where no double-precision solver can meet 1e-8; there the test
checks that the fast eigenvalue's backward error, computed on the dense matrices, is at
round-off level (< 1e-13) and that fast and dense agree within
2 kappa (max(eta_fast, eps) + max(eta_dense, eps)): each is an exact eigenvalue of a
problem perturbed by its own backward error eta, so to first order they lie within
kappa (eta_fast + eta_dense) of the exact one; the 2 covers second-order terms.

Why max(eta, eps) (a correction of the earlier bound 2 kappa eta_dense, made with this
argument): eta is measured as sigma_min(A(lam)) / scale with A(lam) formed and its SVD
computed in double precision, so the measured sigma_min has an absolute error of about
eps |A(lam)| <= eps scale, and a measured eta below eps certifies nothing below eps. The
``@example`` below (found by hypothesis, kappa 2.2e11) shows it: every point within 1e-6
relative of its lowest eigenvalue (refined to ~1e-11 with long-double residuals)
measures eta = 1e-18 to 1e-17, and the dense eigenvalue measured 1.8e-19, so the old
bound was 8e-8 while dense and fast were 1.5e-7 and 3e-8 from that eigenvalue (both
well inside kappa eps = 5e-5) and 1.3e-7 apart. The old bound also left out the fast
side's own backward error.
Thermal eigenvalues, reduced vs dense Eq. 8, are compared at 1e-8 relative, the dense
ones refined by Newton on the dense pencil (F, E) of Eq. 8 first (a change made with
this argument): QZ is backward stable for the equilibrated pencil only, so a dense
thermal eigenvalue is off by up to kappa eps, kappa its normwise condition number on
that pencil. On the ``@example`` of that test (three thermal modes within 0.08 rad/s
at 737 rad/s, kappa 1e10) the dense one was 1.3e-8 from the eigenvalue refined with
long-double residuals, the reduced 9e-16; three Newton steps on the unscaled pencil,
whose residual is accurate entry by entry, bring the dense one to 2e-15. The second
``@example`` (h = 1e-200: the three modes equal to round-off) made the reduced solver raise
"two thermal modes converged to the same eigenvalue" (tests/test_thermal_clusters.py).

Runtime: ``SPIRALWATCH_PROPERTY_EXAMPLES`` examples per property (default 12, about
30 s in all on a free core); no shrinking (a failure prints the machine drawn as it
is); ``derandomize`` under CI so a CI run is reproducible.
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from machinegen import Picker, draw_params, machine_toml

from model import load_machine
from model.campbell import _dense_eigs, modes
from model.thermal import MECHANISMS, augmented_matrices, shared_heat_ratio, thermal_modes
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
EPS = np.finfo(float).eps  # resolution of a backward error measured by Quadratic (module docstring)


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
    eigenvalue, to within what the two backward errors allow (first-order bound
    kappa * backward error; Tisseur 2000), each at least the measurement's resolution eps."""
    berr_fast, kappa = quad.backward_error_and_condition(fast)
    berr_dense, _ = quad.backward_error_and_condition(dense)
    assert berr_fast < 1e-13, (fast, berr_fast)
    rel = abs(fast - dense) / abs(fast)
    bound = 2 * kappa * (max(berr_fast, EPS) + max(berr_dense, EPS))  # module docstring: why eps
    assert rel < max(RTOL, bound), (fast, dense, rel, kappa, berr_fast, berr_dense)


# kappa 2.2e11 (two pedestal bearings 4 mm apart near the end of a 0.2 m shaft): failed the
# earlier bound 2 kappa eta_dense, see the module docstring
ILL_CONDITIONED = {
    "sections": [(0.2, 0.259, 0.0, 1)], "max_element_length": 0.1,
    "bearings": [
        {"name": "B0", "z": 0.0, "speeds_rpm": [0.6, 100.6],
         "coeffs": {"kxx": 1e7, "kyy": 1e7, "kxy": 0.0, "kyx": 0.0, "cxx": 100.00000000000001,
                    "cyy": 50.00000000000001, "cxy": 0.0, "cyx": 0.0},
         "factors": {k: [0.6, 0.6] for k in ("kyy", "cxx", "cyy", "cxy", "cyx")},
         "pedestal": (100.0, 1e7, 11883649.51263494, 1897.3665961010274, 0.0)},
        {"name": "B1", "z": 0.004,
         "coeffs": {"kxx": 1e7, "kyy": 7185743.790371482, "kxy": 386130.70176228177, "kyx": 0.0,
                    "cxx": 100.00000000000001, "cyy": 110.31202748385526, "cxy": 0.0, "cyx": 0.0},
         "pedestal": (100.0, 1e7, 5e6, 1897.3665961010274, 0.0)}],
    "seals": [], "disks": [],
    "hotspots": [{"z0": 0.0, "z1": 0.02, "diameter": 0.05, "reference": "seat", "housing": "B0"}],
}


@SETTINGS
@given(params=machines(), speed=st.floats(0.0, 1000.0))
@example(params=ILL_CONDITIONED, speed=0.5)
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


def _refined_on_pencil(F, E, lam, maxit=8):
    """The eigenvalue of F x = lam E x near ``lam`` by Newton with c^H x = 1 (Ruhe 1973),
    from one inverse-iteration vector; a step below 1e-12 |lam| leaves ~1e-24 / gap.
    F - lam E exactly singular (h = 0: lam = -q + iW exactly) means lam is one already."""
    try:
        x = np.linalg.solve(F - lam * E, E @ np.ones(len(F)))
        c = x / np.vdot(x, x)
        for _ in range(maxit):
            z = np.linalg.solve(F - lam * E, E @ x)
            step = np.vdot(c, x) / np.vdot(c, z)
            lam, x = lam + step, z / np.vdot(c, z)
            if abs(step) <= 1e-12 * abs(lam):
                return lam
    except np.linalg.LinAlgError:
        return lam
    raise AssertionError(f"Newton on the dense pencil did not converge from {lam}")


# three thermal modes within 0.08 rad/s at 737 rad/s (kappa 1e10 on the equilibrated pencil):
# the dense eigenvalue was 1.3e-8 off, see the module docstring
THERMAL_CLUSTER = {
    "sections": [(0.692, 0.6, 0.0, 5)], "max_element_length": 0.11533333333333333,
    "bearings": [
        {"name": "B0", "z": 0.0, "speeds_rpm": [997.8, 1516.2, 2197.2],
         "coeffs": {"kxx": 31025874.57613902, "kyy": 42973326.333560966, "kxy": 0.0, "kyx": 0.0,
                    "cxx": 6812.182282754606, "cyy": 13518.441670022625, "cxy": 0.0, "cyx": 0.0},
         "factors": {"kxx": [0.869046172846842, 1.4, 1.3999999999999997],
                     "kxy": [1.3444553703391655, 1.1, 0.7250650325983367],
                     "kyx": [0.7160132561497143, 0.9666773037210497, 0.99999],
                     "cxx": [1.4, 0.99999, 1.3204852723554446],
                     "cyy": [0.7200262055321938, 1.1183397035492466, 0.6720324178379224],
                     "cxy": [1.3999999999999997, 0.7863366276454915, 0.9471169675016677],
                     "cyx": [1.1854707891133134, 1.1537370819945942, 1.3491359374612693]},
         "pedestal": (765.4571718331744, 31025874.57613902, 54582872.24710554, 9246.422094200967, 0.0)},
        {"name": "B1", "z": 0.217,
         "coeffs": {"kxx": 938977085.8787959, "kyy": 1980221692.159207, "kxy": 8.079324521675316e-123,
                    "kyx": -1.4193844871838447e-124, "cxx": 9389.770858787959, "cyy": 17077.091239595946,
                    "cxy": -938.9770858787958, "cyx": 0.0},
         "pedestal": (2578.8057394471807, 1294687669.5991518, 2037064797.289867, 109633.44733863675, 0.0)}],
    "seals": [],
    "disks": [(0.0, 12.0, 7.8673526666046, 92.79524209684993), (0.026, 71.06915826357621, 42.70938451777763,
                                                               3.768442041465981)],
    "hotspots": [{"z0": 0.0, "z1": 0.02, "diameter": 0.24472116488919615, "reference": "seat"},
                 {"z0": 0.298, "z1": 0.318, "diameter": 0.24728077658824688, "reference": "bearings"},
                 {"z0": 0.035, "z1": 0.127, "diameter": 0.5, "reference": "bearings", "housing": "B1"}],
}


@SETTINGS
@given(params=machines(), speed=st.floats(50.0, 1000.0), mech=st.sampled_from(tuple(MECHANISMS)),
       h=st.floats(0.0, 5.0), q=st.floats(1e-4, 1e-2))
@example(params=THERMAL_CLUSTER, speed=737.408329351704, mech="acceleration", h=1 / 3, q=0.009821130881505151)
@example(params=THERMAL_CLUSTER, speed=737.408329351704, mech="velocity", h=1e-200, q=0.009821130881505151)
def test_thermal_reduced_equal_dense(tmp_path_factory, params, speed, mech, h, q):
    system = _system(tmp_path_factory, params)
    inputs = shared_heat_ratio(system, speed, mech, h, q)
    fast = thermal_modes(system, speed, inputs, "reduced")
    dense = thermal_modes(system, speed, inputs, "dense")
    F, E = augmented_matrices(system, speed, inputs)
    refined = [_refined_on_pencil(F, E, lam) for lam in dense.eigenvalues]
    a, b = np.sort_complex(fast.eigenvalues), np.sort_complex(refined)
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
