"""Campbell diagram: tracking through crossings, whirl labels, critical speeds."""

import numpy as np
import pytest
from test_elements import friswell_rotor

from model.campbell import Modes, campbell, modes, track_modes
from model.errors import ModelError
from model.rotor import assemble


def _fake(speed, wd, shapes):
    n = len(wd)
    wd = np.asarray(wd, float)
    return Modes(speed_rad_s=speed, eigenvalues=-0.01 * wd + 1j * wd, wd_rad_s=wd, wn_rad_s=wd,
                 damping_ratio=np.full(n, 0.01), whirl=("forward",) * n, forward_fraction=np.ones(n),
                 horizontal_fraction=np.full(n, 0.5), shapes=np.asarray(shapes, complex))


def test_tracking_follows_shapes_through_a_crossing():
    a, b = np.array([1, 0, 0, 0.0]), np.array([0, 1, 0, 0.0])
    # mode A rises, mode B falls; sorted by frequency they swap at the third speed
    seq = [_fake(0, [10, 12], [a, b]), _fake(1, [10.8, 11.2], [a, b]), _fake(2, [11.1, 11.6], [b, a]),
           _fake(3, [10.5, 12.4], [b, a])]
    perm = track_modes(seq)
    assert perm[:, 0].tolist() == [0, 0, 1, 1]
    assert perm[:, 1].tolist() == [1, 1, 0, 0]


@pytest.fixture(scope="module")
def friswell():
    return assemble(friswell_rotor(0.8e6))


def test_campbell_branches_split_forward_up_backward_down(friswell):
    speeds = np.linspace(0, 6000, 13) * np.pi / 30
    c = campbell(friswell, speeds, 6, method="dense")
    # second pair (disk gyroscopics strong): forward rises, backward falls with speed
    fw = [j for j in range(6) if c.whirl[-1, j] == "forward"]
    bw = [j for j in range(6) if c.whirl[-1, j] == "backward"]
    assert len(fw) == 3 and len(bw) == 3
    for j in fw[1:]:
        assert c.wd_rad_s[-1, j] > c.wd_rad_s[1, j]
    for j in bw[1:]:
        assert c.wd_rad_s[-1, j] < c.wd_rad_s[1, j]
    assert np.all(np.diff(c.wd_rad_s[:, fw[-1]]) > 0)  # tracked, never jumps between branches


def test_critical_speeds_are_intersections_with_1x(friswell):
    speeds = np.linspace(100, 3000, 59) * np.pi / 30
    c = campbell(friswell, speeds, 4, method="dense")
    assert len(c.critical_speeds) >= 2
    for cs in c.critical_speeds[:2]:
        W = cs["speed_rad_s"]
        wd = modes(friswell, W, 4, "dense").wd_rad_s
        assert np.min(np.abs(wd - W)) < 1e-3 * W


def test_campbell_rejects_unsorted_speeds(friswell):
    with pytest.raises(ModelError, match="increasing"):
        campbell(friswell, [10.0, 5.0])


def test_projected_keeps_a_mode_whose_estimate_lies_above_the_kth():
    """tests/data/close_modes.toml at 934 rad/s: the 6th mode (-4.455 + 210.230i) has a
    projected estimate of 218.6 rad/s, above the 7th mode's (211.8); the projected solver
    must still return the same six lowest modes as the dense reference."""
    from pathlib import Path

    from model import load_machine

    system = load_machine(Path(__file__).parent / "data" / "close_modes.toml")
    dense = modes(system, 934.2345986833449, 6, "dense")
    fast = modes(system, 934.2345986833449, 6, "projected")
    assert fast.diagnostics["method"] == "projected"
    assert np.max(np.abs(fast.eigenvalues - dense.eigenvalues) / np.abs(dense.eigenvalues)) < 1e-9
