"""The circularity test: is the fitted rotation circular on every probe, as a hot spot's is?

A thermal mode turns the 1x phasor of every probe on a circle (THEORY.md section 7: z_j =
c_j + b_j exp(lambda t), one lambda for all probes). A vector oscillating along a line (a
load cycle) is the sum of two such rotations of equal size turning opposite ways, so over
part of its cycle the spiral model can fit it with one of them, at a likelihood ratio that
passes the rotation test. The model extended by a free counter-rotating part,

    z_j(t) = p_j + v_j phi(lambda, tau) + w_j conj(phi(lambda, tau)) [+ d_j X(t)],

tau = max(t - t_on, 0), fitted at the spiral fit's lambda and onset on each probe's rows
after its last dropout that could hide 1/8 turn (a rotation is seen, never inferred across
a dropout: a fit joining the two sides of a long one is an alias there, which the free
part would absorb), tells the two apart:
for a circular rotation w_j = 0, and 2 (RSS_spiral - RSS_extended) summed over the k
probes is chi2 with 2 k dof (a linear model at fixed lambda); along a line |w_j| = |v_j|
and the ratio is large. The state machine raises no rotation alarm while the ratio, divided
by the fit's misfit inflation, exceeds its chi2 quantile at ``p_suspect``
(docs/tracker.md, "Detection states").
"""

from __future__ import annotations

import numpy as np

from .projection import phi
from .quality import rows_seen

__all__ = ["counter_rotation_lr"]


def counter_rotation_lr(T, Z, W, onset: float, lam: complex, X=None, min_cells: int = 6):
    """Likelihood ratio of the spiral model against the same model with a free
    counter-rotating part, at fixed ``lam`` and ``onset``.

    Parameters
    ----------
    T, Z, W : ndarray (K, n)
        The window's cells: times (s), values (um, complex) and weights n / sigma^2
        (1/um^2, 0 for an empty cell).
    onset : float
        The fit's onset t_on, s.
    lam : complex
        The fit's lambda = alpha + i omega, 1/s.
    X : ndarray (K, q) or None
        Real speed columns of the fit (:mod:`monitor.tracking.speedterm`), one value per row.
    min_cells : int
        Probes with fewer cells (after their last dropout after the onset that could hide
        1/8 turn at Im(lam)) are left out.

    Returns
    -------
    (lr, k) : (float, int)
        sum_j 2 (RSS_j(w_j = 0) - RSS_j(w_j free)), dimensionless, and the number of probes
        in it (chi2 with 2 k dof when the rotation is circular).
    """
    lr, k = 0.0, 0
    for j in range(Z.shape[1]):
        m = rows_seen(W, T, j, lam.imag, onset)
        if m.size < min_cells:
            continue
        f = phi(lam, np.maximum(T[m, j] - onset, 0.0))
        cols = [np.ones_like(f), f]
        if X is not None:
            cols += [X[m, q].astype(complex) for q in range(X.shape[1])]
        w = np.sqrt(W[m, j])
        z = Z[m, j] * w
        rss = []
        for A in (np.column_stack(cols), np.column_stack(cols + [np.conj(f)])):
            Aw = A * w[:, None]
            c = np.linalg.lstsq(Aw, z, rcond=None)[0]
            r = z - Aw @ c
            rss.append(float(np.vdot(r, r).real))
        lr += 2.0 * max(rss[0] - rss[1], 0.0)
        k += 1
    return lr, k
