"""Where a 1x vector is drawn on a polar plot: ONE convention for rerun and the report.

A sample's phasor is z = (A_pp / 2) exp(-i phi_lag) (docs/theory.md, section 7). A polar
plot draws the vector at radius A_pp (um peak-to-peak, the unit of the trends) and at the
plot angle theta (radians from the plot's +x axis toward its +y axis, y up):

* ``"bently"`` (the default, Bently Nevada / System 1): 0 deg lag at the probe's angular
  position theta_p (``ProbeInfo.angle_deg``, from +x toward +y; 0 when the recording does
  not say) and lag increasing *against* the direction of rotation. Spin is positive from
  +x toward +y (docs/theory.md, section 2), so

      theta = theta_p - phi_lag,   w = A_pp exp(i theta) = 2 z exp(i theta_p);

* ``"fixed"``: 0 deg lag on the plot's +x axis whatever the probe, lag clockwise:
  w = 2 z (the complex phasor at pp scale).

The two differ only by a rotation through theta_p, so a spiral keeps its shape, its
sense of turning and its size; only where it sits on the dial changes.
"""

from __future__ import annotations

import math

import numpy as np

ORIENTATIONS = ("bently", "fixed")


def check_orientation(orientation: str) -> str:
    if orientation not in ORIENTATIONS:
        raise ValueError(f"polar orientation {orientation!r} must be one of {', '.join(ORIENTATIONS)}")
    return orientation


def probe_angles(metadata, probes) -> dict:
    """{probe: angle (deg, from +x toward +y)} from a recording's Metadata; 0 when unknown."""
    known = {p.name: p.angle_deg for p in getattr(metadata, "probes", ()) or ()}
    return {p: float(known[p]) if known.get(p) is not None and math.isfinite(known[p]) else 0.0 for p in probes}


def rotation(probe_angle_deg: float = 0.0, orientation: str = "bently") -> complex:
    """The factor exp(i theta_p) that turns 2 z into the plotted vector (1 for ``"fixed"``)."""
    check_orientation(orientation)
    return complex(1.0) if orientation == "fixed" else complex(np.exp(1j * np.deg2rad(probe_angle_deg)))


def plot_vector(z, probe_angle_deg: float = 0.0, orientation: str = "bently"):
    """Plotted vector w (complex, um pp, y up) of phasors ``z`` = (A_pp/2) exp(-i lag), um.

    Examples
    --------
    A 14 um pp sample at 30 deg lag on a probe at 45 deg sits at radius 14, angle 15 deg:

    >>> w = plot_vector(7.0 * np.exp(-1j * np.deg2rad(30.0)), 45.0)
    >>> round(abs(w), 6), round(float(np.degrees(np.angle(w))), 6)
    (14.0, 15.0)
    """
    return 2.0 * np.asarray(z, complex) * rotation(probe_angle_deg, orientation)


def lag_direction(lag_deg, probe_angle_deg: float = 0.0, orientation: str = "bently"):
    """Unit vector (complex) on the plot where phase lag ``lag_deg`` lies."""
    return np.exp(-1j * np.deg2rad(np.asarray(lag_deg, float))) * rotation(probe_angle_deg, orientation)


def nice_step(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= ``x`` (ring spacing)."""
    if not x > 0:
        return 1.0
    e = 10 ** math.floor(math.log10(x))
    for m in (1, 2, 2.5, 5, 10):
        if m * e >= x:
            return m * e
    return 10 * e


def ring_radii(r_max: float, n: int = 3) -> np.ndarray:
    """Amplitude rings (um pp) at a round spacing, about ``n`` of them up to ``r_max``."""
    r_max = max(float(r_max), 1e-6)
    step = nice_step(r_max / n)
    return np.arange(step, r_max * 1.0001 + step, step)
