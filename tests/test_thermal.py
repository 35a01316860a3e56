"""Thermal eigenvalues: exact limits, the quasi-static closed form, Table 3 signs, and
the dense reference against the fast reduced solver on random rotors."""

import numpy as np
import pytest

from model.campbell import modes
from model.errors import MachineFileError, ModelError
from model.rotor import Bearing, Disk, HotSpotSeat, Material, Pedestal, Rotor, ShaftSegment, assemble
from model.stability import stability_chart
from model.thermal import HeatInput, ReducedProblem, loop_gains, shared_heat_ratio, thermal_modes

STEEL = Material("steel", 2.1e11, 8.1e10, 7850.0)


def jeffcott(c_bearing=3e3, n_el=10):
    """Shaft 1 m, d 50 mm, 40 kg disk at mid span, damped isotropic bearings."""
    L = 1.0 / n_el
    shaft = tuple(ShaftSegment(i, L, 0, 0.05, 0, 0.05, STEEL) for i in range(n_el))
    brg = {"kxx": [2e7], "kyy": [2e7], "cxx": [c_bearing], "cyy": [c_bearing]}
    return assemble(Rotor(
        "jeffcott", tuple(np.linspace(0, 1, n_el + 1)), shaft, (Disk(n_el // 2, 40.0, 0.2, 0.4),),
        (Bearing("A", 0, (0.0,), brg), Bearing("B", n_el, (0.0,), brg)),
        hotspots=(HotSpotSeat("disk", 0.4, 0.6, 0.05, 12e-6),),
    ))


@pytest.fixture(scope="module")
def jeff():
    system = jeffcott()
    crit = modes(system, 0.0, 2, "dense").wd_rad_s[0]
    return system, crit


@pytest.mark.parametrize("method", ["reduced", "dense"])
def test_p_zero_gives_exactly_minus_q_plus_iW(jeff, method):
    system, crit = jeff
    W, q = 0.8 * crit, 2.5e-3
    got = thermal_modes(system, W, shared_heat_ratio(system, W, "velocity", 0.0, q), method)
    assert abs(got.eigenvalues[0] - (-q + 1j * W)) < 1e-9


@pytest.mark.parametrize("mechanism", ["displacement", "velocity", "acceleration"])
def test_small_p_matches_first_order_perturbation_to_second_order(jeff, mechanism):
    """lam = -q + iW + p W lam0^k g(lam0) + O(p^2), lam0 = -q + iW (exact first order)."""
    system, crit = jeff
    W, q = 0.7 * crit, 1e-3
    k = ["displacement", "velocity", "acceleration"].index(mechanism)
    lam0 = -q + 1j * W
    E = ReducedProblem(system, W).E(lam0, derivative=False)[0]
    g = 0.5 * np.array([1, 1j]) @ E @ np.array([1, -1j])
    errs = []
    for h in (0.02, 0.04):
        p = h * q / W ** (k + 1)
        lam = thermal_modes(system, W, shared_heat_ratio(system, W, mechanism, h, q)).eigenvalues[0]
        errs.append(abs(lam - (lam0 + p * W * lam0**k * g)))
    assert 3.5 < errs[1] / errs[0] < 4.5  # doubling p quadruples the error: O(p^2)


@pytest.mark.parametrize("mechanism", ["displacement", "velocity", "acceleration"])
def test_quasi_static_closed_form_is_close_for_small_q(jeff, mechanism):
    """lam - iW ~ q (-1 + h G_k) with G_k from H(iW); relative error of order q / |rotor pole|."""
    system, crit = jeff
    W, q, h = 0.7 * crit, 1e-4, 0.5
    G = loop_gains(system, W, mechanism)["disk"]
    modes = thermal_modes(system, W, shared_heat_ratio(system, W, mechanism, h, q))
    lam = modes.eigenvalues[0]
    assert abs((lam - 1j * W) - q * (-1 + h * G)) < 1e-3 * q * abs(h * G)
    assert modes.loop_gain[0] == pytest.approx(G, rel=1e-9)  # one hot spot: the same G_k


# THEORY.md section 6 / Eckert et al. Table 3 (Jeffcott-like rotor, hot spot at the disk)
TABLE3 = {
    # (below critical?, mechanism): (direction, can grow)
    (True, "displacement"): ("backward", True),
    (True, "velocity"): ("forward", True),
    (True, "acceleration"): ("forward", False),
    (False, "displacement"): ("backward", False),
    (False, "velocity"): ("backward", True),
    (False, "acceleration"): ("forward", True),
}


@pytest.mark.parametrize("below,mechanism", list(TABLE3))
def test_table3_signs(jeff, below, mechanism):
    system, crit = jeff
    W = (0.75 if below else 1.3) * crit
    direction, can_grow = TABLE3[(below, mechanism)]
    G = loop_gains(system, W, mechanism)["disk"]
    assert (G.real > 0) == can_grow
    h = 3.0 / G.real if can_grow else 5.0
    got = thermal_modes(system, W, shared_heat_ratio(system, W, mechanism, h, 1e-3))
    assert got.direction[0] == direction
    assert (got.alpha_per_s[0] > 0) == can_grow
    chart = stability_chart(system, [W], [mechanism])
    h_star = chart.h_star[0, 0, 0]
    if can_grow:
        assert h_star == pytest.approx(1 / G.real, rel=0.05)
        assert (chart.omega_rad_s[0, 0, 0] > 0) == (direction == "forward")
    else:
        assert np.isnan(h_star)


def test_threshold_is_where_growth_changes_sign(jeff):
    system, crit = jeff
    W = 0.9 * crit
    h_star = stability_chart(system, [W], ["velocity"]).h_star[0, 0, 0]
    below = thermal_modes(system, W, shared_heat_ratio(system, W, "velocity", 0.999 * h_star)).alpha_per_s[0]
    above = thermal_modes(system, W, shared_heat_ratio(system, W, "velocity", 1.001 * h_star)).alpha_per_s[0]
    assert below < 0 < above


def random_rotor(rng):
    n_el = int(rng.integers(6, 14))
    lengths = rng.uniform(0.1, 0.4, n_el)
    z = np.concatenate([[0], np.cumsum(lengths)])
    shaft = []
    for i in range(n_el):
        od_l, od_r = rng.uniform(0.06, 0.2, 2)
        if rng.random() < 0.5:
            od_r = od_l
        idd = rng.uniform(0, 0.4) * min(od_l, od_r) if rng.random() < 0.4 else 0.0
        shaft.append(ShaftSegment(i, lengths[i], idd, od_l, idd, od_r, STEEL))
    nb = int(rng.integers(2, 4))
    nodes = sorted(rng.choice(np.arange(n_el + 1), nb, replace=False))
    speeds = (0.0, 400.0, 800.0)
    bearings = []
    for j, nd in enumerate(nodes):
        kxx = rng.uniform(1e7, 1e9)
        co = {
            "kxx": kxx * np.array([1, 1.1, 1.2]), "kyy": kxx * rng.uniform(1, 3) * np.array([1, 1.05, 1.1]),
            "kxy": kxx * rng.uniform(0, 0.3) * np.array([0, 0.5, 1]), "kyx": -kxx * rng.uniform(0, 0.3) * np.array([0, 0.5, 1]),
            "cxx": np.full(3, rng.uniform(1e3, 1e5)), "cyy": np.full(3, rng.uniform(1e3, 1e5)),
        }
        ped = Pedestal(*rng.uniform(50, 500, 2), *rng.uniform(1e8, 1e9, 2), *rng.uniform(1e3, 1e5, 2)) if rng.random() < 0.5 else None
        bearings.append(Bearing(f"B{j}", int(nd), speeds, co, ped))
    disks = tuple(Disk(int(rng.integers(0, n_el + 1)), rng.uniform(5, 80), rng.uniform(0.05, 1), rng.uniform(0.1, 2))
                  for _ in range(int(rng.integers(0, 3))))
    seats = []
    for k in range(int(rng.integers(1, 3))):
        i0 = int(rng.integers(0, n_el - 1))
        seats.append(HotSpotSeat(f"H{k}", float(z[i0]), float(z[i0 + 2]), rng.uniform(0.05, 0.25), 12e-6,
                                 node=i0 + 1, reference="seat"))
    return assemble(Rotor("random", tuple(z), tuple(shaft), disks, tuple(bearings), tuple(seats)))


@pytest.mark.parametrize("seed", range(12))
def test_dense_and_reduced_agree_on_random_rotors(seed):
    rng = np.random.default_rng(seed)
    system = random_rotor(rng)
    W = rng.uniform(100, 700)
    mechs = ["displacement", "velocity", "acceleration"]
    inputs = tuple(
        HeatInput(hs.name, mechs[int(rng.integers(3))], q, 0.0)
        for hs, q in zip(system.hotspots, rng.uniform(5e-4, 5e-3, len(system.hotspots)))
    )
    inputs = tuple(
        HeatInput(h.hotspot, h.mechanism, h.q, rng.uniform(0.1, 5) * h.q / W ** (1 + "dva".index(h.mechanism[0])))
        for h in inputs
    )
    a = thermal_modes(system, W, inputs, "reduced")
    b = thermal_modes(system, W, inputs, "dense")
    np.testing.assert_allclose(np.sort_complex(a.eigenvalues), np.sort_complex(b.eigenvalues), atol=1e-6)
    assert b.diagnostics["min_thermal_participation"] > 0.5 > b.diagnostics["max_other_participation"]


def test_relative_motion_hot_spot_uses_housing():
    rng = np.random.default_rng(3)
    base = random_rotor(rng)
    assert base.n > 0
    L = 0.2
    shaft = tuple(ShaftSegment(i, L, 0, 0.1, 0, 0.1, STEEL) for i in range(6))
    ped = Pedestal(200, 200, 2e8, 3e8, 2e4, 2e4)
    brg = {"kxx": [5e8], "kyy": [8e8], "cxx": [2e4], "cyy": [3e4]}
    rotor = lambda motion: Rotor("ped", tuple(np.linspace(0, 1.2, 7)), shaft, (Disk(3, 30, 0.3, 0.6),),  # noqa: E731
                                 (Bearing("A", 0, (0.0,), brg, ped), Bearing("B", 6, (0.0,), brg, ped)),
                                 (HotSpotSeat("J", 0.0, 0.4, 0.1, 12e-6, reference="seat", motion=motion, housing="A"),))
    rel, ab = assemble(rotor("relative")), assemble(rotor("absolute"))
    hs = rel.hotspot("J")
    assert hs.S[0, hs.node * 4] == 1 and hs.S[0].sum() == 0  # shaft minus housing
    W = 300.0
    inp = shared_heat_ratio(rel, W, "displacement", 2.0)
    a, b = thermal_modes(rel, W, inp), thermal_modes(ab, W, inp)
    c = thermal_modes(rel, W, inp, "dense")
    assert abs(a.eigenvalues[0] - b.eigenvalues[0]) > 1e-9
    assert abs(a.eigenvalues[0] - c.eigenvalues[0]) < 1e-6


def test_missing_reference_is_an_error_not_a_guess():
    shaft = tuple(ShaftSegment(i, 0.2, 0, 0.1, 0, 0.1, STEEL) for i in range(5))
    brg = {"kxx": [1e8], "kyy": [1e8]}
    rotor = Rotor("two", tuple(np.linspace(0, 1, 6)), shaft, (),
                  (Bearing("A", 0, (0.0,), brg), Bearing("B", 5, (0.0,), brg)),
                  (HotSpotSeat("J", 0.0, 0.4, 0.1, 12e-6),))
    with pytest.raises(MachineFileError, match="reference"):
        assemble(rotor)


def test_bad_heat_inputs_are_named(jeff):
    system, _ = jeff
    with pytest.raises(ModelError, match="unknown hot spot 'nope'"):
        thermal_modes(system, 100.0, (HeatInput("nope", "velocity", 1e-3, 0.0),))
    with pytest.raises(ModelError, match="q=-1"):
        thermal_modes(system, 100.0, (HeatInput("disk", "velocity", -1, 0.0),))
    with pytest.raises(ModelError, match="mechanism 'heat'"):
        shared_heat_ratio(system, 100.0, "heat", 1.0)
    with pytest.raises(ModelError, match="speed=0"):
        thermal_modes(system, 0.0, shared_heat_ratio(system, 100.0, "velocity", 1.0))


def test_one_direction_rule():
    from model.thermal import DIRECTION_RTOL, spiral_direction

    W = 377.0
    assert spiral_direction(0.0, W) == "none"
    assert spiral_direction(0.5 * DIRECTION_RTOL * W, W) == "none"
    assert spiral_direction(2 * DIRECTION_RTOL * W, W) == "forward"
    assert spiral_direction(-2 * DIRECTION_RTOL * W, W) == "backward"
    assert spiral_direction(-0.5 * DIRECTION_RTOL, 0.1) == "none"  # max(1, W) below 1 rad/s


def test_pedestal_dofs_sit_next_to_their_bearing_node_and_reduced_equals_dense():
    """band_layout ("attach" order) keeps a pedestal rotor at the element's half-bandwidth 9
    (RCM and the natural order are wider on it), covers every stored entry, and the reduced
    solver on that order gives the dense reference's thermal eigenvalues."""
    from model import load_machine
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    system = load_machine("demo_sr")
    assert system.n > system.rotor_dofs  # pedestal DOFs after the rotor DOFs
    perm, bw = system.band_layout()
    coo = system.sparsity_pattern().tocoo()
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    assert sorted(perm) == list(range(system.n)) and np.max(np.abs(inv[coo.row] - inv[coo.col])) == bw == 9
    rcm = np.asarray(reverse_cuthill_mckee(system.sparsity_pattern(), symmetric_mode=True))
    inv[rcm] = np.arange(len(rcm))
    assert min(np.max(np.abs(coo.row - coo.col)), np.max(np.abs(inv[coo.row] - inv[coo.col]))) > bw
    W = 3600 * np.pi / 30
    inputs = shared_heat_ratio(system, W, "velocity", 2.0, 1e-3)
    a = thermal_modes(system, W, inputs, "reduced")
    b = thermal_modes(system, W, inputs, "dense")
    np.testing.assert_allclose(np.sort_complex(a.eigenvalues), np.sort_complex(b.eigenvalues), rtol=0, atol=1e-9 * W)


def test_dense_reference_refuses_huge_pencils():
    """The O(N^3) dense solvers name the pencil size and the bound instead of running for
    hours (jeffcott with 600 elements: 2 x 2404 rotor states); the reduced solver still runs."""
    from model.system import MAX_DENSE_ORDER

    system = jeffcott(n_el=600)
    W = 300.0
    inputs = shared_heat_ratio(system, W, "velocity", 1.0, 1e-3)
    assert 2 * system.n > MAX_DENSE_ORDER
    with pytest.raises(ModelError, match=rf"{2 * system.n + 2}-state pencil .*'jeffcott'.*the {MAX_DENSE_ORDER} it accepts.*method='reduced'"):
        thermal_modes(system, W, inputs, method="dense")
    with pytest.raises(ModelError, match=rf"{2 * system.n}-state pencil .*method='projected'"):
        modes(system, W, 4, "dense")
    assert thermal_modes(system, W, inputs).eigenvalues.size == 1
