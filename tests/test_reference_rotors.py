"""ROSS fixtures: modal results, hot-spot deflections, thermal eigenvalues, thresholds.

References were computed with ROSS 2.3.0's own matrices and an independent dense
implementation of THEORY.md sections 3-6 (see tests/data/README.md). Tolerances are the
issue's: frequencies 0.1 %, damping 0.002 absolute, thermal eigenvalues 1e-6 rad/s from
the matrices, thresholds 1 % from the ROSS files.
"""

import numpy as np
import pytest
from conftest import DATA, reference

from model.campbell import modes
from model.stability import stability_chart
from model.thermal import shared_heat_ratio, thermal_modes

MODAL_CASES = [("two_disk", "ross"), ("two_disk", "matrices"), ("overhung_sr", "ross"),
               ("overhung_sr", "matrices"), ("compressor", "ross")]


@pytest.mark.parametrize("name,source", MODAL_CASES)
def test_damped_modes_match_ross(systems, name, source):
    system = systems(name, source)
    for case in reference(name)["modal"]:
        got = modes(system, case["speed_rad_s"], 8)
        np.testing.assert_allclose(got.wd_hz, case["wd_hz"], rtol=1e-3)
        np.testing.assert_allclose(got.damping_ratio, case["damping_ratio"], atol=2e-3)


@pytest.mark.parametrize("name", ["two_disk", "compressor"])
def test_dense_and_sparse_modal_agree(systems, name):
    system = systems(name, "ross")
    W = 600.0
    a, b = modes(system, W, 8, "dense"), modes(system, W, 8, "sparse")
    # the dense QZ on the unscaled pencil (stiffness 1e8 N/m against kg) loses about
    # seven digits on the compressor; shift-invert keeps more
    np.testing.assert_allclose(a.wd_rad_s, b.wd_rad_s, rtol=1e-6)
    np.testing.assert_allclose(a.damping_ratio, b.damping_ratio, atol=1e-7)


@pytest.mark.parametrize("name", ["two_disk", "overhung_sr"])
def test_assembled_matrices_equal_ross_matrices(systems, name):
    ours, theirs = systems(name, "ross"), np.load(DATA / f"{name}.matrices.npz")
    for key, mat in (("M", ours.M), ("G", ours.G), ("K_R", ours.K_R)):
        ref = theirs[key]
        assert np.abs(mat.toarray() - ref).max() <= 1e-12 * np.abs(ref).max(), key
    for i, W in enumerate(theirs["speeds_rad_s"]):
        _, D, K = ours.matrices(W)
        np.testing.assert_allclose(K.toarray(), theirs[f"K_{i}"], atol=1e-9 * np.abs(theirs[f"K_{i}"]).max())
        np.testing.assert_allclose(D.toarray(), theirs[f"D_{i}"], atol=1e-9 * max(1.0, np.abs(theirs[f"D_{i}"]).max()))


@pytest.mark.parametrize("name", ["two_disk", "overhung_sr"])
def test_thermal_load_and_deflection_per_kelvin(systems, name):
    ours, theirs = systems(name, "ross"), np.load(DATA / f"{name}.matrices.npz")
    ref = reference(name)["hotspot_um_per_K"]
    for hs in ours.hotspots:
        np.testing.assert_allclose(hs.um_per_K, ref[hs.name], rtol=1e-9)
        # T may differ by a rigid-body part; the thermal load K_R T may not
        load, ref_load = ours.K_R @ hs.T, theirs["K_R"] @ theirs[f"T_{hs.name}"]
        assert np.abs(load - ref_load).max() <= 1e-9 * np.abs(ref_load).max()


def _eig_errors(system, name, method):
    errs = []
    for e in reference(name)["eig"]:
        W = e["speed_rad_s"]
        got = thermal_modes(system, W, shared_heat_ratio(system, W, e["mechanism"], e["h"], 1e-3), method)
        shift = got.eigenvalues - 1j * W
        errs.append(np.min(np.abs(shift - (e["alpha_per_s"] + 1j * e["nu_minus_W_rad_s"]))))
    return np.array(errs)


@pytest.mark.parametrize("name", ["two_disk", "overhung_sr"])
@pytest.mark.parametrize("source", ["ross", "matrices"])
def test_thermal_eigenvalues_reduced(systems, name, source):
    assert _eig_errors(systems(name, source), name, "reduced").max() < 1e-6


@pytest.mark.parametrize("name", ["two_disk", "overhung_sr"])
def test_thermal_eigenvalues_dense_reference(systems, name):
    assert _eig_errors(systems(name, "matrices"), name, "dense").max() < 1e-6


def test_each_reference_mode_found_once(systems):
    """Every reference entry at one (speed, mechanism, h) is matched by a distinct mode."""
    system = systems("overhung_sr", "matrices")
    groups = {}
    for e in reference("overhung_sr")["eig"]:
        groups.setdefault((e["speed_rad_s"], e["mechanism"], e["h"]), []).append(e)
    for (W, mech, h), entries in groups.items():
        got = thermal_modes(system, W, shared_heat_ratio(system, W, mech, h, 1e-3)).eigenvalues - 1j * W
        want = np.array([e["alpha_per_s"] + 1j * e["nu_minus_W_rad_s"] for e in entries])
        assert len(got) == len(want)
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(want), atol=1e-6)


@pytest.mark.parametrize("name", ["two_disk", "overhung_sr"])
@pytest.mark.parametrize("source,rtol", [("ross", 1e-2), ("matrices", 1e-6)])
def test_stability_thresholds(systems, name, source, rtol):
    system = systems(name, source)
    ref = reference(name)["threshold"]
    speeds = sorted({t["speed_rad_s"] for t in ref})
    chart = stability_chart(system, speeds, q=reference(name)["q_per_s"])
    for t in ref:
        got = chart.h_star[chart.mechanisms.index(t["mechanism"]), speeds.index(t["speed_rad_s"]), t["mode"]]
        if t["h_star"] is None:
            assert np.isnan(got), t
        else:
            assert got == pytest.approx(t["h_star"], rel=rtol), t


def test_mode_loop_gains_predict_thresholds_with_two_hot_spots(systems):
    """h* ~ 1 / Re G_k per thermal mode (quasi-static) for two hot spots at once."""
    system = systems("overhung_sr", "matrices")
    W = 500.0
    chart = stability_chart(system, [W], ["displacement"])
    modes = thermal_modes(system, W, shared_heat_ratio(system, W, "displacement", 0.1))
    predicted = np.sort([1 / g.real for g in modes.loop_gain if g.real > 0])
    exact = np.sort(chart.h_star[0, 0][np.isfinite(chart.h_star[0, 0])])
    np.testing.assert_allclose(predicted, exact, rtol=0.02)
