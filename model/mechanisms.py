"""Heat-input mechanisms and the direction rule: names only, no numerics (cheap to import).

The CLI builds its parser from these without loading scipy (:mod:`model` is lazy).
"""

from __future__ import annotations

from .errors import ModelError

MECHANISMS = {"displacement": 0, "velocity": 1, "acceleration": 2}
_ALIASES = {"a": "displacement", "b": "velocity", "c": "acceleration"}


DIRECTION_RTOL = 1e-10  # |omega| <= DIRECTION_RTOL max(1, W): no rotation, direction "none"


def spiral_direction(omega: float, speed: float) -> str:
    """"forward" (omega > 0), "backward" (omega < 0) or "none" when the spiral does not turn.

    "none" when |omega| <= 1e-10 max(1, W) (rad/s): zero to round-off, as at p = 0 where
    omega = 0 exactly (a period above 2 pi / (1e-10 W), 5 years at 3600 rpm). The one rule
    for the thermal modes, the CLI and docs/cli.md.
    """
    if abs(omega) <= DIRECTION_RTOL * max(1.0, abs(speed)):
        return "none"
    return "forward" if omega > 0 else "backward"


def mechanism_order(mechanism: str) -> int:
    """k = 0, 1, 2 for displacement, velocity, acceleration (also 'a', 'b', 'c')."""
    m = _ALIASES.get(mechanism, mechanism)
    if m not in MECHANISMS:
        raise ModelError(
            f"unknown heat-input mechanism {mechanism!r}; use displacement, velocity or acceleration"
        )
    return MECHANISMS[m]


def mechanism_name(mechanism: str) -> str:
    """Canonical name ("displacement", "velocity", "acceleration") of a mechanism or alias."""
    mechanism_order(mechanism)  # raises on an unknown name
    return _ALIASES.get(mechanism, mechanism)
