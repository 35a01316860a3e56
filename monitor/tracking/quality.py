"""Stage: data quality of the probes (what the statistics of one probe cannot see).

* **Rejected samples.** The fraction of a probe's samples that the gate rejects is
  followed as an exponentially weighted mean over about ``memory`` samples. A probe
  whose samples are mostly rejected (fraction above ``high`` after at least ``memory``
  samples) is reported once, until the fraction falls below ``low``: either its samples
  are bad, or the filter has lost it. The noise estimate does not depend on the gate
  (:mod:`monitor.tracking.noise`), so this cannot come from a noise estimate that locked.
* **Opposite directions.** All probes of one machine section turn with the same
  lambda = alpha + i omega (THEORY.md section 7). For each probe the fit of its own rows
  with lambda and with conj(lambda) (the same rotation the other way) are compared; a
  likelihood ratio above the chi2 (2 dof) quantile of ``p`` in both directions, that is
  some probes significantly forward and others significantly backward (each also
  significantly rotating: better than the fit without rotation), is a sign
  convention problem, most often a phase recorded as a lead instead of a lag (or a
  probe whose phase reference or angle is mirrored), not physics.
"""

from __future__ import annotations

import math

import numpy as np

from .batch import _Problem


class ProbeQuality:
    """Per probe: the exponentially weighted fraction of gated-out samples."""

    def __init__(self, memory: int = 32, high: float = 0.5, low: float = 0.2):
        self.memory, self.high, self.low = int(memory), float(high), float(low)
        self.frac = []
        self.seen = []
        self.flagged = []

    def add_probe(self):
        self.frac.append(0.0)
        self.seen.append(0)
        self.flagged.append(False)

    def record(self, j: int, rejected: bool):
        """One gate decision for probe j. Returns "bad" when the probe crosses ``high``,
        "good" when a flagged probe falls below ``low``, else None."""
        seen = self.seen[j] + 1
        self.seen[j] = seen
        m = self.memory
        f = self.frac[j]
        f += ((1.0 if rejected else 0.0) - f) / (seen if seen < m else m)
        self.frac[j] = f
        if self.flagged[j]:
            if f < self.low:
                self.flagged[j] = False
                return "good"
        elif seen >= m and f > self.high:
            self.flagged[j] = True
            return "bad"
        return None

    def to_dict(self) -> dict:
        return {"memory": self.memory, "high": self.high, "low": self.low, "frac": list(self.frac),
                "seen": list(self.seen), "flagged": list(self.flagged)}

    @classmethod
    def from_dict(cls, d: dict) -> "ProbeQuality":
        q = cls(d["memory"], d["high"], d["low"])
        q.frac, q.seen, q.flagged = list(d["frac"]), list(d["seen"]), list(d["flagged"])
        return q


def rows_seen(W, T, j, omega: float, onset: float = -math.inf):
    """Indices of probe j's cells (W > 0) after its last dropout that could hide 1/8 turn
    at |omega| (rad/s), counting only the time after ``onset`` (s): a rotation is seen,
    never inferred across a dropout (a fit may turn round inside it, the alias of a motion
    that reversed there); before the onset the vector is steady."""
    rows = np.flatnonzero(W[:, j] > 0)
    t = T[rows, j]
    hole = np.flatnonzero(abs(omega) * (t[1:] - np.maximum(t[:-1], onset)) >= math.pi / 4)
    return rows[hole[-1] + 1 :] if hole.size else rows


def opposite_probes(T, Z, W, onset: float, lam: complex, threshold: float, X=None):
    """(forward, backward): the probes whose own rows prefer lambda, resp. conj(lambda),
    by a likelihood ratio 2 (RSS_other - RSS_own) above ``threshold`` (chi2, 2 dof), and
    prefer it as much to Re(lambda) (the same growth without rotation). Only the rows after
    the last dropout that could hide 1/8 turn at Im(lambda) are used. Without these rules
    a probe moving along a line, which neither direction fits, was often called forward or
    backward on quiet machines (a fit turning round inside a dropout).

    T, Z, W are the window's cells (rows x probes, W = n / sigma^2), ``onset`` the
    fitted onset (s) and ``lam`` the fitted lambda with omega != 0 (1/s); ``X`` the speed
    columns of the fit (:mod:`monitor.tracking.speedterm`), if any.
    """
    fwd, bwd = [], []
    if lam.imag == 0:
        return fwd, bwd
    for j in range(Z.shape[1]):
        rows = rows_seen(W, T, j, lam.imag)  # the direction must show after the last dropout
        if rows.size < 6:
            continue
        sl = slice(int(rows[0]), None)
        pr = _Problem(T[sl, j : j + 1], Z[sl, j : j + 1], W[sl, j : j + 1], onset,
                      X=None if X is None else X[sl])
        r_same = pr.solve(lam)["rss"]
        r_conj = pr.solve(lam.conjugate())["rss"]
        r_line = pr.solve(complex(lam.real, 0.0))["rss"]  # the same growth, no rotation
        if 2.0 * (r_conj - r_same) > threshold and 2.0 * (r_line - r_same) > threshold:
            fwd.append(j)
        elif 2.0 * (r_same - r_conj) > threshold and 2.0 * (r_line - r_conj) > threshold:
            bwd.append(j)
    return fwd, bwd


def speed_moves(change: float, se: float, steady_rpm: float) -> bool:
    """True when the speed changed (rpm) by more than ``steady_rpm`` and by more than 4
    standard errors over the stretch a rotation test looks at: the 1x vector then turns
    with the speed (a resonance), and no rotation is attributed to a hot spot."""
    return math.isfinite(se) and change > steady_rpm and change > 4.0 * se

