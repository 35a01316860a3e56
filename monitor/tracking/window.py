"""Stages: binning of the samples, and the window of bins kept for refits.

Samples are averaged in time bins (``bin_s``, at most a few degrees of rotation of the
fastest spiral). For each probe a bin keeps the count, the mean time and the mean z; the
bin also keeps the mean speed. A closed bin becomes a *row* of the window.

The window holds the rows of the current regime. The part of it before the regime's
onset (all of it while the vector is steady) is, under every model the tracker fits,
a constant vector, so neighbouring rows there can be merged into one (count-weighted
means) without changing the fit of a constant. The window merges them with a
resolution proportional to their age: a row older than the newest ``fine`` rows may
span up to 1 / ``resolution`` of its age. The onset searches look at times geometric
back from now, so this keeps what they need, and the window of a steady vector holds
about fine + resolution ln(window / fine bins) rows (about 100) instead of thousands:
refits stay cheap and a checkpoint stays small.
"""

from __future__ import annotations

import bisect
import math
from itertools import chain

import numpy as np

from .packing import pack, unpack


class Binner:
    """The open bin: per probe [count, sum t, sum Re z, sum Im z]; speeds summed."""

    def __init__(self, bin_s: float):
        self.bin_s = float(bin_s)
        self.t0 = None
        self.t_end = math.inf  # t0 + bin_s while a bin is open: a finite sample at or after it closes the bin
        self.cells = {}
        self.speed = [0, 0.0]

    @property
    def open(self) -> bool:
        return self.t0 is not None

    def due(self, t: float) -> bool:
        """A sample at t closes the open bin."""
        return self.t0 is not None and t >= self.t_end

    def add(self, j: int, t: float, z: complex, speed: float | None = None):
        if self.t0 is None:
            self.t0 = t
            self.t_end = t + self.bin_s
        c = self.cells.get(j)
        if c is None:
            self.cells[j] = [1, t, z.real, z.imag]
        else:
            c[0] += 1
            c[1] += t
            c[2] += z.real
            c[3] += z.imag
        if speed is not None:
            sp = self.speed
            sp[0] += 1
            sp[1] += speed

    def close(self):
        """(bin mean time, {probe: [n, t_mean, re, im]}, mean speed or None), or None for
        an empty bin; the binner is empty afterwards."""
        cells, spd = self.cells, self.speed
        self.t0, self.t_end, self.cells, self.speed = None, math.inf, {}, [0, 0.0]
        if not cells:
            return None
        rows, ntot, stot = {}, 0, 0.0
        for j, (n, st, sr, si) in cells.items():
            rows[j] = [n, st / n, sr / n, si / n]
            ntot += n
            stot += st
        return stot / ntot, rows, (spd[1] / spd[0] if spd[0] else None)

    def to_dict(self) -> dict:
        return {"bin_s": self.bin_s, "t0": self.t0, "cells": {str(j): list(c) for j, c in self.cells.items()},
                "speed": list(self.speed)}

    @classmethod
    def from_dict(cls, d: dict) -> "Binner":
        b = cls(d["bin_s"])
        b.t0 = d["t0"]
        b.t_end = b.t0 + b.bin_s if b.t0 is not None else math.inf
        b.cells = {int(j): list(c) for j, c in d["cells"].items()}
        b.speed = list(d["speed"])
        return b


class Window:
    """Rows of the current regime: ``t`` (row mean times, increasing), ``cells`` (per row
    {probe: [n, t_mean, re, im]}) and ``speed`` (per row [n, mean rpm])."""

    def __init__(self, bin_s: float, fine: int = 48, resolution: float = 12.0):
        self.bin_s = float(bin_s)
        self.fine = int(fine)
        self.resolution = float(resolution)
        self.t = []
        self.cells = []
        self.speed = []
        self.span = []  # per row: time of its oldest merged bin (== t for a plain row)

    def __len__(self):
        return len(self.t)

    def append(self, tb: float, rows: dict, speed=None, n_speed: int = 0):
        if self.t and tb <= self.t[-1]:
            tb = self.t[-1] + 1e-6  # rows stay ordered (re-inserted step samples may be older)
        self.t.append(tb)
        self.cells.append(rows)
        self.speed.append([n_speed if speed is not None else 0, speed if speed is not None else 0.0])
        self.span.append(tb)
        return tb

    def index(self, t: float) -> int:
        """First row at or after t."""
        return bisect.bisect_left(self.t, t)

    def drop_before(self, k: int):
        if k > 0:
            del self.t[:k], self.cells[:k], self.speed[:k], self.span[:k]

    def drop_probe(self, j: int):
        for c in self.cells:
            c.pop(j, None)

    def compact(self, t_now: float, t_protect: float):
        """Merge rows that end before ``t_protect`` (the onset of a moving regime) and are
        older than the newest ``fine`` rows, so that a row spans at most
        max(bin, age / resolution) (see the module docstring)."""
        K = len(self.t) - self.fine
        if K < 2:
            return
        T, C, S, A = [], [], [], []
        i = 0
        while i < K:
            tb, cells, sp, a0 = self.t[i], self.cells[i], self.speed[i], self.span[i]
            while (i + 1 < K and self.t[i + 1] < t_protect
                   and self.t[i + 1] - a0 <= max(self.bin_s, (t_now - self.t[i + 1]) / self.resolution)):
                i += 1
                tb, cells, sp = _merge(tb, cells, sp, self.t[i], self.cells[i], self.speed[i])
            T.append(tb)
            C.append(cells)
            S.append(sp)
            A.append(a0)
            i += 1
        if len(T) < K:
            self.t[:K], self.cells[:K], self.speed[:K], self.span[:K] = T, C, S, A

    def arrays(self, k0: int, n: int):
        """(T, Z, N) of the rows from k0 on for n probes (T filled with the row time where
        a probe has no cell, N the sample counts)."""
        rows = self.cells[k0:]
        K = len(rows)
        T = np.empty((K, n))
        T[:] = np.asarray(self.t[k0:])[:, None]
        Z = np.zeros((K, n), complex)
        N = np.zeros((K, n))
        for r, cells in enumerate(rows):
            for j, (cnt, tm, re, im) in cells.items():
                T[r, j] = tm
                Z[r, j] = complex(re, im)
                N[r, j] = cnt
        return T, Z, N

    def speed_change(self, k0: int, blocks: int = 8):
        """(change, standard error) of the mean speed over the rows from k0 on, rpm: the
        range of the means of ``blocks`` blocks of equal sample counts, and the standard
        error of a block mean from the scatter of the row means. (0, inf) without speeds."""
        sp = [s for s in self.speed[k0:] if s[0] > 0]
        blocks = min(blocks, len(sp) // 2)
        if blocks < 2:
            return 0.0, float("inf")
        n = np.array([s[0] for s in sp], float)
        w = np.array([s[1] for s in sp])
        cum = np.cumsum(n)
        edges = np.searchsorted(cum, cum[-1] * np.arange(1, blocks) / blocks)
        parts = np.split(np.arange(len(sp)), edges)
        means = np.array([np.average(w[p], weights=n[p]) for p in parts if p.size])
        # scatter of one sample about its row: from neighbouring row means of the newest rows,
        # which are never merged (a slow ramp cancels; merged rows span long times)
        ww, nn = w[-self.fine:], n[-self.fine:]
        d = np.diff(ww)
        s1 = float(np.sqrt(np.median(d * d) / 0.455 / np.mean(1.0 / nn[1:] + 1.0 / nn[:-1]))) if d.size else 0.0
        se = s1 / np.sqrt(max(cum[-1] / blocks, 1.0))
        return float(means.max() - means.min()), float(se)

    # ---- checkpoint
    def to_dict(self, n: int) -> dict:
        K = len(self.t)
        N = np.zeros((K, n))
        TZ = np.zeros((K, n, 3))
        lens = np.fromiter(map(len, self.cells), np.int64, K)
        cnt = int(lens.sum())
        if cnt:
            j = np.fromiter(chain.from_iterable(map(dict.keys, self.cells)), np.int64, cnt)
            idx = np.repeat(np.arange(K, dtype=np.int64) * n, lens) + j
            v = np.fromiter(chain.from_iterable(chain.from_iterable(map(dict.values, self.cells))), float,
                            4 * cnt).reshape(cnt, 4)
            N.flat[idx] = v[:, 0]
            TZ.reshape(K * n, 3)[idx] = v[:, 1:]
        sp = np.fromiter(chain.from_iterable(self.speed), float, 2 * K).reshape(K, 2)
        return {"bin_s": self.bin_s, "fine": self.fine, "resolution": self.resolution, "t": pack(self.t),
                "span": pack(self.span), "n": pack(N, "i8"), "tz": pack(TZ), "speed": pack(sp)}

    @classmethod
    def from_dict(cls, d: dict) -> "Window":
        w = cls(d["bin_s"], fine=d["fine"], resolution=d["resolution"])
        w.t = unpack(d["t"]).tolist()
        w.span = unpack(d["span"]).tolist()
        N, TZ = unpack(d["n"]), unpack(d["tz"])
        w.cells = [{j: [int(N[r, j]), float(TZ[r, j, 0]), float(TZ[r, j, 1]), float(TZ[r, j, 2])]
                    for j in range(N.shape[1]) if N[r, j] > 0} for r in range(N.shape[0])]
        sp = unpack(d["speed"])
        w.speed = [[int(a), float(b)] for a, b in sp]
        return w


def _merge(t1, c1, s1, t2, c2, s2):
    """Count-weighted merge of two rows."""
    cells = {j: list(c) for j, c in c1.items()}
    n1 = sum(c[0] for c in c1.values())
    n2 = sum(c[0] for c in c2.values())
    for j, (n, tm, re, im) in c2.items():
        c = cells.get(j)
        if c is None:
            cells[j] = [n, tm, re, im]
        else:
            m = c[0] + n
            cells[j] = [m, (c[0] * c[1] + n * tm) / m, (c[0] * c[2] + n * re) / m, (c[0] * c[3] + n * im) / m]
    tb = (n1 * t1 + n2 * t2) / max(n1 + n2, 1)
    ns = s1[0] + s2[0]
    sp = [ns, (s1[0] * s1[1] + s2[0] * s2[1]) / ns if ns else 0.0]
    return tb, cells, sp
