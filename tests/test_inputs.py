"""Every bad input file is one clear error naming the file (issue 14): machine TOML,
ROSS TOML and matrix files that used to hang, allocate petabytes or raise RecursionError,
TypeError, IndexError or EOFError."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from conftest import DATA

from model import load_machine
from model.errors import MachineFileError, SpiralwatchError
from model.machinefile import load_machine_file
from model.matrices import load_matrices
from model.ross import read_ross
from model.system import MAX_NODES
from model.tomlio import MAX_TOML_DEPTH, read_toml


def _write(tmp_path, text, name="m.toml"):
    f = tmp_path / name
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    return f


def _raises_quickly(fn, match, limit_s=5.0):
    t0 = time.perf_counter()
    with pytest.raises(MachineFileError, match=match) as info:
        fn()
    assert time.perf_counter() - t0 < limit_s
    return info.value


# --------------------------------------------------------------------------- machine TOML

BASE = ('[machine]\nname = "plain"\n[materials.s]\nE = 2e11\npoisson = 0.3\nrho = 7850\n'
        '[[shaft]]\nlength = 10.0\nod = 0.2\nmaterial = "s"\n'
        '[[bearing]]\nname = "A"\nz = 0\nkxx = 1e8\nkyy = 1e8\ncxx = 1e3\ncyy = 1e3\n'
        '[[bearing]]\nname = "B"\nz = 10\nkxx = 1e8\nkyy = 1e8\ncxx = 1e3\ncyy = 1e3\n')


@pytest.mark.parametrize("a,b,match", [
    ('material = "s"\n', 'material = "s"\nelements = 100000000\n', r"elements=100000000 must be <= 5000"),
    ('[[shaft]]', '[mesh]\nmax_element_length = 1e-7\n[[shaft]]', r"mesh would have 100000001 nodes, more than the 5000"),
    ("length = 10.0", "length = 1e300", r"length=1e\+300 m is beyond the 1000 m"),
    ("od = 0.2", "od = 1e300", r"od=1e\+300 m is beyond the 1000 m"),
])
def test_mesh_size_is_bounded(tmp_path, a, b, match):
    f = _write(tmp_path, BASE.replace(a, b, 1))
    err = _raises_quickly(lambda: load_machine(f), match)
    assert str(f) in str(err)


def test_the_largest_mesh_allowed_loads(tmp_path):
    """The bound is a bound, not a guess: exactly MAX_NODES nodes are accepted."""
    text = BASE.replace('material = "s"\n', f'material = "s"\nelements = {MAX_NODES - 1}\n', 1)
    rotor = load_machine_file(_write(tmp_path, text))
    assert rotor.n_nodes == MAX_NODES


@pytest.mark.parametrize("text,match", [
    ("a = " + "[" * 100_000 + "]" * 100_000, r"nested too deeply"),
    ("a = " + "[" * (MAX_TOML_DEPTH + 5) + "]" * (MAX_TOML_DEPTH + 5), rf"nested deeper than {MAX_TOML_DEPTH}"),
    ("a = " + "{b = " * 50_000 + "1" + "}" * 50_000, r"nested too deeply"),
    (b"\xff\xfe\x00binary", r"not UTF-8 text"),
    ("[machine\n", r"not valid TOML"),
])
@pytest.mark.parametrize("reader", [load_machine, load_machine_file, read_ross])
def test_bad_toml_is_a_machine_file_error(tmp_path, text, match, reader):
    f = _write(tmp_path, text)
    err = _raises_quickly(lambda: reader(f), match)
    assert str(f) in str(err)


def test_not_a_regular_file(tmp_path):
    with pytest.raises(MachineFileError, match="is not a regular file"):
        read_toml(tmp_path, "machine file")
    with pytest.raises(MachineFileError, match="is not a regular file"):
        read_toml("/dev/zero", "machine file")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(MachineFileError, match="is not a regular file"):  # and does not block
        load_machine(fifo)


def test_long_values_are_cut_in_messages(tmp_path):
    f = _write(tmp_path, BASE.replace("od = 0.2", 'od = "' + "x" * 100_000 + '"', 1))
    with pytest.raises(MachineFileError, match="must be a number") as info:
        load_machine(f)
    assert len(str(info.value)) < 400


def test_read_toml_can_raise_the_callers_error(tmp_path):
    class ConfigError(SpiralwatchError, ValueError):
        pass

    with pytest.raises(ConfigError, match=r"daemon config .*nothere.toml does not exist"):
        read_toml(tmp_path / "nothere.toml", "daemon config", ConfigError)


# --------------------------------------------------------------------------- ROSS TOML

ROSS = (DATA / "two_disk.ross.toml").read_text()


@pytest.mark.parametrize("edit,match", [
    (lambda t: t.replace("kxx = [ 1000000.0,]", 'kxx = "stiff"', 1), r"kxx='stiff' must be a number or a non-empty list"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = {a = 1}", 1), r"kxx=\{'a': 1\} must be a number or a non-empty list"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = [[1e6, 2e6]]", 1), r"kxx=\[\[1000000.0, 2000000.0\]\] must be a number or"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = []", 1), r"kxx=\[\] must be a number or a non-empty list"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 1e15\nscale_factor", 1), r"n=1e\+15 must be a whole number in 0\.\.5000"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 2.5\nscale_factor", 1), r"n=2.5 must be a whole number"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 1000000000000000\nscale_factor", 1), r"must be a whole number in 0\.\.5000"),
    (lambda t: t.replace("G_s = 81200000000.0", "Poisson = -1.0", 1), r"Poisson=-1 must be > -1"),
    (lambda t: t.replace("L = 0.25", "L = 1e300", 1), r"L=1e\+300 m must be <= 1000"),
])
def test_bad_ross_values_are_named(tmp_path, edit, match):
    text = edit(ROSS)
    assert text != ROSS
    f = _write(tmp_path, text, "bad.ross.toml")
    err = _raises_quickly(lambda: read_ross(f), match)
    assert "bad.ross.toml" in str(err)


# --------------------------------------------------------------------------- matrix files

NPZ = DATA / "two_disk.matrices.npz"


def _arrays():
    with np.load(NPZ) as d:
        return {k: d[k] for k in d.files}


def _save(tmp_path, arrays, name="m.npz"):
    f = tmp_path / name
    np.savez(f, **arrays)
    return f


@pytest.mark.parametrize("change,match", [
    (lambda a: a.update(M=np.array([[object()]], dtype=object)), r"array 'M' holds Python objects"),
    (lambda a: a.update(hotspot_names=np.array(["a", None], dtype=object)), r"'hotspot_names' holds Python objects"),
    (lambda a: a.update(M=a["M"].astype(str)), r"M has dtype <U\d+, expected real numbers"),
    (lambda a: a.update(K_R=a["K_R"].astype("S8")), r"K_R has dtype \|S8, expected real numbers"),
    (lambda a: a.update(speeds_rad_s=np.zeros(0)), r"speeds_rad_s must hold 1 to 1000 speeds"),
    (lambda a: a.update(speeds_rad_s=np.array([2.0, 1.0]), K_1=a["K_0"], D_1=a["D_0"]), r"strictly increasing"),
    (lambda a: a.update(M=np.zeros((3, 4))), r"M has shape \(3, 4\), expected square"),
    (lambda a: a.update(hotspot_nodes=np.array([0.5] * len(np.atleast_1d(a["hotspot_nodes"])))), r"hotspot_nodes has dtype float64, expected integers"),
    (lambda a: a.update(G=np.full_like(a["G"], np.inf)), r"G has non-finite entries"),
    (lambda a: a.pop("K_R"), r"missing array 'K_R'"),
])
def test_bad_arrays_are_named(tmp_path, change, match):
    arrays = _arrays()
    change(arrays)
    f = _save(tmp_path, arrays)
    with pytest.raises(MachineFileError, match=match) as info:
        load_matrices(f)
    assert str(f) in str(info.value)


def test_files_that_are_not_npz_archives(tmp_path):
    cases = {
        "empty.npz": (b"", r"is empty"),
        "single.npz": (None, r"is a single \.npy array, not an \.npz archive"),
        "text.npz": (b"M = [[1]]\n", r"is not an \.npz archive"),
        "cut.npz": (NPZ.read_bytes()[: NPZ.stat().st_size // 2], r"cannot read matrix file|not an \.npz archive"),
    }
    for name, (raw, match) in cases.items():
        f = tmp_path / name
        if raw is None:
            with f.open("wb") as fh:
                np.save(fh, np.eye(4))
        else:
            f.write_bytes(raw)
        with pytest.raises(MachineFileError, match=match):
            load_machine(f)
    with pytest.raises(MachineFileError, match="does not exist"):
        load_matrices(tmp_path / "nothere.npz")


def test_a_good_matrix_file_still_loads():
    system = load_matrices(NPZ)
    assert system.n == 28 and len(system.hotspots) >= 1
