"""Synchronous (order-tracked) sampling of a revolution and its first harmonics.

Between two keyphasor events the shaft turns 2 pi. The shaft angle is known at the events
only; in between, the event positions (fractional samples) are interpolated as a cubic
spline of the revolution count, e(u) with u = k at event k, which follows acceleration
during run-ups and coast-downs (a linear map would not: at 300 rpm and 1 Hz/s it errs by
about 2 degrees). Revolution k is resampled at N points of equal angle,

    theta_j = 2 pi j / N,   sample position e(k + j / N),   j = 0 .. N-1,

by linear interpolation between the raw samples, and the harmonic coefficients are

    X_m = (1/N) sum_j x(theta_j) exp(-i m theta_j),   m = 0, 1, 2.

For x = c + Re(z exp(i theta)) + Re(z2 exp(2 i theta)) this gives X_0 = c, X_1 = z / 2,
X_2 = z2 / 2 exactly (THEORY.md section 7: z = (A_pp / 2) exp(-i phi_lag)).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

#: harmonic orders computed per revolution
ORDERS = (0, 1, 2)

_CHUNK_POINTS = 1 << 20


def auto_points(samples_per_rev) -> np.ndarray:
    """Resampling points per revolution: the power of two >= the raw samples in it.

    N_k = 2^ceil(log2 M_k), clamped to 32 .. 16384, so no raw sample is skipped (the noise
    of every sample is averaged) and at most twice the raw work is done.
    """
    m = np.maximum(np.asarray(samples_per_rev, float), 1.0)
    return np.clip(2 ** np.ceil(np.log2(m)), 32, 16384).astype(np.int64)


def _runs(valid) -> list[tuple[int, int]]:
    """[(first, last + 1)] of the runs of consecutive valid revolutions."""
    v = np.concatenate([[False], np.asarray(valid, bool), [False]])
    d = np.diff(v.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _pieces(edges):
    """Cubic coefficients (4, r) of the event position over each revolution of a run,
    e(k + t) = ((c0 t + c1) t + c2) t + c3 for 0 <= t < 1 (not-a-knot cubic spline through the
    r + 1 events; a straight line between them for runs of fewer than 3 revolutions)."""
    if edges.size >= 4:
        return CubicSpline(np.arange(edges.size, dtype=float), edges, bc_type="not-a-knot").c
    d = np.diff(edges)
    return np.vstack([np.zeros_like(d), np.zeros_like(d), d, edges[:-1]])


def harmonics(X, start, end, valid, points) -> np.ndarray:
    """Harmonic coefficients X_0, X_1, X_2 of every channel and revolution.

    Parameters
    ----------
    X : ndarray, shape (P, n)
        P channels of n raw samples (any unit).
    start, end : ndarray, shape (R,)
        Fractional sample positions of the events bounding each revolution.
    valid : ndarray of bool, shape (R,)
        Revolutions to compute; consecutive valid revolutions share one spline.
    points : ndarray of int, shape (R,)
        Resampling points N per revolution (see :func:`auto_points`).

    Returns
    -------
    ndarray of complex, shape (P, R, 3)
        X_m for m = 0, 1, 2 (NaN for invalid revolutions), channel units.
    """
    X = np.asarray(X, float)
    P, n = X.shape
    R = np.asarray(start).size
    out = np.full((P, R, len(ORDERS)), np.nan + 0j)
    points = np.asarray(points, np.int64)
    for a, b in _runs(valid):
        C = _pieces(np.concatenate([start[a:b], end[b - 1: b]]))
        for N in np.unique(points[a:b]):
            N = int(N)
            T = np.arange(N) / N
            th = 2.0 * np.pi * T
            # basis [1, cos th, sin th, cos 2th, sin 2th] / N: X_m = (1/N) sum x e^{-i m th}
            B = np.column_stack([np.ones(N), np.cos(th), np.sin(th), np.cos(2 * th), np.sin(2 * th)]) / N
            ks = a + np.flatnonzero(points[a:b] == N)
            step = max(1, _CHUNK_POINTS // N)
            for c0 in range(0, ks.size, step):
                k = ks[c0:c0 + step]
                c = C[:, k - a]
                pos = ((c[0][:, None] * T + c[1][:, None]) * T + c[2][:, None]) * T + c[3][:, None]  # (nk, N)
                i0 = np.clip(pos.astype(np.int64), 0, n - 2)
                w = np.clip(pos - i0, 0.0, 1.0)
                x0 = X[:, i0]
                xs = x0 + (X[:, i0 + 1] - x0) * w  # (P, nk, N)
                h = xs @ B  # (P, nk, 5)
                out[:, k, 0] = h[..., 0]
                out[:, k, 1] = h[..., 1] - 1j * h[..., 2]
                out[:, k, 2] = h[..., 3] - 1j * h[..., 4]
    return out
