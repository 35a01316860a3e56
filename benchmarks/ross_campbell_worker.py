"""Time ROSS's Campbell diagram on a saved rotor; print one JSON object on stdout.

Runs INSIDE the ROSS venv (see ross_env.py), never in the project's environment:

    python ross_campbell_worker.py ROTOR.toml --speeds-rpm-min A --speeds-rpm-max B \
        --n N [--repeat R] [--frequencies F] [--threads T] [--no-warmup] \
        [--no-modal] [--modal-num-modes M]

What ROSS 2.3.0 does (read from the installed ross/rotor_assembly.py, ross/results.py):

* ``ross.Rotor.load(file)`` (classmethod) rebuilds a rotor from the .toml/.json that
  ``Rotor.save`` wrote, reading element coefficients as-is (warns if the file's
  ``ross_version`` differs from the installed one).
* ``Rotor.run_campbell(speed_range, frequencies=6, frequency_type="wd",
  torsional_analysis=False)``: speed_range in rad/s. For each speed it calls
  ``self.run_modal(speed=w, num_modes=2 * (frequencies + 2))`` (sparse ARPACK
  ``eigs(A, k=2*num_modes, sigma=1)`` on the 6-DOF-per-node state matrix, eigenvalues
  with |lambda| <= 0.1 dropped, sorted by imaginary part), keeps the first
  ``frequencies + 2`` modes, and tracks them from one speed to the next by MAC > 0.9,
  reordering the columns. So the Campbell columns follow mode tracking (not
  ascending frequency at every speed) and include axial and torsional modes.
* ``CampbellResults`` attributes: ``speed_range`` (rad/s), ``wd`` (damped natural
  frequencies, rad/s, shape n_speeds x frequencies), ``log_dec``, ``damping_ratio``,
  ``whirl_values`` (0.0 forward, 0.5 mixed, 1.0 backward, nan = not lateral),
  ``modal_results`` (dict speed -> ModalResults, columns reordered as above),
  ``number_dof``, ``run_modal``, ``campbell_torsional``.
* ``ModalResults``: ``wd``, ``wn``, ``damping_ratio``, ``log_dec`` (first
  num_modes // 2 modes), ``evalues``, ``evectors``, ``shapes[j].mode_type``
  ("Lateral" / "Axial" / "Torsional"), ``whirl_direction()``, ``whirl_values()``.
* ``Rotor.run_modal`` is wrapped in a per-instance ``methodtools.lru_cache``, and
  run_campbell reorders the cached ModalResults in place: a second run_campbell on the
  same Rotor object is mostly cache hits. Each timed repeat therefore uses a freshly
  loaded rotor (loading is not timed), and the run_modal comparison uses another one.
* The mode shapes that every ModalResults builds (``Shape`` -> ``Orbit``, for the whirl
  directions) call a numba function that is JIT-compiled on first use: ~10 s, once per
  process. Unless --no-warmup, an untimed run_campbell at the first and last speeds
  (on its own rotor) takes that cost first; its time is reported as warmup_seconds.
* Threads: ROSS's time is dominated by dense LU solves on the 672 x 672 state matrix
  (ARPACK shift-invert) and by mode-shape post-processing. On this 2-core VM, OpenBLAS
  with 2 threads made run_campbell times erratic (4 s to 75 s for the same call); with
  one thread they were steady (~3.3 s). So BLAS runs on 1 thread unless --threads T or
  the caller's OPENBLAS_NUM_THREADS / OMP_NUM_THREADS say otherwise (reported as
  blas_threads).
* ``import ross`` prints a CoolProp/REFPROP banner on the C-level stdout, so fd 1 is
  pointed at stderr for the whole run and the JSON goes to the original stdout.

Output keys: ross_version, rotor, n_speeds, speeds_rpm, speeds_rad_s, seconds (best of
repeat, after the warm-up), seconds_all, cpu_seconds (best CPU time), warmup_seconds, blas_threads, campbell_params,
wd_rad_s, log_dec, damping_ratio, whirl, mode_type (per Campbell column), and unless
--no-modal: modal_wd_rad_s (lateral modes of rotor.run_modal(speed), ascending),
modal_damping_ratio, modal_whirl, modal_params, modal_seconds; warnings (unique
messages seen while timing).
"""

from __future__ import annotations

import os
import sys

# Keep stdout clean for the JSON result: everything else (CoolProp banner, prints,
# warnings) goes to stderr, at the file-descriptor level so C code obeys too.
sys.stdout.flush()
_JSON_FD = os.dup(1)
os.dup2(2, 1)
sys.stdout = sys.stderr

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

# BLAS threads must be fixed before numpy loads: --threads T, else the caller's
# OPENBLAS_NUM_THREADS / OMP_NUM_THREADS, else 1 (see the note on threads above).
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_threads = None
for _i, _arg in enumerate(sys.argv):
    if _arg == "--threads" and _i + 1 < len(sys.argv):
        _threads = sys.argv[_i + 1]
    elif _arg.startswith("--threads="):
        _threads = _arg.split("=", 1)[1]
if _threads is not None:
    for _v in _THREAD_VARS:
        os.environ[_v] = _threads
elif not any(_v in os.environ for _v in _THREAD_VARS):
    for _v in _THREAD_VARS:
        os.environ[_v] = "1"
BLAS_THREADS = {_v: os.environ.get(_v) for _v in _THREAD_VARS}

import numpy as np  # noqa: E402
import ross  # noqa: E402


def _num(x):
    """JSON-safe float (nan/inf -> None)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _rows(a):
    return [[_num(v) for v in row] for row in np.asarray(a, dtype=float)]


def _whirl_name(v):
    if v is None or not math.isfinite(float(v)):
        return None
    return {0.0: "forward", 0.5: "mixed", 1.0: "backward"}.get(float(v), float(v))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rotor", type=Path, help="rotor file written by ross.Rotor.save")
    p.add_argument("--speeds-rpm-min", type=float, required=True)
    p.add_argument("--speeds-rpm-max", type=float, required=True)
    p.add_argument("--n", type=int, required=True, help="number of speeds")
    p.add_argument("--repeat", type=int, default=1, help="best of R timings (default 1)")
    p.add_argument("--frequencies", type=int, default=12,
                   help="run_campbell(frequencies=...): modes kept per speed "
                        "(ROSS's default is 6; default here 12 so that the 8 lowest "
                        "lateral modes survive among axial/torsional ones)")
    p.add_argument("--threads", type=int, default=None,
                   help="BLAS threads (default: caller's OPENBLAS_NUM_THREADS / "
                        "OMP_NUM_THREADS, else 1)")
    p.add_argument("--no-warmup", action="store_true",
                   help="do not run an untimed 2-speed run_campbell first (numba JIT "
                        "then lands in the first timing)")
    p.add_argument("--no-modal", action="store_true",
                   help="skip the rotor.run_modal(speed) comparison")
    p.add_argument("--modal-num-modes", type=int, default=None,
                   help="run_modal(num_modes=...) for the comparison "
                        "(default 2*(frequencies+2), as run_campbell uses)")
    a = p.parse_args(argv)
    if a.n < 1 or a.repeat < 1 or a.frequencies < 1:
        p.error("--n, --repeat and --frequencies must be >= 1")

    rotor_path = a.rotor.resolve()
    speeds_rpm = np.linspace(a.speeds_rpm_min, a.speeds_rpm_max, a.n)
    speeds = speeds_rpm * (2.0 * np.pi / 60.0)
    campbell_num_modes = 2 * (a.frequencies + 2)

    seen_warnings: list[str] = []

    def note(ws):
        for w in ws:
            msg = f"{w.category.__name__}: {str(w.message).strip()}"
            if msg not in seen_warnings:
                seen_warnings.append(msg)
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)

    warmup_seconds = None
    if not a.no_warmup:
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("default")
            rotor = ross.Rotor.load(rotor_path)
            t0 = time.perf_counter()
            rotor.run_campbell(speeds[[0, -1]], frequencies=a.frequencies)
            warmup_seconds = time.perf_counter() - t0
        note(ws)

    times, cpu_times, load_times, camp = [], [], [], None
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("default")
            rotor = ross.Rotor.load(rotor_path)  # fresh rotor: empty run_modal cache
        load_times.append(time.perf_counter() - t0)
        note(ws)
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("default")
            t0, c0 = time.perf_counter(), time.process_time()
            camp = rotor.run_campbell(speeds, frequencies=a.frequencies)
            times.append(time.perf_counter() - t0)
            cpu_times.append(time.process_time() - c0)
        note(ws)

    mode_type = [
        [camp.modal_results[w].shapes[j].mode_type for j in range(camp.wd.shape[1])]
        for w in camp.speed_range
    ]
    out = {
        "ross_version": ross.__version__,
        "numpy_version": np.__version__,
        "rotor": str(rotor_path),
        "n_nodes": len(rotor.nodes),
        "ndof": int(rotor.ndof),
        "n_speeds": int(a.n),
        "speeds_rpm": [float(s) for s in speeds_rpm],
        "speeds_rad_s": [float(s) for s in speeds],
        "seconds": min(times),
        "seconds_all": times,
        "cpu_seconds": min(cpu_times),
        "repeat": a.repeat,
        "warmup_seconds": warmup_seconds,
        "blas_threads": BLAS_THREADS,
        "load_seconds": min(load_times),
        "campbell_params": {
            "call": "rotor.run_campbell(speeds_rad_s, frequencies=F)",
            "frequencies": a.frequencies,
            "frequency_type": "wd",
            "torsional_analysis": False,
            "run_modal_num_modes": campbell_num_modes,
            "run_modal_sparse": True,
            "note": "columns ordered by ROSS's MAC mode tracking; all mode types",
        },
        "wd_rad_s": _rows(camp.wd),
        "log_dec": _rows(camp.log_dec),
        "damping_ratio": _rows(camp.damping_ratio),
        "whirl": [[_whirl_name(v) for v in row] for row in _rows(camp.whirl_values)],
        "mode_type": mode_type,
    }

    if not a.no_modal:
        nm = a.modal_num_modes or campbell_num_modes
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("default")
            rotor = ross.Rotor.load(rotor_path)
            t0 = time.perf_counter()
            wd, zeta, whirl = [], [], []
            for w in speeds:
                m = rotor.run_modal(speed=float(w), num_modes=nm)
                lat = [j for j, s in enumerate(m.shapes) if s.mode_type == "Lateral"]
                lat.sort(key=lambda j: m.wd[j])
                directions = m.whirl_direction()
                wd.append([_num(m.wd[j]) for j in lat])
                zeta.append([_num(m.damping_ratio[j]) for j in lat])
                whirl.append([str(directions[j]).lower() for j in lat])
            out["modal_seconds"] = time.perf_counter() - t0
        note(ws)
        out.update({
            "modal_wd_rad_s": wd,
            "modal_damping_ratio": zeta,
            "modal_whirl": whirl,
            "modal_params": {
                "call": "rotor.run_modal(speed, num_modes=M)",
                "num_modes": nm,
                "sparse": True,
                "note": "Lateral modes only (shape.mode_type), ascending wd",
            },
        })

    out["warnings"] = seen_warnings
    return out


if __name__ == "__main__":
    result = main()
    sys.stderr.flush()
    with os.fdopen(_JSON_FD, "w") as fh:
        json.dump(result, fh, allow_nan=False)
        fh.write("\n")
