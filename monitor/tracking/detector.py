"""Stage: the departure detector (change detection on the filter's innovations).

The filter's whitened innovations e_j (per bin and probe; unit variance per real
component) have zero mean while the model holds. A departure (a spiral starting from a
steady vector, a step, the end of a spiral) gives them a mean. The detector keeps, for
each probe and each time scale m = 4, 8, ..., 1024 bins, an exponentially weighted sum

    S_m,j <- beta_m S_m,j + e_j,   V_m,j <- beta_m^2 V_m,j + 1,   beta_m = 1 - 1 / m

(a probe without a value in a bin only decays). Without a change |S|^2 / V is chi2 with
2 dof per probe, so T_m = sum_j |S_m,j|^2 / V_m,j is tested against the chi2 quantile
with 2 k dof (k probes with data) at ``p`` per look. The scale with the largest ratio
T_m / threshold dates the change, about m bins back. The state is bounded (9 scales x
probes), unlike a sliding window of innovations.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2 as _chi2

from .packing import pack, unpack

SCALES = (4, 8, 16, 32, 64, 128, 256, 512, 1024)
_BETA = np.array([1.0 - 1.0 / m for m in SCALES])
_BETA2 = (_BETA * _BETA)[:, None]
_SCALES = np.array(SCALES)


class ChangeDetector:
    """Bank of exponentially weighted innovation means (see the module docstring)."""

    def __init__(self, p: float, n_probes: int = 0):
        self.p = float(p)
        self._thr = {}
        self.reset(n_probes)

    def reset(self, n_probes: int | None = None):
        n = self.S.shape[1] if n_probes is None else n_probes
        self.S = np.zeros((len(SCALES), n), complex)
        self.V = np.zeros((len(SCALES), n))
        self.rows = 0  # bins since the reset

    def add_probe(self):
        self.S = np.hstack([self.S, np.zeros((len(SCALES), 1), complex)])
        self.V = np.hstack([self.V, np.zeros((len(SCALES), 1))])

    def forget_probe(self, j: int):
        """Probe j restarts (a step, a lost probe): its sums are cleared."""
        self.S[:, j] = 0.0
        self.V[:, j] = 0.0

    def threshold(self, k: int) -> float:
        v = self._thr.get(k)
        if v is None:
            v = self._thr[k] = float(_chi2.isf(self.p, 2 * k))
        return v

    def _thresholds(self, n: int):
        """threshold(k) for k = 0..n as an array (1 at k = 0, never used)."""
        a = self._thr.get(("array", n))
        if a is None:
            a = self._thr[("array", n)] = np.array([1.0] + [self.threshold(k) for k in range(1, n + 1)])
        return a

    def push(self, e: dict):
        """One bin's whitened innovations {probe: complex}."""
        js = sorted(e)
        self.push_arrays(np.array(js, int), np.array([e[j] for j in js], complex))

    def push_arrays(self, probes, e):
        """The same as :meth:`push` with the probes (int array, increasing) and their values."""
        S, V = self.S, self.V
        S *= _BETA[:, None]
        V *= _BETA2
        if len(probes) == S.shape[1]:  # every probe, in order: the same additions without an index
            S += e[None, :]
            V += 1.0
        else:
            S[:, probes] += e[None, :]
            V[:, probes] += 1.0
        self.rows += 1

    def test(self):
        """(departed, bins back): the scale with the largest significant ratio, or (False, None).

        Looks only once 5 bins have been seen since the reset, and only at scales not
        longer than twice that (a longer one holds the same values as the shorter).
        Up to 7 probes in Python floats (:meth:`_test_arrays` in numpy: the same sums in the
        same order, numpy adds fewer than 8 values from left to right)."""
        if self.rows < 5:
            return False, None
        n = self.V.shape[1]
        if n > 7:
            return self._test_arrays()
        thr = self._thr.get(("list", n))
        if thr is None:
            thr = self._thr[("list", n)] = [1.0] + [self.threshold(k) for k in range(1, n + 1)]
        lim = 2 * self.rows
        best, ib = -1.0, 0
        for i, (srow, vrow) in enumerate(zip(self.S.tolist(), self.V.tolist())):
            if SCALES[i] > lim:
                break  # the scales increase
            T, k = 0.0, 0
            for s, v in zip(srow, vrow):
                if v > 1e-12:
                    T += (s.real * s.real + s.imag * s.imag) / v
                    k += 1
            if k:
                r = T / thr[k]
                if r != r:
                    return False, None  # NaN: numpy's argmax picks it, and it is not > 1
                if r > best:
                    best, ib = r, i
        if not best > 1.0:
            return False, None
        return True, min(SCALES[ib], self.rows)

    def _test_arrays(self):
        """:meth:`test` in numpy (any number of probes)."""
        V = self.V
        ok = V > 1e-12
        S = self.S
        with np.errstate(divide="ignore", invalid="ignore"):
            T = np.add.reduce(np.where(ok, (S.real * S.real + S.imag * S.imag) / np.where(ok, V, 1.0), 0.0), 1)
        k = np.add.reduce(ok, 1)
        use = (_SCALES <= 2 * self.rows) & (k > 0)
        if not use.any():
            return False, None
        r = np.where(use, T / self._thresholds(V.shape[1])[k], 0.0)
        i = int(np.argmax(r))  # the first of equal maxima, as the scan from short scales
        if not r[i] > 1.0:
            return False, None
        return True, min(int(SCALES[i]), self.rows)

    # ---- checkpoint
    def to_dict(self) -> dict:
        return {"p": self.p, "S": pack(self.S, "c16"), "V": pack(self.V), "rows": self.rows}

    @classmethod
    def from_dict(cls, d: dict) -> "ChangeDetector":
        cd = cls(d["p"])
        cd.S, cd.V, cd.rows = unpack(d["S"]), unpack(d["V"]), int(d["rows"])
        return cd
