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

from .campbell import Campbell, Modes, campbell_diagram, modes, track_modes
from .errors import MachineFileError, ModelError, SolverError, SpiralwatchError
from .rotor import Rotor, assemble
from .stability import StabilityChart, stability_chart
from .system import RotorSystem
from .thermal import (
    MECHANISMS,
    HeatInput,
    ThermalModes,
    loop_gains,
    shared_heat_ratio,
    thermal_modes,
)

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


def load_rotor(spec) -> Rotor:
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


def load_machine(spec) -> RotorSystem:
    """Load a machine by shipped name or path and assemble it.

    Accepts a machine file (TOML), a ROSS rotor file (TOML from ``ross.Rotor.save``;
    no hot spots or probes then), or exported matrices (``.npz``).
    """
    path = _resolve(spec)
    if path.suffix == ".npz":
        from .matrices import load_matrices

        return load_matrices(path)
    return assemble(load_rotor(path))
