"""spiralwatch.model: rotor-bearing FE model with hot-spot thermal eigenvalue analysis.

Pure numerics over numpy/scipy; never imports ``monitor`` or plotting libraries.

>>> from model import load_machine, thermal_modes, shared_heat_ratio
>>> system = load_machine("demo_sr")                                   # doctest: +SKIP
>>> W = 3600 * 3.141592653589793 / 30
>>> thermal_modes(system, W, shared_heat_ratio(system, W, "velocity", 0.0)).eigenvalues
... # doctest: +SKIP    (p = 0: exactly -q + iW)
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .errors import MachineFileError, ModelError, SolverError, SpiralwatchError
from .mechanisms import MECHANISMS

if TYPE_CHECKING:
    from .rotor import Rotor
    from .system import RotorSystem

# The numerical API is imported on first use (PEP 562): ``import model`` and the CLI's
# parser stay free of scipy (about 1.5 s of start-up on a loaded 2-core machine).
_LAZY = {
    "Campbell": "campbell", "Modes": "campbell", "campbell_diagram": "campbell", "modes": "campbell",
    "track_modes": "campbell", "Rotor": "rotor", "assemble": "rotor", "StabilityChart": "stability",
    "stability_chart": "stability", "RotorSystem": "system", "HeatInput": "thermal",
    "ThermalModes": "thermal", "loop_gains": "thermal", "shared_heat_ratio": "thermal",
    "thermal_modes": "thermal",
}


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'model' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


MACHINES_DIR = Path(__file__).parent / "machines"

__all__ = [
    "Campbell", "HeatInput", "MECHANISMS", "MachineFileError", "ModelError", "Modes", "Rotor",
    "RotorSystem", "SolverError", "SpiralwatchError", "StabilityChart", "ThermalModes", "assemble",
    "available_machines", "campbell_diagram", "load_machine", "load_rotor", "loop_gains", "modes",
    "shared_heat_ratio", "stability_chart", "thermal_modes", "track_modes",
]


def available_machines() -> list[str]:
    """Names of the machines shipped in ``model/machines`` (load them by name)."""
    return sorted(p.stem for p in MACHINES_DIR.glob("*.toml") if not p.name.endswith(".ross.toml"))


def _resolve(spec) -> Path:
    p = Path(spec)
    if p.exists():
        return p
    shipped = MACHINES_DIR / f"{spec}.toml"
    if shipped.exists():
        return shipped
    raise MachineFileError(
        f"machine {str(spec)!r}: no such file, and not a shipped machine "
        f"(shipped: {', '.join(available_machines()) or 'none'})"
    )


def load_rotor(spec) -> "Rotor":
    """The FE description of a machine file or ROSS rotor file (not for ``.npz``)."""
    path = _resolve(spec)
    if path.suffix == ".npz":
        raise MachineFileError(f"{path}: a matrix file has no FE description; use load_machine")
    from .tomlio import read_toml

    head = read_toml(path, "machine file")
    if "ross_version" in head or any(k.startswith("ShaftElement_") for k in head):
        from .ross import read_ross

        return read_ross(path)
    from .machinefile import load_machine_file

    return load_machine_file(path)


def load_machine(spec) -> "RotorSystem":
    """Load a machine by shipped name or path and assemble it.

    Accepts a machine file (TOML), a ROSS rotor file (TOML from ``ross.Rotor.save``;
    no hot spots or probes then), or exported matrices (``.npz``).
    """
    path = _resolve(spec)
    if path.suffix == ".npz":
        from .matrices import load_matrices

        return load_matrices(path)
    from .rotor import assemble

    return assemble(load_rotor(path))
