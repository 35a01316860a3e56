"""Stage: the noise of each probe, estimated robustly and without a model.

For three consecutive samples of a probe the residual of linear interpolation,
e = z_k - (a z_{k-1} + (1 - a) z_{k+1}), a = h2 / (h1 + h2), has variance
sigma^2 (1 + a^2 + (1 - a)^2) for complex white noise of variance sigma^2 and is blind to
a constant or a linear drift. |e|^2 / (1 + a^2 + (1 - a)^2) is then exponential with mean
sigma^2, so sigma^2 = median / ln 2 (the median ignores outliers and steps: up to about
15 % of bad samples, each spoiling three values).

Every valid sample feeds the estimate, whether or not the filter's gate accepts it: the
estimate does not depend on the filter being right, so it cannot lock (a too small noise
would gate out the very samples that would correct it). It starts robustly: no value
before ``n_start`` second differences (a median of at least 5), and while a probe has few
values its estimate is shrunk towards the one pooled over all probes.
"""

from __future__ import annotations

import math

import numpy as np

from .packing import pack, unpack

LN2 = math.log(2.0)


class NoiseEstimator:
    """Complex noise variance per probe, um^2 (E|w|^2 = sigma^2).

    Parameters
    ----------
    max_span_s : float
        Three samples further apart than this (s) give no value (a drift is no longer
        linear over them).
    ring : int
        Values kept per probe (float32; the median of the last ``ring``).
    n_start : int
        Values needed before a probe (or the pool) has an estimate.
    refresh : int
        Once a probe has ``ring`` values, its median is recomputed every ``refresh`` values.
    """

    def __init__(self, max_span_s: float, ring: int = 128, n_start: int = 5, refresh: int = 16):
        self.max_span_s = float(max_span_s)
        self.ring = int(ring)
        self.n_start = int(n_start)
        self.refresh = int(refresh)
        self.reset()

    def reset(self):
        self._vals = []  # per probe: float32 ring of values
        self._pos = []  # next write position once full
        self._n = []  # values seen in total
        self._new = []  # values since the last median
        self._s2 = []  # own estimate (None before n_start values)
        self._nlast = []  # per probe: how many of the last two samples are held (0, 1, 2)
        self._last = []  # per probe: [t0, z0, t1, z1], the last two samples (oldest first)
        self.pool = None  # estimate pooled over the probes (None before n_start values)

    def add_probe(self) -> int:
        self._vals.append(np.zeros(self.ring, np.float32))
        self._pos.append(0)
        self._n.append(0)
        self._new.append(0)
        self._s2.append(None)
        self._nlast.append(0)
        self._last.append([None, None, None, None])
        return len(self._n) - 1

    @property
    def n_probes(self) -> int:
        return len(self._n)

    def count(self, j: int) -> int:
        """Second differences seen for probe j."""
        return self._n[j]

    def update(self, j: int, t: float, z: complex):
        """Feed one valid sample of probe j (s, um)."""
        last = self._last[j]
        k = self._nlast[j]
        if k < 2:
            last[2 * k] = t
            last[2 * k + 1] = z
            self._nlast[j] = k + 1
            return
        t0, z0, t1, z1 = last
        last[0] = t1
        last[1] = z1
        last[2] = t
        last[3] = z
        h1, h2 = t1 - t0, t - t1
        if not (h1 > 0 and h2 > 0 and t - t0 <= self.max_span_s):
            return
        a = h2 / (h1 + h2)
        e = z1 - (a * z0 + (1 - a) * z)
        u = (e.real * e.real + e.imag * e.imag) / (1 + a * a + (1 - a) * (1 - a))
        # the value into probe j's ring (and its median, every ``refresh`` values once full)
        n = self._n[j]
        R = self.ring
        vals = self._vals[j]
        if n < R:
            vals[n] = u
        else:
            p = self._pos[j]
            vals[p] = u
            self._pos[j] = p + 1 if p + 1 < R else 0
        n += 1
        self._n[j] = n
        new = self._new[j] + 1
        if n >= self.n_start and (n < R or new >= self.refresh):
            self._s2[j] = _median(vals[: min(n, R)]) / LN2
            new = 0
        self._new[j] = new
        if n < 32:
            # the pool, while this probe is young: the median of all values of all probes
            allv = np.concatenate([v[: min(m, R)] for v, m in zip(self._vals, self._n)])
            if allv.size >= self.n_start:
                self.pool = _median(allv) / LN2

    def sigma2(self, j: int):
        """Estimate for probe j, um^2, or None before there is one. A probe with fewer than
        32 values of its own is shrunk towards the pool: (n s2 + 16 pool) / (n + 16)."""
        s2 = self._s2[j]
        pool = self.pool
        n = self._n[j]
        if pool is not None and n < 32:
            return pool if s2 is None else (n * s2 + 16 * pool) / (n + 16)
        return s2

    def ready(self, j: int) -> bool:
        """True once probe j has an estimate (its own or the pool's)."""
        return self._s2[j] is not None or self.pool is not None

    # ---- checkpoint
    def to_dict(self) -> dict:
        R = self.ring
        return {"ring": R, "n_start": self.n_start, "refresh": self.refresh, "max_span_s": self.max_span_s,
                "vals": pack(np.stack(self._vals) if self._vals else np.zeros((0, R)), "f4"),
                "pos": list(self._pos), "n": list(self._n), "new": list(self._new), "s2": list(self._s2),
                "last": [[[last[2 * i], last[2 * i + 1].real, last[2 * i + 1].imag] for i in range(k)]
                         for last, k in zip(self._last, self._nlast)], "pool": self.pool}

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseEstimator":
        ne = cls(d["max_span_s"], ring=d["ring"], n_start=d["n_start"], refresh=d["refresh"])
        vals = unpack(d["vals"])
        ne._vals = [vals[j].copy() for j in range(vals.shape[0])]
        ne._pos, ne._n, ne._new, ne._s2 = list(d["pos"]), list(d["n"]), list(d["new"]), list(d["s2"])
        ne._nlast = [len(last) for last in d["last"]]
        ne._last = [[v for (t, re, im) in last for v in (t, complex(re, im))] + [None, None] * (2 - len(last))
                    for last in d["last"]]
        ne.pool = d["pool"]
        return ne


def _median(a) -> float:
    """float(np.median(a)) of a finite 1-d float32 array, without np.median's general-axis
    and NaN handling: the same order statistics, and the middle pair's mean as np.mean
    forms it (a float32 sum, halved in float32): identical values."""
    h = a.size // 2
    if a.size % 2:
        return float(np.partition(a, h)[h])
    q = np.partition(a, (h - 1, h))
    return float((q[h - 1] + q[h]) / 2)
