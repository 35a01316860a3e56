"""Stage: the growth of a confirmed spiral from turn to turn, and its limit cycle.

A spiral whose heat input saturates with the vibration (THEORY.md section 1; the paper's
limit circle at 3200 rpm) grows, then levels off on a closed curve. One exponential
model over the regime cannot say so: its alpha averages the growth and the plateau, and
a fit of the last turn alone is biased by the shape of the orbit (anisotropic bearings
make it an ellipse: c + a e^(i omega t) + a' e^(-i omega t), which no spiral fits). This
stage compares whole turns, which the ellipse's backward part leaves unchanged. It keeps
its own history, independent of the regimes (a misfitting orbit restarts them): while a
spiral is confirmed, the filter's bins are averaged into blocks of 1/32 of the period
confirmed when the history starts (the last 96 blocks; a block mean shrinks a circle's
radius by sinc(pi / 32) = 0.998). Over the last two turns of the current estimate P of
the period (blocks by their start time), with the centre c_j the mean of z_j over both
(exact for a closed orbit), the mean radius of each turn

    r_j,1 = mean |z_j - c_j| over [t - 2P, t - P],   r_j,2 = the same over [t - P, t]

gives the growth per turn g = r_2 / r_1 at the governing probe (the largest r_2), with
the standard error of ln g from the noise of the block means (var |z - c| = 1 / (2 W))
and from the coverage of a turn by its blocks (one block's deviation from the turn's
mean radius, over the number of blocks: the ends, gaps and the period's error).
Its ``confidence`` interval classifies:

* ``growing`` / ``decaying``: the interval of ln g lies above / below zero;
* ``limit cycle``: it lies within +-ln(1 + tol) (the amplitude changes by less than
  ``tol`` per turn: the vector has levelled off);
* ``unknown`` otherwise.

The limit cycle's radius at each probe is 2 r_j,2 (um pp: the orbit of the 1x vector
about its centre, peak to peak, as THEORY.md section 7 counts amplitudes) and its period
is P. Before two turns have been seen the stage has no verdict.
"""

from __future__ import annotations

import math

import numpy as np

LIMIT_CYCLE = "limit cycle"


BLOCKS = 32  # blocks per turn


class LimitCycle:
    """Block history of the last turns (per block: start time, and per probe the
    weight sum W = n / sigma^2, sum W z) and the last verdict: ``growth`` (label or None),
    ``radius_um_pp`` and ``radius_std_um_pp`` per probe (of the last turn), ``period_s``
    and the time ``t``."""

    def __init__(self):
        self.period_s = math.nan
        self.blocks = []  # [t_start, {probe: [sum w, sum w re, sum w im]}]
        self.forget()

    def forget(self):
        """Drop the verdict (the history stays)."""
        self.growth = None
        self.radius_um_pp = []
        self.radius_std_um_pp = []
        self.t = None
        self.turn_s = math.nan  # the period the verdict compared turns of, s

    def reset(self):
        """Drop the history and the verdict (the spiral is over)."""
        self.forget()
        self.period_s = math.nan
        self.blocks = []

    def add(self, tb, rows, sigma2, period_s):
        """One bin of a confirmed spiral: ``rows`` {probe: [n, t_mean, re, im]},
        ``sigma2(j)`` the noise variance (um^2); ``period_s`` the confirmed period, s (the
        block length is 1/32 of it when the history starts; a period 30 % away restarts it)."""
        P = float(period_s)
        if not (P > 0):
            return
        if not (abs(P / self.period_s - 1.0) <= 0.3):
            self.reset()
            self.period_s = P
        L = self.period_s / BLOCKS
        if not self.blocks or tb >= self.blocks[-1][0] + L:
            self.blocks.append([float(tb), {}])
            del self.blocks[: -3 * BLOCKS]
        cells = self.blocks[-1][1]
        for j, (n, _, re, im) in rows.items():
            w = n / sigma2(j)
            c = cells.setdefault(j, [0.0, 0.0, 0.0])
            c[0] += w
            c[1] += w * re
            c[2] += w * im

    def assess(self, t_now, n_probes, period_s, *, kg, tol, min_blocks=8):
        """Classify the last two turns of ``period_s`` (s, the current estimate) before
        ``t_now`` (s). ``kg`` is the normal quantile of the confidence, ``tol`` the
        limit-cycle tolerance per turn. Returns the label (None: the history covers fewer
        than two turns, or one has fewer than ``min_blocks`` blocks with data)."""
        self.forget()
        P = float(period_s)
        L = self.period_s / BLOCKS
        if not (P > 0 and L > 0) or not self.blocks or self.blocks[0][0] > t_now - 2 * P + 0.5 * L:
            return None
        K = len(self.blocks)
        W = np.zeros((K, n_probes))
        Z = np.zeros((K, n_probes), complex)
        tb = np.array([b[0] for b in self.blocks])
        for k, (_, cells) in enumerate(self.blocks):
            for j, (w, sr, si) in cells.items():
                if j < n_probes and w > 0:
                    W[k, j] = w
                    Z[k, j] = complex(sr, si) / w
        ok = (W > 0) & (tb >= t_now - 2 * P - 0.5 * L)[:, None]
        late = ok & (tb >= t_now - P - 0.5 * L)[:, None]
        early = ok & ~late
        n1, n2 = early.sum(0), late.sum(0)
        use = (n1 >= min_blocks) & (n2 >= min_blocks)
        if not use.any():
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where(ok, Z, 0).sum(0) / np.maximum(ok.sum(0), 1)  # the mean over both turns
            r = np.abs(Z - c)
            r1 = np.where(early, r, 0).sum(0) / np.maximum(n1, 1)
            r2 = np.where(late, r, 0).sum(0) / np.maximum(n2, 1)
            vr = np.where(ok, 0.5 / np.where(ok, W, 1.0), 0.0)  # radial variance of a block mean, um^2
            v1 = np.where(early, vr, 0).sum(0) / np.maximum(n1, 1) ** 2
            v2 = np.where(late, vr, 0).sum(0) / np.maximum(n2, 1) ** 2
            # a turn's blocks cover its phases only to within a block (ends, gaps, the period's
            # error): one block's deviation from the turn's mean radius, over the block count
            v1 = v1 + np.where(early, (r - r1) ** 2, 0).sum(0) / np.maximum(n1 - 1, 1) / np.maximum(n1, 1) ** 2
            v2 = v2 + np.where(late, (r - r2) ** 2, 0).sum(0) / np.maximum(n2 - 1, 1) / np.maximum(n2, 1) ** 2
        j = int(np.argmax(np.where(use, r2, -1.0)))
        if not (r1[j] > 0 and r2[j] > 0):
            return None
        lng = math.log(r2[j] / r1[j])
        sd = math.sqrt(v1[j] / r1[j] ** 2 + v2[j] / r2[j] ** 2)
        lo, hi = lng - kg * sd, lng + kg * sd
        lim = math.log(1.0 + tol)
        if lo > 0:
            label = "growing"
        elif hi < 0:
            label = "decaying"
        elif -lim < lo and hi < lim:
            label = LIMIT_CYCLE
        else:
            label = "unknown"
        self.growth, self.t, self.turn_s = label, float(t_now), P
        self.radius_um_pp = [float(2 * r2[k]) if use[k] else math.nan for k in range(n_probes)]
        self.radius_std_um_pp = [float(2 * math.sqrt(v2[k])) if use[k] else math.nan for k in range(n_probes)]
        return label

    def to_dict(self) -> dict:
        num = lambda v: [x if math.isfinite(x) else None for x in v]  # noqa: E731
        return {"growth": self.growth, "radius_um_pp": num(self.radius_um_pp),
                "radius_std_um_pp": num(self.radius_std_um_pp),
                "period_s": None if not math.isfinite(self.period_s) else self.period_s, "t": self.t,
                "turn_s": None if not math.isfinite(self.turn_s) else self.turn_s,
                "blocks": [[t, [[j, *c] for j, c in cells.items()]] for t, cells in self.blocks]}

    @classmethod
    def from_dict(cls, d: dict | None) -> "LimitCycle":
        lc = cls()
        if d:
            lc.growth, lc.t = d["growth"], d["t"]
            lc.radius_um_pp = [math.nan if x is None else x for x in d["radius_um_pp"]]
            lc.radius_std_um_pp = [math.nan if x is None else x for x in d["radius_std_um_pp"]]
            lc.period_s = math.nan if d["period_s"] is None else d["period_s"]
            lc.turn_s = math.nan if d.get("turn_s") is None else d["turn_s"]
            lc.blocks = [[t, {int(c[0]): [c[1], c[2], c[3]] for c in cells}] for t, cells in d.get("blocks", [])]
        return lc
