"""Shared fixtures: the reference rotors copied from ../shared/fixtures (ROSS 2.3.0)."""

import os

# Single-threaded BLAS before numpy loads: the dense reference eigensolves are small,
# and OpenBLAS's threads on a loaded 2-core machine make them 20x slower, not faster.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
from pathlib import Path

import pytest  # noqa: E402

from model.matrices import load_matrices
from model.ross import read_ross
from model.rotor import HotSpotSeat, assemble

DATA = Path(__file__).parent / "data"


def reference(name):
    return json.loads((DATA / f"{name}.reference.json").read_text())


def ross_system(name):
    """A ROSS fixture rotor with the hot spots its hotspots.json declares."""
    seats = []
    hs_file = DATA / f"{name}.hotspots.json"
    if hs_file.exists():
        for hs, v in json.loads(hs_file.read_text())["hotspots"].items():
            seats.append(HotSpotSeat(hs, v["z0"], v["z1"], v["diameter"], v["alpha_th"], node=v["node"]))
    return assemble(read_ross(DATA / f"{name}.ross.toml", hotspots=seats))


def matrix_system(name):
    return load_matrices(DATA / f"{name}.matrices.npz")


@pytest.fixture(scope="session")
def systems():
    cache = {}

    def get(name, source):
        key = (name, source)
        if key not in cache:
            cache[key] = ross_system(name) if source == "ross" else matrix_system(name)
        return cache[key]

    return get
