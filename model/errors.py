"""The model's exceptions: the shared hierarchy of :mod:`spiralwatch_errors`.

Kept as the model's import path (``from model.errors import ModelError``); the classes
live one level down so that ``monitor.tracking`` can raise them without importing the
model.
"""

from spiralwatch_errors import MachineFileError, ModelError, SolverError, SpiralwatchError

__all__ = ["MachineFileError", "ModelError", "SolverError", "SpiralwatchError"]
