"""Stage: the 1x vector's dependence on the speed inside a speed segment.

Near a resonance the 1x vector moves with the speed: z_j(W) = c_j + U_j H(W), and a
run-up, a coast-down or a drift inside one segment turns it (the phase lag of H grows
through the resonance) without any hot spot. Inside a segment the speed changes little,
so the dependence is modelled locally by a polynomial in the speed::

    z_j(t) = p_j + v_j phi(lambda, tau) + sum_q d_jq u(t)^q,   u = (W(t) - W_ref) / W_scale,
    q = 1 (a local linear term d z / d W) and, on a longer stretch, q = 2

with W(t) the measured speed (the mean of a row of the window). The terms enter every
refit when the speed moved significantly over the stretch fitted (the range of block
means above 4 standard errors and above ``min_rpm``), in the spiral model (H1) and in the
model without rotation (H0) alike, so rotation caused by the speed change is explained
by the speed and not credited to a hot spot. The d_jq are profiled out of the fit exactly
(:mod:`monitor.tracking.projection`); at a constant speed there are no such columns and
the fit is the plain spiral model. Between refits the filter sees the data with the
speed term of the last refit subtracted (:meth:`SpeedTerm.correction`).

>>> st = SpeedTerm(ref=3600.0, scale=10.0, coef=[[[2.0, 0.0]]])  # 2 um per 10 rpm, one probe
>>> st.correction(0, 3610.0)
(2+0j)
"""

from __future__ import annotations

import numpy as np


def speed_design(speeds, counts, change, se, *, min_rpm=1.0, long_rows=16, max_vif=100.0):
    """(X, ref, scale) of the speed columns for rows with mean ``speeds`` (rpm) and sample
    ``counts`` (0: no speed), or None when the speed did not move: ``change`` (rpm, the
    range of block means) must exceed 4 ``se`` (its standard error) and ``min_rpm``.
    X is (K, q) real with q = 2 for at least ``long_rows`` rows, else 1, and q = 1 when
    u^2 is nearly a linear function of u over the rows: its variance inflation factor
    against (1, u), 1 / (1 - R^2) with counts as weights, above ``max_vif``. That is a
    speed that sat at (nearly) two levels, such as a run-up into a long hold: with u^2
    the columns nearly span the constant, and the vector's position p_j was left
    unidentified (a variance of 1e10-1e16 um^2 in the fit and the filter restarted from
    it)."""
    speeds = np.asarray(speeds, float)
    counts = np.asarray(counts, float)
    if not (np.isfinite(se) and change > 4.0 * se and change > min_rpm) or speeds.size < 6:
        return None
    ok = counts > 0
    ref = float(np.average(speeds[ok], weights=counts[ok]))
    scale = max(float(np.abs(speeds[ok] - ref).max()), 1e-6)
    u = np.where(ok, (speeds - ref) / scale, 0.0)
    q = 2 if speeds.size >= long_rows and _vif_square(u, counts) <= max_vif else 1
    return np.column_stack([u**k for k in range(1, q + 1)]), ref, scale


def _vif_square(u, w):
    """Variance inflation factor of u^2 against (1, u), weights w: 1 / (1 - R^2) of the
    weighted least-squares regression of u^2 on (1, u); inf when u^2 is exactly such a
    line (u at two values)."""
    sw = np.sqrt(w)
    A = np.column_stack([sw, sw * u])
    b = sw * u * u
    res = b - A @ np.linalg.lstsq(A, b, rcond=None)[0]
    tot = float(np.sum(w * (u * u - np.average(u * u, weights=w)) ** 2))
    rss = float(res @ res)
    return tot / rss if rss > 1e-12 * tot else np.inf


class SpeedTerm:
    """The speed term of the last refit: W_ref and W_scale (rpm) and the coefficients
    d_jq (um, complex), ``coef[j][q] = [re, im]``; an empty term is zero."""

    def __init__(self, ref: float | None = None, scale: float = 1.0, coef=None):
        self.ref = None if ref is None else float(ref)
        self.scale = float(scale)
        self.coef = [] if coef is None else [[complex(re, im) for re, im in c] for c in coef]

    @classmethod
    def from_fit(cls, ref, scale, d_x):
        """From a fit's nuisance coefficients d_x (q, n)."""
        st = cls(ref, scale)
        st.coef = [list(np.asarray(d_x)[:, j]) for j in range(np.asarray(d_x).shape[1])]
        return st

    @property
    def active(self) -> bool:
        return self.ref is not None and bool(self.coef)

    def correction(self, j: int, speed: float) -> complex:
        """sum_q d_jq u^q at ``speed`` (rpm): what the speed adds to probe j's vector, um."""
        if self.ref is None or j >= len(self.coef):
            return 0j
        u = min(max((speed - self.ref) / self.scale, -2.0), 2.0)  # no wild extrapolation of u^2
        out, uk = 0j, 1.0
        for d in self.coef[j]:
            uk *= u
            out += d * uk
        return out

    def to_dict(self) -> dict:
        return {"ref": self.ref, "scale": self.scale,
                "coef": [[[complex(d).real, complex(d).imag] for d in c] for c in self.coef]}

    @classmethod
    def from_dict(cls, d: dict | None) -> "SpeedTerm":
        if d is None:
            return cls()
        return cls(d["ref"], d["scale"], d["coef"])
