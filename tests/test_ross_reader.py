"""Reading ROSS rotor files without ROSS: structure and clear errors."""

import pytest
from conftest import DATA

from model import load_machine
from model.errors import MachineFileError
from model.ross import read_ross


def test_nodes_and_elements_of_the_compressor():
    rotor = read_ross(DATA / "compressor.ross.toml")
    assert rotor.n_nodes == max(s.n for s in rotor.shaft) + 2
    assert len([b for b in rotor.bearings if b.kind == "seal"]) == 12
    assert rotor.nodes_z[0] == 0.0 and all(b > a for a, b in zip(rotor.nodes_z, rotor.nodes_z[1:]))


def test_load_machine_detects_ross_files():
    assert load_machine(DATA / "two_disk.ross.toml").n == 28


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda t: t.replace("L = 0.25", "L = -0.25", 1), r"L=-0.25 m must be > 0"),
        (lambda t: t.replace("odl = 0.05", "odl = 0.0", 1), r"idl=0.0 m must be >= 0 and < odl=0.0"),
        (lambda t: t.replace("n = 6\nscale_factor", "n = 60\nscale_factor", 1), r"node 60 does not exist"),
        (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = [ 1000000.0, 2.0,]", 1), r"frequency has 1 values but coefficients have 2"),
        (lambda t: t + "\n[broken\n", r"not valid TOML"),
        (lambda t: t.replace('["DiskElement_Disk 0"]', '["GearElement_Disk 0"]'), r"'GearElement' is not supported"),
    ],
)
def test_bad_ross_files_name_the_problem(tmp_path, edit, match):
    path = tmp_path / "bad.ross.toml"
    path.write_text(edit((DATA / "two_disk.ross.toml").read_text()))
    with pytest.raises(MachineFileError, match=match) as info:
        read_ross(path)
    assert "bad.ross.toml" in str(info.value)
