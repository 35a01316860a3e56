"""Cramer-Rao bound of the spiral model (THEORY.md section 8).

Model, probe j = 1..n, sample k::

    z_jk = c_j + b_j exp(lambda tau_k) + w_jk,   lambda = alpha + i omega,  tau_k = t_k - t0

with complex white noise of variance sigma_j^2 per sample (sigma_j^2 / 2 per real
component). The real parameters are, probe by probe, (Re c_j, Im c_j, Re b_j, Im b_j),
then (alpha, omega); alpha and omega are shared by the probes of one machine section.
The Fisher information is

    F = sum_jk (2 / sigma_j^2) Re( conj(d mu_jk / d theta)^T (d mu_jk / d theta) )

and the bound is F^-1. Because the model is holomorphic in (c, b, lambda) and the noise
is circular, var(alpha) = var(omega) exactly (THEORY.md section 8). With c known and
one probe the bound of omega has the closed form of Yao & Pandit (1995)::

    var(omega) >= sigma^2 S0 / (2 |b|^2 (S0 S2 - S1^2)),   S_n = sum_k tau_k^n exp(2 alpha tau_k)

which for alpha = 0 and unit spacing is Rife & Boorstyn's 6 sigma^2 / (|b|^2 N (N^2 - 1)).

>>> import numpy as np
>>> t = np.arange(100.0)
>>> r = crb(t, b=5.0, alpha=0.0, omega=2 * np.pi / 400, sigma=1.0, c_unknown=False)
>>> bool(np.isclose(r.var_omega, 6 / (25 * 100 * (100**2 - 1))))
True
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spiralwatch_errors import ModelError

__all__ = ["CRBResult", "crb", "crb_known_centre", "fisher_information", "parameter_names"]


def _ro(a):
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class CRBResult:
    """Cramer-Rao bound of (c_j, b_j, alpha, omega).

    Attributes
    ----------
    cov : ndarray (p, p)
        Bound on the covariance of the real parameters named in ``names``.
    names : tuple of str
        ``("re c[0]", "im c[0]", "re b[0]", "im b[0]", ..., "alpha", "omega")``;
        without the c entries when ``c_unknown`` is False.
    cov_alpha_omega : ndarray (2, 2)
        The (alpha, omega) block, 1/s^2 and rad^2/s^2.
    std_alpha : float
        1/s.
    std_omega : float
        rad/s.
    fisher : ndarray (p, p)
        The Fisher information.
    diagnostics : dict
        ``n_samples``, ``n_probes``, ``c_unknown``, ``condition`` (of F, after scaling).
    """

    cov: np.ndarray
    names: tuple
    cov_alpha_omega: np.ndarray
    std_alpha: float
    std_omega: float
    fisher: np.ndarray
    diagnostics: dict = field(default_factory=dict)

    @property
    def var_alpha(self) -> float:
        return float(self.cov_alpha_omega[0, 0])

    @property
    def var_omega(self) -> float:
        return float(self.cov_alpha_omega[1, 1])

    def to_dict(self) -> dict:
        return {"names": list(self.names), "cov": self.cov.tolist(), "std_alpha": self.std_alpha,
                "std_omega": self.std_omega, "diagnostics": dict(self.diagnostics)}


def parameter_names(n_probes: int, c_unknown: bool = True) -> tuple:
    """Names of the real parameters in the order of :func:`fisher_information`."""
    names = []
    for j in range(n_probes):
        if c_unknown:
            names += [f"re c[{j}]", f"im c[{j}]"]
        names += [f"re b[{j}]", f"im b[{j}]"]
    return tuple(names + ["alpha", "omega"])


def _inputs(t, b, sigma, mask, t0):
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ModelError(f"crb: t must be a 1-D array of at least 2 sample times, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ModelError("crb: t holds non-finite sample times")
    b = np.atleast_1d(np.asarray(b, dtype=complex))
    if b.ndim != 1:
        raise ModelError(f"crb: b must be a scalar or one complex value per probe, got shape {b.shape}")
    n = b.size
    sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (n,)).copy()
    if np.any(~(sigma > 0)):
        raise ModelError(f"crb: sigma={sigma.tolist()} um must be > 0")
    if mask is None:
        mask = np.ones((t.size, n), dtype=bool)
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (t.size, n):
            raise ModelError(f"crb: mask has shape {mask.shape}, expected (len(t), n_probes) = {(t.size, n)}")
    t0 = float(t[0]) if t0 is None else float(t0)
    return t - t0, b, sigma, mask


def fisher_information(t, b, alpha, omega, sigma, *, t0=None, mask=None, c_unknown=True) -> np.ndarray:
    """Fisher information of the real parameters of the spiral model.

    Parameters
    ----------
    t : array (N,)
        Sample times, s.
    b : complex or array of complex (n_probes,)
        Rotating part of each probe at ``t0``, um.
    alpha : float
        Growth rate, 1/s.
    omega : float
        Rotation rate, rad/s.
    sigma : float or array (n_probes,)
        Complex noise standard deviation per sample, um (E|w|^2 = sigma^2).
    t0 : float, optional
        Reference time of b (default ``t[0]``), s.
    mask : bool array (N, n_probes), optional
        Which probe has a sample at which time (default: all).
    c_unknown : bool
        Include the centres c_j as unknowns (the honest case); False gives the bound with
        c known.

    Returns
    -------
    ndarray (p, p), in the order of :func:`parameter_names`.
    """
    tau, b, sigma, mask = _inputs(t, b, sigma, mask, t0)
    n = b.size
    lam = complex(alpha, omega)
    E = np.exp(lam * tau)  # (N,)
    cols = []  # complex derivative columns, each (N, n) non-zero in one probe (or all for alpha, omega)
    zero = np.zeros((tau.size, n), dtype=complex)
    for j in range(n):
        if c_unknown:
            for d in (1.0 + 0j, 1j):
                col = zero.copy()
                col[:, j] = d
                cols.append(col)
        for d in (1.0 + 0j, 1j):
            col = zero.copy()
            col[:, j] = d * E
            cols.append(col)
    dl = (tau * E)[:, None] * b[None, :]  # d mu / d lambda
    cols.append(dl)  # d/d alpha
    cols.append(1j * dl)  # d/d omega
    J = np.stack([c[mask] for c in cols], axis=1)  # (M, p) complex
    w = np.broadcast_to(2.0 / sigma**2, mask.shape)[mask]  # 2 / sigma^2 per sample
    return np.real(J.conj().T @ (w[:, None] * J))


def crb(t, b, alpha, omega, sigma, *, t0=None, mask=None, c_unknown=True) -> CRBResult:
    """Cramer-Rao bound on (c_j, b_j, alpha, omega) for samples at times ``t``.

    Parameters are those of :func:`fisher_information`. The bound is the inverse of the
    full Fisher information (with c unknown by default: THEORY.md section 8 says the
    bound with c known is too optimistic for a tracker that must find the centre).

    Returns
    -------
    CRBResult
    """
    F = fisher_information(t, b, alpha, omega, sigma, t0=t0, mask=mask, c_unknown=c_unknown)
    d = np.sqrt(np.diag(F))
    if np.any(~(d > 0)):
        raise ModelError("crb: the Fisher information is singular (a probe without samples or b = 0)")
    Fs = F / np.outer(d, d)  # Jacobi scaling: the parameters span many decades
    try:
        cov = np.linalg.inv(Fs) / np.outer(d, d)
    except np.linalg.LinAlgError as err:
        raise ModelError("crb: the Fisher information is singular (fewer samples than parameters?)") from err
    n = np.atleast_1d(b).size
    cov_ao = cov[-2:, -2:]
    return CRBResult(cov=_ro(cov), names=parameter_names(n, c_unknown), cov_alpha_omega=_ro(cov_ao),
                     std_alpha=float(np.sqrt(cov_ao[0, 0])), std_omega=float(np.sqrt(cov_ao[1, 1])),
                     fisher=_ro(F), diagnostics={"n_samples": int(np.size(t)), "n_probes": int(n),
                                                 "c_unknown": bool(c_unknown),
                                                 "condition": float(np.linalg.cond(Fs))})


def crb_known_centre(t, b, alpha, sigma, *, t0=None) -> float:
    """Closed-form bound on var(omega) for one probe with c known (Yao & Pandit 1995).

    var(omega) >= sigma^2 S0 / (2 |b|^2 (S0 S2 - S1^2)),  S_n = sum tau^n exp(2 alpha tau)
    (THEORY.md section 8), rad^2/s^2.
    """
    tau, bb, sig, _ = _inputs(t, b, sigma, None, t0)
    if bb.size != 1:
        raise ModelError("crb_known_centre: the closed form is for one probe")
    g = np.exp(2.0 * alpha * tau)
    S0, S1, S2 = g.sum(), (tau * g).sum(), (tau**2 * g).sum()
    return float(sig[0] ** 2 * S0 / (2.0 * abs(bb[0]) ** 2 * (S0 * S2 - S1**2)))
