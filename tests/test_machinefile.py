"""Machine files (model/machinefile.py): the demo, the mesh, ROSS references, errors."""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.errors import MachineFileError
from model.machinefile import load_machine_file
from model.rotor import assemble

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "model" / "machines" / "demo_sr.toml"
TWO_DISK = ROOT / "tests" / "data" / "two_disk.ross.toml"
RPM = math.pi / 30

# A small native machine: 1.5 m, 50 mm steel shaft in two sections, two bearings.
BASE = """
[machine]
name = "base"
rated_speed_rpm = 3000

[materials.steel]
E = 211e9
G = 81.2e9
rho = 7810

[[shaft]]
length = 1.0
od = 0.05
material = "steel"

[[shaft]]
length = 0.5
od = 0.05
material = "steel"

[[bearing]]
name = "A"
z = 0.0
kxx = 1e6
kyy = 1e6
cxx = 0.0
cyy = 0.0

[[bearing]]
name = "B"
z = 1.5
kxx = 1e6
kyy = 1e6
cxx = 0.0
cyy = 0.0
"""


def write(tmp_path: Path, text: str, name: str = "machine.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def rigid_mass(system, direction: int = 0) -> float:
    """Total mass from the assembled M: u^T M u for a unit rigid translation."""
    u = np.zeros(system.n)
    u[direction : system.rotor_dofs : 4] = 1.0
    return float(u @ (system.M @ u))


# --------------------------------------------------------------------------- the demo


@pytest.fixture(scope="module")
def demo():
    rotor = load_machine_file(DEMO)
    return rotor, assemble(rotor)


def test_demo_loads_and_assembles(demo):
    rotor, system = demo
    assert rotor.name == "demo_sr"
    assert rotor.rated_speed == pytest.approx(3600 * RPM)
    assert [b.tag for b in rotor.bearings] == ["DE", "NDE", "END"]
    assert [b.tag for b in rotor.bearings if b.pedestal is not None] == ["NDE", "END"]
    assert [h.name for h in system.hotspots] == ["SR1", "SR2"]
    assert len(system.probes) == 6 and all(p.kind == "relative" for p in rotor.probes)
    assert [p.bearing for p in rotor.probes] == ["DE", "DE", "NDE", "NDE", "END", "END"]
    assert system.n == 4 * rotor.n_nodes + 4  # two pedestals, 2 DOFs each
    # speeds in rad/s, coefficients tabulated at 0..4000 rpm
    assert rotor.bearings[0].speeds == pytest.approx(np.array([0, 1000, 2000, 3000, 4000]) * RPM)
    assert np.all(np.isfinite(system.hotspots[0].um_per_K))


def test_demo_mesh(demo):
    rotor, _ = demo
    z = np.asarray(rotor.nodes_z)
    assert z[0] == 0.0 and z[-1] == pytest.approx(6.0)
    assert np.all(np.diff(z) > 1e-9)
    assert np.diff(z).max() <= 0.1 + 1e-12  # [mesh] max_element_length
    assert 60 <= rotor.n_nodes <= 120  # 6 m at <= 0.1 m plus forced nodes
    section_ends = np.cumsum([0.0, 0.6, 0.3, 3.0, 0.3, 0.5, 0.15, 1.15])
    forced = list(section_ends) + [0.3, 4.45, 5.85, 0.0, 0.75, 4.05, 5.15, 5.55]
    for zz in forced:
        assert np.min(np.abs(z - zz)) < 1e-9, zz


def test_demo_hotspot_nodes_at_seat_ends_and_middle(demo):
    rotor, system = demo
    z = np.asarray(rotor.nodes_z)
    for seat, hs in zip(rotor.hotspots, system.hotspots):
        for zz in (seat.z0, seat.z1):
            assert np.min(np.abs(z - zz)) < 1e-9
        assert z[seat.node] == pytest.approx(0.5 * (seat.z0 + seat.z1), abs=1e-12)
        assert hs.node == seat.node
        assert seat.alpha_th == 12e-6 and seat.reference == "bearings"


def test_disk_from_geometry(demo):
    rotor, _ = demo
    ring = next(d for d in rotor.disks if d.tag == "ring 1")
    od, di, w, rho = 0.36, 0.18, 0.20, 7850
    m = rho * math.pi / 4 * (od**2 - di**2) * w
    Ip = m / 8 * (od**2 + di**2)
    assert (ring.m, ring.Ip, ring.Id) == pytest.approx((m, Ip, Ip / 2 + m * w**2 / 12))
    assert rotor.nodes_z[ring.node] == pytest.approx(5.15)


# --------------------------------------------------------------------------- mesh details


def test_tapered_section(tmp_path):
    text = BASE.replace(
        "length = 0.5\nod = 0.05", "length = 0.5\nod_left = 0.05\nod_right = 0.03\nid = 0.01"
    )
    rotor = load_machine_file(write(tmp_path, text))
    taper = [s for s in rotor.shaft if rotor.nodes_z[s.n] >= 1.0 - 1e-12]
    assert len(taper) == 5  # 0.5 m at the default 0.1 m
    assert taper[0].odl == pytest.approx(0.05) and taper[-1].odr == pytest.approx(0.03)
    for a, b in zip(taper[:-1], taper[1:]):
        assert a.odr == pytest.approx(b.odl)  # continuous, linear taper
    for s in taper:
        z_mid = rotor.nodes_z[s.n] + s.L / 2
        assert (s.odl + s.odr) / 2 == pytest.approx(0.05 - 0.04 * (z_mid - 1.0))
        assert s.idl == s.idr == 0.01
    # the assembled mass matches the exact volume of a cylinder plus a hollow frustum
    frustum = math.pi / 12 * 0.5 * (0.05**2 + 0.05 * 0.03 + 0.03**2) - math.pi / 4 * 0.01**2 * 0.5
    expected = 7810 * (math.pi / 4 * 0.05**2 * 1.0 + frustum)
    assert rigid_mass(assemble(rotor)) == pytest.approx(expected, rel=1e-12)


def test_elements_and_forced_nodes(tmp_path):
    first = 'length = 1.0\nod = 0.05\nmaterial = "steel"'
    text = BASE.replace(first, first + "\nelements = 4")
    text += '\n[[point_mass]]\nname = "m"\nz = 0.3\nmass = 2.0\n'
    text += '[[probe]]\nname = "P"\nz = 0.300000000001\nangle_deg = 0\n'
    rotor = load_machine_file(write(tmp_path, text))
    z = np.asarray(rotor.nodes_z)
    # section 1 (1.0 m, elements = 4): pieces [0, 0.3] and [0.3, 1.0] cut at <= 0.25 m
    assert z[z <= 1.0 + 1e-12] == pytest.approx([0.0, 0.15, 0.3, 0.3 + 0.7 / 3, 0.3 + 1.4 / 3, 1.0])
    assert rotor.disks[0].node == 2  # the probe 1e-12 m away merged into the same node
    assert rotor.probes[0].bearing == "A"  # nearest bearing by default


def test_constant_and_tabulated_coefficients(tmp_path):
    text = BASE.replace(
        'name = "B"\nz = 1.5\nkxx = 1e6',
        'name = "B"\nz = 1.5\nspeeds_rpm = [0, 3000]\nkxy = [0.0, 2e5]\nkxx = 1e6',
    )
    rotor = load_machine_file(write(tmp_path, text))
    a, b = rotor.bearings
    assert a.speeds == (0.0,) and a.coeffs["kxx"] == pytest.approx([1e6])
    assert b.speeds == pytest.approx((0.0, 100 * math.pi))
    assert b.coeffs["kxx"] == pytest.approx([1e6, 1e6]) and b.coeffs["kxy"] == pytest.approx([0, 2e5])
    assert rotor.rated_speed == pytest.approx(100 * math.pi)


def test_journal_hotspot_reference_seat(tmp_path):
    """A seat with a bearing inside needs reference = "seat": kappa L^2 / 8 from the chord."""
    text = BASE.replace("z = 1.5", "z = 1.4")  # bearing B inside the seat
    text += '\n[[hotspot]]\nname = "J"\nz0 = 1.3\nz1 = 1.5\ndiameter = 0.05\nreference = "seat"\n'
    system = assemble(load_machine_file(write(tmp_path, text)))
    kappa = 12e-6 / 0.05
    assert system.hotspots[0].um_per_K == pytest.approx(kappa * 0.2**2 / 8 * 1e6, rel=1e-9)


# --------------------------------------------------------------------------- ROSS rotors


def ross_machine(tmp_path: Path, extra: str) -> Path:
    shutil.copy(TWO_DISK, tmp_path / "two_disk.ross.toml")
    return write(tmp_path, '[machine]\nname = "two_disk"\nross = "two_disk.ross.toml"\n' + extra)


def test_ross_hotspot_um_per_K(tmp_path):
    """Curvature alpha/D = 1.2e-5/0.05 on [0.5, 1.0] of a 1.5 m span: 37.5 um/K at z = 0.75."""
    path = ross_machine(tmp_path, '[[hotspot]]\nname = "MID"\nz0 = 0.5\nz1 = 1.0\ndiameter = 0.05\n')
    rotor = load_machine_file(path)
    assert rotor.nodes_z == pytest.approx((0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5))  # ROSS mesh kept
    system = assemble(rotor)
    hs = system.hotspot("MID")
    assert hs.node == 3 and hs.z == 0.75
    assert hs.um_per_K == pytest.approx([37.5, 37.5], rel=1e-9)


def test_ross_nodes_inserted_for_seat(tmp_path):
    """Seat [0.6, 0.9] is not on ROSS nodes: elements are split, the rotor is unchanged."""
    path = ross_machine(tmp_path, '[[hotspot]]\nname = "MID"\nz0 = 0.6\nz1 = 0.9\ndiameter = 0.05\n')
    rotor = load_machine_file(path)
    z = np.asarray(rotor.nodes_z)
    assert z == pytest.approx([0.0, 0.25, 0.5, 0.6, 0.75, 0.9, 1.0, 1.25, 1.5])
    assert [z[d.node] for d in rotor.disks] == pytest.approx([0.5, 1.0])
    assert [z[b.node] for b in rotor.bearings] == pytest.approx([0.0, 1.5])
    from model.ross import read_ross

    assert rigid_mass(assemble(rotor)) == pytest.approx(rigid_mass(assemble(read_ross(TWO_DISK))), rel=1e-12)
    # 2 * int_0.6^0.75 s (L - 0.75) / L ds * kappa = 0.10125 m^2 * 2.4e-4 1/m
    assert assemble(rotor).hotspots[0].um_per_K == pytest.approx([24.3, 24.3], rel=1e-9)


def test_ross_pedestal_and_relative_motion(tmp_path):
    extra = (
        '[[pedestal]]\nbearing = "Bearing 1"\nmass = 20.0\nkx = 5e6\nky = 5e6\n'
        '[[hotspot]]\nname = "J"\nz0 = 1.25\nz1 = 1.5\ndiameter = 0.05\nreference = "seat"\n'
        'motion = "relative"\nhousing = "Bearing 1"\n'
        '[[probe]]\nname = "PED"\ntarget = "pedestal"\nbearing = "Bearing 1"\nangle_deg = 90\n'
    )
    rotor = load_machine_file(ross_machine(tmp_path, extra))
    assert rotor.bearings[1].pedestal.mx == 20.0 and rotor.bearings[0].pedestal is None
    assert rotor.probes[0].z == 1.5
    system = assemble(rotor)
    assert system.n == 4 * rotor.n_nodes + 2
    assert system.hotspots[0].S[1, -1] == -1.0  # shaft minus housing, vertical


# --------------------------------------------------------------------------- errors


def bearing_b(text: str) -> str:
    """Replace the second bearing's body by ``text``."""
    head = '[[bearing]]\nname = "B"\n'
    return BASE[: BASE.index(head)] + head + text


ERRORS = {
    "unknown key": (
        BASE.replace('name = "B"\nz = 1.5\nkxx = 1e6', 'name = "B"\nz = 1.5\nkxx = 1e6\nkx = 2'),
        ["bearing 'B'", "unknown key 'kx'", "did you mean", "allowed keys:", "[[bearing]] #2"],
    ),
    "unknown table": (BASE + "\n[[disc]]\nz = 1\n", ["unknown key 'disc'", "did you mean 'disk'"]),
    "missing key": (BASE.replace("length = 0.5\n", ""), ["shaft section #2", "missing required key 'length'", "[[shaft]] #2"]),
    "wrong type": (BASE.replace("od = 0.05", 'od = "0.05"', 1), ["od='0.05' must be a number", "[[shaft]] #1"]),
    "zero length": (BASE.replace("length = 0.5", "length = 0.0"), ["length=0 m must be > 0", "[[shaft]] #2"]),
    "negative diameter": (BASE.replace("od = 0.05", "od = -0.05", 1), ["od=-0.05 m must be > 0"]),
    "id >= od": (BASE.replace("od = 0.05", "od = 0.05\nid = 0.05", 1), ["inner diameter 0.05 m must be < outer diameter 0.05 m"]),
    "unknown material": (BASE.replace('material = "steel"', 'material = "stel"', 1), ["material='stel' is not defined", "steel"]),
    "G and poisson": (BASE.replace("G = 81.2e9", "G = 81.2e9\npoisson = 0.3"), ["material 'steel'", "give exactly one of G or poisson, not G and poisson", "[materials.steel]"]),
    "duplicate name": (BASE.replace('name = "B"', 'name = "A"'), ["bearing 'A'", "duplicate bearing or seal name 'A'", "[[bearing]] #2"]),
    "bearing outside shaft": (BASE.replace("z = 1.5", "z = 1.6"), ["bearing 'B'", "z=1.6 m lies outside the shaft [0, 1.5] m"]),
    "hot spot outside shaft": (
        BASE + '[[hotspot]]\nname = "H"\nz0 = 1.4\nz1 = 1.7\ndiameter = 0.05\n',
        ["hot spot 'H'", "z1=1.7 m lies outside the shaft [0, 1.5] m", "[[hotspot]] #1"],
    ),
    "hot spot z1 <= z0": (
        BASE + '[[hotspot]]\nname = "H"\nz0 = 0.8\nz1 = 0.6\ndiameter = 0.05\n',
        ["hot spot 'H'", "z1=0.6 m must be > z0=0.8 m"],
    ),
    "probe outside shaft": (BASE + '[[probe]]\nname = "P"\nz = -0.1\nangle_deg = 45\n', ["probe 'P'", "z=-0.1 m lies outside"]),
    "table length": (
        bearing_b("z = 1.5\nspeeds_rpm = [0, 1000, 2000]\nkxx = [1e6, 1e6]\nkyy = 1e6\ncxx = 0\ncyy = 0\n"),
        ["bearing 'B'", "kxx has 2 values but speeds_rpm has 3"],
    ),
    "list without speeds": (
        bearing_b("z = 1.5\nkxx = [1e6, 1e6]\nkyy = 1e6\ncxx = 0\ncyy = 0\n"),
        ["kxx is a list of 2 values but speeds_rpm is not given"],
    ),
    "speeds not increasing": (
        bearing_b("z = 1.5\nspeeds_rpm = [0, 2000, 2000]\nkxx = 1e6\nkyy = 1e6\ncxx = 0\ncyy = 0\n"),
        ["speeds_rpm must be strictly increasing", "speeds_rpm[2]=2000 rpm"],
    ),
    "nan": (BASE.replace("kyy = 1e6", "kyy = nan", 1), ["bearing 'A'", "kyy=nan must be finite"]),
    "inf": (BASE.replace("length = 1.0", "length = inf"), ["length=inf must be finite"]),
    "negative stiffness": (
        bearing_b("z = 1.5\nspeeds_rpm = [0, 3000]\nkxx = [1e6, -2e8]\nkyy = 1e6\ncxx = 0\ncyy = 0\n"),
        ["bearing 'B'", "kxx=-2e+08 N/m must be >= 0 at 3000 rpm", "[[bearing]] #2"],
    ),
    "negative damping": (BASE.replace("cyy = 0.0", "cyy = -5.0", 1), ["bearing 'A'", "cyy=-5 N s/m must be >= 0"]),
    "pedestal on a seal": (
        BASE + '[[seal]]\nname = "S"\nz = 0.7\nkxx = 0\nkyy = 0\ncxx = 0\ncyy = 0\n[seal.pedestal]\nmass = 1\nkx = 1\nky = 1\n',
        ["seal 'S'", "a seal cannot have a pedestal", "[[seal]] #1"],
    ),
    "pedestal probe without pedestal": (
        BASE + '[[probe]]\nname = "P"\ntarget = "pedestal"\nbearing = "B"\nangle_deg = 45\n',
        ["probe 'P'", "bearing 'B' has no pedestal", "[[probe]] #1"],
    ),
    "too few bearings outside seat": (
        BASE.replace("z = 1.5", "z = 1.4") + '[[hotspot]]\nname = "J"\nz0 = 1.3\nz1 = 1.5\ndiameter = 0.05\n',
        ["hot spot 'J'", "fewer than two bearings lie outside the seat [1.3, 1.5] m (outside: 'A')", 'reference = "seat"'],
    ),
    "relative without housing": (
        BASE + '[[hotspot]]\nname = "H"\nz0 = 0.5\nz1 = 1.0\ndiameter = 0.05\nmotion = "relative"\nhousing = "B"\n',
        ["hot spot 'H'", "housing='B'", "bearings with pedestals: none"],
    ),
    "bad choice": (
        BASE + '[[probe]]\nname = "P"\nz = 0.5\nangle_deg = 0\nkind = "rel"\n',
        ["kind='rel' must be one of 'relative', 'absolute'"],
    ),
    "nanometre section": (
        BASE.replace("[[shaft]]\nlength = 0.5", "[[shaft]]\nlength = 1e-9\nod = 0.05\nmaterial = \"steel\"\n\n[[shaft]]\nlength = 0.5"),
        ["shaft element from z=1 to 1 m is 1e-09 m long", "shorter than 0.001 x its outer diameter 0.05 m"],
    ),
    "bearing next to a section end": (
        BASE.replace("z = 1.5", "z = 1.49999"),
        ["shaft element from z=1.49999 to 1.5 m is 1e-05 m long", "bearing, disk, probe or hot spot"],
    ),
    "z0 on later section": (BASE.replace("length = 0.5", "length = 0.5\nz0 = 1.0"), ["z0 is allowed only on the first"]),
    "not valid TOML": (BASE + "\n[[bearing]\n", ["not valid TOML"]),
    "no bearing": (BASE[: BASE.index("[[bearing]]")], ["a machine needs at least one bearing"]),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors(tmp_path, case):
    text, fragments = ERRORS[case]
    path = write(tmp_path, text, "bad_machine.toml")
    with pytest.raises(MachineFileError, match=re.escape(fragments[0])) as info:
        load_machine_file(path)
    msg = str(info.value)
    assert "bad_machine.toml" in msg
    for frag in fragments[1:]:
        assert frag in msg
    assert "\n" not in msg  # one line for the CLI


def test_missing_file(tmp_path):
    with pytest.raises(MachineFileError, match=r"machine file .*nothere\.toml does not exist"):
        load_machine_file(tmp_path / "nothere.toml")


def test_ross_and_shaft_both(tmp_path):
    path = ross_machine(tmp_path, '[materials.steel]\nE = 1\nG = 1\nrho = 1\n[[shaft]]\nlength = 1\nod = 0.1\nmaterial = "steel"\n')
    with pytest.raises(MachineFileError, match=r"\[machine\]: ross='two_disk.ross.toml' gives the shaft.*materials, shaft must not"):
        load_machine_file(path)


def test_ross_file_missing(tmp_path):
    path = write(tmp_path, '[machine]\nname = "x"\nross = "missing.ross.toml"\n')
    with pytest.raises(MachineFileError, match=r"ross='missing.ross.toml': ROSS rotor file .*missing.ross.toml does not exist") as info:
        load_machine_file(path)
    assert str(path) in str(info.value)


def test_ross_pedestal_unknown_bearing(tmp_path):
    path = ross_machine(tmp_path, '[[pedestal]]\nbearing = "DE"\nmass = 1\nkx = 1\nky = 1\n')
    with pytest.raises(MachineFileError, match=r"bearing='DE' is not a bearing of the ROSS rotor; its bearings: Bearing 0, Bearing 1"):
        load_machine_file(path)


# --------------------------------------------------------------------------- the documentation


def doc_examples() -> list[str]:
    text = (ROOT / "docs" / "machine-file.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    return [b for b in blocks if "[machine]" in b]


@pytest.mark.parametrize("index", range(2))
def test_doc_examples_load(tmp_path, index):
    """The complete example and the ROSS example of docs/machine-file.md load and assemble."""
    examples = doc_examples()
    assert len(examples) == 2
    shutil.copy(TWO_DISK, tmp_path / "two_disk.ross.toml")
    rotor = load_machine_file(write(tmp_path, examples[index]))
    system = assemble(rotor)
    assert len(system.hotspots) >= 1 and len(system.probes) >= 1
    if index == 0:
        z = np.asarray(rotor.nodes_z)
        assert z[-1] == pytest.approx(2.4)
        assert [b.kind for b in rotor.bearings] == ["bearing", "bearing", "seal"]
        assert rotor.probes[2].bearing == "NDE" and rotor.probes[3].z == pytest.approx(1.9)
        taper = [s for s in rotor.shaft if 1.6 - 1e-12 <= z[s.n] < 1.8 - 1e-12]
        assert len(taper) == 4
    else:
        assert system.hotspot("MID").um_per_K == pytest.approx([37.5, 37.5], rel=1e-9)
