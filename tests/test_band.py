"""The banded layout covers every stored matrix entry (issue 14).

Equal neighbouring shaft elements cancel exactly in K (the x-beta coupling of the shared
node is +6EI/L^2 - 6EI/L^2 = 0), which leaves stored zeros in K0 and K_R. A layout built
from the values left them out, reverse Cuthill-McKee then placed them outside the band
and ``model chart``, ``eig`` and ``campbell`` died with IndexError on a valid
3-bearing machine on pedestals.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from machinegen import machine_toml
from model import load_machine
from model.campbell import modes
from model.system import RotorSystem, SpeedTable
from model.thermal import shared_heat_ratio, thermal_modes


def three_bearing_params(length=1.0, h=0.1, cross=0.0, where=(0.1, 0.6, 0.9), pedestal=True):
    """Uniform shaft on three bearings in pedestals (the family that crashed)."""
    bearings = []
    for i, f in enumerate(where):
        coeffs = {"kxx": 1e9, "kyy": 2e9, "kxy": cross * 1e9, "kyx": -cross * 1e9,
                  "cxx": 1e5, "cyy": 2e5, "cxy": 0.0, "cyx": 0.0}
        bearings.append({"name": f"B{i}", "z": f * length, "coeffs": coeffs,
                         "pedestal": (3000.0, 1e9, 2e9, 1e5, 1e5) if pedestal else None})
    return {"sections": [(length, 0.3, 0.0, 0)], "max_element_length": h, "bearings": bearings,
            "hotspots": [{"z0": 0.4 * length, "z1": 0.45 * length, "diameter": 0.3, "reference": "bearings"}]}


VARIANTS = [
    dict(h=0.1), dict(h=0.1, cross=0.1), dict(h=0.05), dict(h=0.2), dict(h=0.25, length=2.0),
    dict(h=0.1, where=(0.0, 0.5, 1.0)), dict(h=0.1, where=(0.0, 0.3, 0.8)), dict(h=0.1, pedestal=False),
    dict(h=0.5, length=6.0, where=(0.1, 0.6, 0.9)), dict(h=0.1, length=3.0, cross=0.1),
]


def _load(tmp_path, params):
    f = tmp_path / "m.toml"
    f.write_text(machine_toml(params))
    return load_machine(f), f


def assert_layout_covers(system: RotorSystem):
    perm, bw = system.band_layout()
    assert sorted(perm) == list(range(system.n))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    for name in ("M", "G", "K0", "C0", "K_R"):
        coo = getattr(system, name).tocoo()
        if coo.nnz:
            assert np.max(np.abs(inv[coo.row] - inv[coo.col])) <= bw, name
    for t in system.tables:
        d = inv[t.dofs][:, None] - inv[t.dofs][None, :]
        assert np.max(np.abs(d)) <= bw, t.name


def dense_dynamic_stiffness(system, W, lam):
    M, D, K = (a.toarray() for a in system.matrices(W))
    return lam**2 * M + lam * (D + W * system.G.toarray()) + K


@pytest.mark.parametrize("variant", VARIANTS, ids=[str(v) for v in VARIANTS])
def test_banded_solve_equals_dense_solve(tmp_path, variant):
    system, _ = _load(tmp_path, three_bearing_params(**variant))
    assert_layout_covers(system)
    rng = np.random.default_rng(0)
    W = 300.0
    for lam in (0.0, 50j, -3.0 + 800j):
        b = rng.standard_normal(system.n) + 1j * rng.standard_normal(system.n)
        x = system.dynamic_stiffness(W).solve(lam, b)
        A = dense_dynamic_stiffness(system, W, lam)
        # backward error of a stable LU: |A x - b| ~ n eps |A| |x|
        res = np.linalg.norm(A @ x - b) / (np.linalg.norm(A, 1) * np.linalg.norm(x))
        assert res < 1e-12


def test_the_machine_that_crashed_runs_every_analysis(tmp_path):
    system, _ = _load(tmp_path, three_bearing_params(h=0.1))
    W = 300.0
    dense = modes(system, W, 6, "dense")
    fast = modes(system, W, 6, "projected")
    np.testing.assert_allclose(fast.eigenvalues, dense.eigenvalues, rtol=1e-8)
    inputs = shared_heat_ratio(system, W, "velocity", 1.0)
    a = thermal_modes(system, W, inputs, "reduced")
    b = thermal_modes(system, W, inputs, "dense")
    np.testing.assert_allclose(a.eigenvalues, b.eigenvalues, rtol=1e-8)


@pytest.mark.parametrize("argv", [["model", "eig", "--method", "dense"], ["model", "eig"],
                                  ["model", "chart", "--speeds", "1000:3000:3"],
                                  ["model", "campbell", "--speeds", "0:3000:3"]])
def test_cli_on_the_machine_that_crashed(tmp_path, argv, capsys):
    from monitor.cli import main

    _, f = _load(tmp_path, three_bearing_params(h=0.1))
    assert main(argv[:2] + [str(f)] + argv[2:]) == 0
    assert "error" not in capsys.readouterr().err


def test_a_stored_zero_far_off_the_diagonal_gets_a_place_in_the_band():
    """A value-based layout of this chain ignores the stored zero at (0, n-1)."""
    n = 12
    chain = sp.diags([np.full(n - 1, -1.0), np.full(n, 2.0), np.full(n - 1, -1.0)], [-1, 0, 1]).tocoo()
    K = sp.csr_matrix((np.r_[chain.data, 0.0, 0.0], (np.r_[chain.row, 0, n - 1], np.r_[chain.col, n - 1, 0])),
                      shape=(n, n))  # (0, n-1) and (n-1, 0) stored, zero
    assert K.nnz == 3 * n - 2 + 2
    zero = sp.csr_matrix((n, n))
    tab = SpeedTable("t", np.array([2, 7]), np.array([0.0]), np.zeros((1, 2, 2)), np.zeros((1, 2, 2)))
    system = RotorSystem("chain", sp.identity(n, format="csr"), zero, K, K, zero, tables=(tab,))
    assert_layout_covers(system)
    x = system.dynamic_stiffness(0.0).solve(0.5, np.ones(n))
    A = dense_dynamic_stiffness(system, 0.0, 0.5)
    np.testing.assert_allclose(A @ x, np.ones(n), atol=1e-12)
