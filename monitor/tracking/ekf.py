"""The extended Kalman filter of the spiral model (filterpy), in its kinematic state form.

    p_j' = v_j,  v_j' = lambda v_j,  lambda' = 0          (p_j = z_j, v_j = lambda r_j)
    x = [Re p_1, Im p_1, Re v_1, Im v_1, ..., alpha, omega]  (4 n + 2 real states)

Over a step dt the transition is exact: p <- p + phi(lambda, dt) v, v <- exp(lambda dt) v.
The measurement of a probe's bin mean at t_b + delta is z_j = p_j + phi(lambda, delta) v_j.
"""

from __future__ import annotations

import cmath

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg import inv as _inv

from .packing import pack, unpack

__all__ = ["FastEKF", "SpiralEKF", "transition", "transition_jacobian", "residual"]

# =========================================================================== filter mathematics


def _phi1(lam, tau):
    """Scalar phi(lambda, tau) = (e^(lambda tau) - 1) / lambda (pure Python, hot path)."""
    x = lam * tau
    if abs(x) < 1e-4:
        return tau * (1 + x * (0.5 + x * (1 / 6 + x / 24)))
    return (cmath.exp(x) - 1) / lam


def _dphi1(lam, tau):
    """Scalar d phi / d lambda = tau^2 (x e^x - e^x + 1) / x^2, x = lambda tau."""
    x = lam * tau
    if abs(x) < 0.02:
        return tau * tau * (0.5 + x * (1 / 3 + x * (1 / 8 + x * (1 / 30 + x * (1 / 144 + x / 840)))))
    return tau * tau * (cmath.exp(x) * (x - 1) + 1) / (x * x)


def _cm(w):
    """2 x 2 real matrix of multiplication by the complex number w."""
    return np.array([[w.real, -w.imag], [w.imag, w.real]])


def _lam_scalars(x, dt):
    """lambda, e^(lambda dt) and phi(lambda, dt) of the state x (the scalars of f and F)."""
    lam = complex(x[-2], x[-1])
    return lam, cmath.exp(lam * dt), _phi1(lam, dt)


def _velocities(x, n):
    """v_j of the state x (complex, n)."""
    return x[2 : 4 * n : 4] + 1j * x[3 : 4 * n : 4]


def _transition(x, dt, n, lam, E, F1, v=None):
    p = x[0 : 4 * n : 4] + 1j * x[1 : 4 * n : 4]
    v = _velocities(x, n) if v is None else v
    p = p + F1 * v  # p(t + dt) = p + phi(lambda, dt) v
    v = E * v  # v(t + dt) = exp(lambda dt) v
    out = np.empty_like(x)
    out[0 : 4 * n : 4] = p.real
    out[1 : 4 * n : 4] = p.imag
    out[2 : 4 * n : 4] = v.real
    out[3 : 4 * n : 4] = v.imag
    out[-2:] = x[-2:]
    return out


def _jacobian(x, dt, n, lam, E, F1, v=None):
    F2 = _dphi1(lam, dt)  # d phi / d lambda
    m = 4 * n + 2
    F = _eye(m)
    v = _velocities(x, n) if v is None else v
    dp = (v * F2).tolist()  # d p(t+dt) / d lambda
    dv = (v * dt * E).tolist()  # d v(t+dt) / d lambda
    # per probe the 16 entries of F that are not those of I (_JAC_IDX): dp/dv = phi and
    # dv/dv = e^(lambda dt) (2 x 2 real blocks of multiplication), d/d alpha, d/d omega
    blk = [F1.real, F1.real, -F1.imag, F1.imag, E.real, E.real, -E.imag, E.imag]
    vals = []
    for a, b in zip(dp, dv):
        vals += blk
        vals += (a.real, a.imag, -a.imag, a.real, b.real, b.imag, -b.imag, b.real)
    F.put(_JAC_IDX[n], vals)
    return F


_EYE = {}


def _eye(m):
    """A new identity matrix m x m (a copy of a cached one)."""
    e = _EYE.get(m)
    if e is None:
        e = _EYE[m] = np.eye(m)
    return e.copy()


def transition(x, dt, n):
    """f(x): the exact state transition over dt (p <- p + phi v, v <- e^(lambda dt) v)."""
    return _transition(x, dt, n, *_lam_scalars(x, dt))


def transition_jacobian(x, dt, n):
    """F = df/dx at x (real (4n+2) x (4n+2))."""
    return _jacobian(x, dt, n, *_lam_scalars(x, dt))


class _JacIdx(dict):
    """Flat indices into F of the entries ``transition_jacobian`` sets, per n probes
    (rows k..k+3 of probe j, k = 4 j; the last two columns are alpha and omega)."""

    def __missing__(self, n):
        m = 4 * n + 2
        rc = []
        for j in range(n):
            k = 4 * j
            rc += [(k, k + 2), (k + 1, k + 3), (k, k + 3), (k + 1, k + 2),
                   (k + 2, k + 2), (k + 3, k + 3), (k + 2, k + 3), (k + 3, k + 2),
                   (k, m - 2), (k + 1, m - 2), (k, m - 1), (k + 1, m - 1),
                   (k + 2, m - 2), (k + 3, m - 2), (k + 2, m - 1), (k + 3, m - 1)]
        self[n] = v = np.array([r * m + c for r, c in rc])
        return v


_JAC_IDX = _JacIdx()


def residual(z, h):
    """Innovation z - h(x). The state and measurements are Cartesian (Re, Im) phasor
    components, so no phase wrap arises; this is the one place it would be handled."""
    return z - h


def _real_cov(C):
    """Real covariance of (Re u_1, Im u_1, ...) for a proper complex vector u with
    E[du du^H] = C (and E[du du^T] = 0)."""
    m = C.shape[0]
    R = np.empty((2 * m, 2 * m))
    R[0::2, 0::2] = C.real / 2
    R[1::2, 1::2] = C.real / 2
    R[0::2, 1::2] = -C.imag / 2
    R[1::2, 0::2] = C.imag / 2
    return R


def _complex_cov(P, ia, ib):
    """E[du_a conj(du_b)] of two complex state components whose real parts sit at ia, ib."""
    it = P.item  # Python floats: the same sums as of numpy's scalars
    return complex(it(ia, ib) + it(ia + 1, ib + 1), it(ia + 1, ib) - it(ia, ib + 1))


def _psd(P):
    """Symmetric positive semi-definite part of P (eigenvalues clipped at 0): a covariance
    assembled from a fit with an ill-conditioned Fisher matrix may lose a little of it."""
    P = 0.5 * (P + P.T)
    d = np.diag(P)
    if np.all(d >= 0):
        try:
            np.linalg.cholesky(P + np.eye(P.shape[0]) * (1e-12 * max(d.max(), 1e-300)))
            return P
        except np.linalg.LinAlgError:
            pass
    w, V = np.linalg.eigh(P)
    return (V * np.clip(w, 0.0, None)) @ V.T


class SpiralEKF(ExtendedKalmanFilter):
    """filterpy EKF with the exact spiral transition (:func:`transition`) as f(x)."""

    def __init__(self, n_probes: int):
        super().__init__(dim_x=4 * n_probes + 2, dim_z=2 * n_probes)
        self.n = n_probes
        self.dt = 0.0

    def predict_x(self, u=0):
        self.x = transition(self.x, self.dt, self.n)  # x = f(x, dt)

    def step(self, dt, Q):
        """Predict over dt: F at the prior x, then x = f(x), P = F P F^T + Q (filterpy)."""
        self.F = transition_jacobian(self.x, dt, self.n)
        self.dt = dt
        self.Q = Q
        self.predict()


try:  # scipy.linalg.inv's own kernel, called without its argument handling (same arithmetic)
    from scipy.linalg import _batched_linalg
    from scipy.linalg._basic import _format_emit_errors_warnings

    def _inv_fast(S):
        """scipy.linalg.inv(S, check_finite=False) of a C-contiguous float64 S: the same call
        of the same kernel (structure detected, no overwrite), errors and warnings the same."""
        out, err = _batched_linalg._inv(S, -1, False, False)
        if err:
            _format_emit_errors_warnings(err)
        return out

    if not np.array_equal(_inv_fast(np.array([[2.0, 1.0], [1.0, 3.0]])),
                          _inv(np.array([[2.0, 1.0], [1.0, 3.0]]), check_finite=False)):
        raise ImportError("scipy's inverse kernel is not the one scipy.linalg.inv calls")
except (ImportError, AttributeError, TypeError, ValueError):  # another scipy: the public function
    def _inv_fast(S):
        return _inv(S, check_finite=False)


class FastEKF:
    """The same filter as :class:`SpiralEKF` without filterpy's per-call overhead (deep
    copies, scipy's checked inverse, full Q and R matrices): the tracker's hot path. The
    equations are filterpy's, line by line (tests/test_tracker_ekf.py checks that both
    agree to 1e-12; the only differences are exact: adding a diagonal Q or R, and K R as
    a column scaling)::

        predict:  F = df/dx(x),  x = f(x),  P = F P F^T + Q          (Q diagonal)
        update:   S = H P H^T + R,  K = P H^T S^-1,  y = z - h(x),  x = x + K y,
                  P = (I - K H) P (I - K H)^T + K R K^T               (Joseph form; R diagonal)
    """

    def __init__(self, n_probes: int):
        self.n = n_probes
        m = 4 * n_probes + 2
        self.x = np.zeros(m)
        self.P = np.eye(m)
        self._I = np.eye(m)
        self.y = self.S = None

    def step(self, dt, q_diag):
        """Predict over dt with the diagonal process noise ``q_diag``."""
        x, n = self.x, self.n
        sc = _lam_scalars(x, dt)  # F at the prior x, then x = f(x): the scalars and v are shared
        v = _velocities(x, n)
        F = _jacobian(x, dt, n, *sc, v=v)
        self.x = _transition(x, dt, n, *sc, v=v)
        P = F @ self.P @ F.T
        P.flat[:: P.shape[0] + 1] += q_diag  # + Q (diagonal)
        self.P = P

    def update(self, z, probes, deltas, r_diag):
        """Update with the bin means z (Re, Im per probe in ``probes``) at t_b + deltas."""
        hx, H = _hx_H(self.x, probes, deltas)
        P = self.P
        PHT = P @ H.T
        S = H @ PHT
        S.flat[:: S.shape[0] + 1] += r_diag  # + R (diagonal)
        K = PHT @ _inv_fast(S)  # filterpy's inverse (scipy), without its checks
        self.S = S
        self.y = residual(z, hx)
        self.x = self.x + K @ self.y
        I_KH = self._I - K @ H
        self.P = I_KH @ P @ I_KH.T + (K * r_diag) @ K.T


def _hx_H(x, probes, deltas):
    """(h(x), H = dh/dx) together (:func:`_hx`, :func:`_H`: the same values, phi computed once)."""
    lam = complex(x[-2], x[-1])
    m = x.size
    out = np.empty(2 * len(probes))
    H = np.zeros((2 * len(probes), m))
    for i, (j, dl) in enumerate(zip(probes, deltas)):
        k = 4 * j
        p = complex(x[k], x[k + 1])
        H[2 * i, k] = H[2 * i + 1, k + 1] = 1.0
        if dl:
            v = complex(x[k + 2], x[k + 3])
            f = _phi1(lam, dl)
            z = p + f * v
            H[2 * i, k + 2], H[2 * i, k + 3], H[2 * i + 1, k + 2], H[2 * i + 1, k + 3] = f.real, -f.imag, f.imag, f.real
            d = v * _dphi1(lam, dl)
            H[2 * i, m - 2], H[2 * i + 1, m - 2], H[2 * i, m - 1], H[2 * i + 1, m - 1] = d.real, d.imag, -d.imag, d.real
        else:
            z = p
        out[2 * i], out[2 * i + 1] = z.real, z.imag
    return out, H


def _hx(x, probes, deltas):
    """h(x): bin means z_j at t_b + delta_j, z_j = p_j + phi(lambda, delta_j) v_j."""
    lam = complex(x[-2], x[-1])
    out = np.empty(2 * len(probes))
    for i, (j, dl) in enumerate(zip(probes, deltas)):
        k = 4 * j
        p = complex(x[k], x[k + 1])
        v = complex(x[k + 2], x[k + 3])
        z = p + _phi1(lam, dl) * v if dl else p
        out[2 * i], out[2 * i + 1] = z.real, z.imag
    return out


def _H(x, probes, deltas):
    """H = dh/dx."""
    lam = complex(x[-2], x[-1])
    m = x.size
    H = np.zeros((2 * len(probes), m))
    for i, (j, dl) in enumerate(zip(probes, deltas)):
        k = 4 * j
        H[2 * i, k] = H[2 * i + 1, k + 1] = 1.0
        if dl:
            f = _phi1(lam, dl)
            H[2 * i : 2 * i + 2, k + 2 : k + 4] = _cm(f)
            d = complex(x[k + 2], x[k + 3]) * _dphi1(lam, dl)
            H[2 * i : 2 * i + 2, m - 2] = d.real, d.imag
            H[2 * i : 2 * i + 2, m - 1] = -d.imag, d.real
    return H


def ekf_to_dict(ekf) -> dict:
    """x and P of the filter, exact (the rest of filterpy's attributes is per step)."""
    return {"n": ekf.n, "x": pack(ekf.x), "P": pack(ekf.P)}


def ekf_from_dict(d: dict) -> FastEKF:
    ekf = FastEKF(d["n"])
    ekf.x, ekf.P = unpack(d["x"]), unpack(d["P"])
    return ekf
