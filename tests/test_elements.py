"""Element matrices and assembly against published numbers and closed forms."""

import numpy as np
import pytest

from model.campbell import modes
from model.elements import shaft_elements
from model.rotor import Bearing, Disk, Material, Rotor, ShaftSegment, assemble

STEEL = Material("steel", 211e9, 81.2e9, 7810.0)


def friswell_rotor(ky, n_el=6):
    """Friswell et al. (2010) examples 5.9.1 / 5.9.2: 1.5 m shaft, two disks, end bearings."""

    def disk(node, D, d=0.05, w=0.07):
        m = STEEL.rho * np.pi / 4 * (D**2 - d**2) * w
        Ip = m / 8 * (D**2 + d**2)
        return Disk(node, m, Ip / 2 + m * w**2 / 12, Ip)

    L = 1.5 / n_el
    shaft = tuple(ShaftSegment(i, L, 0, 0.05, 0, 0.05, STEEL) for i in range(n_el))
    bearings = tuple(Bearing(t, n, (0.0,), {"kxx": [1e6], "kyy": [ky]}) for t, n in (("A", 0), ("B", n_el)))
    return Rotor("friswell", tuple(np.linspace(0, 1.5, n_el + 1)), shaft,
                 (disk(n_el // 3, 0.28), disk(2 * n_el // 3, 0.35)), bearings)


@pytest.mark.parametrize(
    "ky,rpm,expected",
    [
        (1e6, 0, [86.66, 86.66, 274.31, 274.31, 716.78, 716.78]),
        (1e6, 4000, [85.39, 87.80, 251.78, 294.71, 600.18, 827.08]),
        (0.8e6, 0, [82.65, 86.66, 254.52, 274.31, 679.49, 716.79]),
        (0.8e6, 4000, [82.33, 86.86, 239.64, 287.25, 583.49, 806.89]),
    ],
)
def test_friswell_examples_5_9_1_and_5_9_2(ky, rpm, expected):
    got = modes(assemble(friswell_rotor(ky)), rpm * np.pi / 30, 6, "dense")
    np.testing.assert_allclose(got.wd_rad_s, expected, rtol=1e-3)


def test_friswell_whirl_directions_at_4000_rpm():
    got = modes(assemble(friswell_rotor(1e6)), 4000 * np.pi / 30, 6, "dense")
    assert got.whirl == ("backward", "forward") * 3


def test_pinned_euler_bernoulli_beam_closed_form():
    """Slender pinned-pinned beam: wn = (n pi / L)^2 sqrt(E I / (rho A)) at rest."""
    L, d, n_el = 2.0, 0.02, 40
    shaft = tuple(ShaftSegment(i, L / n_el, 0, d, 0, d, STEEL, shear=False, rotary_inertia=False,
                               gyroscopic=False) for i in range(n_el))
    stiff = {"kxx": [1e14], "kyy": [1e14]}
    rotor = Rotor("beam", tuple(np.linspace(0, L, n_el + 1)), shaft, (),
                  (Bearing("A", 0, (0.0,), stiff), Bearing("B", n_el, (0.0,), stiff)))
    got = modes(assemble(rotor), 0.0, 6, "dense").wd_rad_s[::2]
    A, I = np.pi * d**2 / 4, np.pi * d**4 / 64
    exact = (np.arange(1, 4) * np.pi / L) ** 2 * np.sqrt(STEEL.E * I / (STEEL.rho * A))
    np.testing.assert_allclose(got, exact, rtol=1e-4)


def test_tapered_element_converges_to_fine_stepped_mesh():
    """One tapered element per span vs many short uniform elements of the local diameter."""
    def rotor(n_el, tapered):
        L, zs = 1.2, np.linspace(0, 1.2, n_el + 1)
        od = lambda z: 0.12 - 0.06 * z / L  # noqa: E731
        segs = []
        for i in range(n_el):
            a, b = od(zs[i]), od(zs[i + 1])
            if not tapered:
                a = b = od(0.5 * (zs[i] + zs[i + 1]))
            segs.append(ShaftSegment(i, L / n_el, 0.02, a, 0.02, b, STEEL))
        brg = {"kxx": [5e7], "kyy": [5e7]}
        return assemble(Rotor("t", tuple(zs), tuple(segs), (),
                              (Bearing("A", 0, (0.0,), brg), Bearing("B", n_el, (0.0,), brg))))
    ref = modes(rotor(400, False), 0.0, 4, "sparse").wd_rad_s
    tap = modes(rotor(12, True), 0.0, 4, "dense").wd_rad_s
    step = modes(rotor(12, False), 0.0, 4, "dense").wd_rad_s
    assert np.max(np.abs(tap / ref - 1)) < 2e-3
    assert np.max(np.abs(tap / ref - 1)) < np.max(np.abs(step / ref - 1))


def test_uniform_element_is_symmetric_and_gyroscopic_skew():
    K, M, G = shaft_elements(0.3, 0.05, 0.2, 0.05, 0.2, 2e11, 8e10, 7800)
    np.testing.assert_allclose(K[0], K[0].T, atol=1e-6 * np.abs(K).max())
    np.testing.assert_allclose(M[0], M[0].T, atol=1e-12)
    np.testing.assert_allclose(G[0], -G[0].T, atol=1e-15)
    # rigid translation stores no strain energy; total mass is rho A L
    rigid = np.array([1, 0, 0, 0, 1, 0, 0, 0.0])
    assert abs(rigid @ K[0] @ rigid) < 1e-6 * np.abs(K).max()
    mass = 7800 * np.pi / 4 * (0.2**2 - 0.05**2) * 0.3
    assert rigid @ M[0] @ rigid == pytest.approx(mass, rel=1e-12)
