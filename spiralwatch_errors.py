"""One exception hierarchy for spiralwatch, importable by every part.

This module sits below both ``model/`` and ``monitor/`` so that the tracker (which
must not import the model) and the model (which must not import the monitor) share
one base class. Every error a user can cause derives from :class:`SpiralwatchError`
and from the builtin it means, so callers may catch either. Messages name the value,
the bound and where it came from, e.g.::

    bearing 'NDE': kxx=-2e8 N/m must be >= 0 (machines/tg450.toml, [[bearing]] #2)
"""

from __future__ import annotations


class SpiralwatchError(Exception):
    """Base class of every error spiralwatch raises on purpose."""


class MachineFileError(SpiralwatchError, ValueError):
    """A machine description (machine TOML, ROSS TOML, matrix file) is invalid."""


class ModelError(SpiralwatchError, ValueError):
    """A model or analysis was asked for something it cannot do (bad speed, unknown hot spot)."""


class SolverError(SpiralwatchError, RuntimeError):
    """A numerical solver did not converge or found an inconsistent result."""
