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


class RerunViewer:
    """A headless rerun viewer on 127.0.0.1 that saves what it receives to ``rrd``."""

    def __init__(self, exe, rrd):
        import socket
        import subprocess
        import time

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.url, self.rrd = f"rerun+http://127.0.0.1:{port}/proxy", rrd
        self.proc = subprocess.Popen([str(exe), "--bind", "127.0.0.1", "--port", str(port), "--save", str(rrd)],
                                     env={**os.environ, "CI": "true"}, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while socket.socket().connect_ex(("127.0.0.1", port)) != 0:
            if time.monotonic() > deadline:
                self.stop()
                raise AssertionError("the headless rerun viewer did not start within 20 s")
            time.sleep(0.1)

    def stop(self):
        """Let the viewer write the rest of the recording and end (idempotent)."""
        import signal
        import subprocess
        import time

        if self.proc.poll() is not None:
            return
        time.sleep(0.5)
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture
def rerun_viewer(tmp_path):
    """A started :class:`RerunViewer` (skips when the rerun CLI binary is not installed)."""
    import rerun

    exe = Path(rerun.__file__).parent.parent / "rerun_cli" / "rerun"
    if not exe.exists():
        pytest.skip(f"rerun CLI binary not found at {exe}")
    viewer = RerunViewer(exe, tmp_path / "live.rrd")
    try:
        yield viewer
    finally:
        viewer.stop()
