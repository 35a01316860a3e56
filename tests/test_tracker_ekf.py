"""The tracker's fast EKF (monitor.tracking.ekf.FastEKF) against filterpy's
ExtendedKalmanFilter (SpiralEKF), the reference: the same equations, so the same numbers."""

import numpy as np
import pytest

from monitor.tracking.ekf import _H, FastEKF, SpiralEKF, _hx, residual, transition, transition_jacobian


def _state(rng, n):
    x = np.empty(4 * n + 2)
    x[: 4 * n] = rng.normal(0, 20, 4 * n)
    x[2 : 4 * n : 4] *= 0.01
    x[3 : 4 * n : 4] *= 0.01
    x[-2:] = 1e-4 * rng.normal(), 2e-3 * rng.normal()
    A = rng.normal(size=(4 * n + 2, 4 * n + 2))
    P = A @ A.T / A.shape[0] + 0.1 * np.eye(A.shape[0])  # a well-conditioned covariance
    P[-2:, :] *= 1e-3
    P[:, -2:] *= 1e-3
    return x, P


@pytest.mark.parametrize("n", [1, 3, 8])
@pytest.mark.filterwarnings("error::scipy.linalg.LinAlgWarning")
def test_fast_ekf_equals_filterpy(n):
    """30 predicts and updates (random probes, offsets in the bin, process noise) give the
    same x, P, y and S to 1e-12."""
    rng = np.random.default_rng(n)
    x, P = _state(rng, n)
    ref, fast = SpiralEKF(n), FastEKF(n)
    ref.x, ref.P = x.copy(), P.copy()
    fast.x, fast.P = x.copy(), P.copy()
    for _ in range(30):
        dt = float(rng.uniform(1, 60))
        q = np.abs(rng.normal(0, 1e-3, x.size))
        q[-2:] *= 1e-6  # lambda's random walk as small as the tracker's (it runs none): a walk of 1e-3
        # (1/s)^2 per step drove alpha to 0.04 /s, e^(alpha dt) ~ 10 per step, S to 1e17 (rcond 1e-18)
        ref.step(dt, np.diag(q))
        fast.step(dt, q)
        probes = sorted(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False).tolist())
        deltas = [float(rng.uniform(-5, 5)) if rng.random() < 0.7 else 0.0 for _ in probes]
        z = _hx(ref.x, probes, deltas) + rng.normal(0, 0.5, 2 * len(probes))
        rd = np.repeat(rng.uniform(0.01, 0.3, len(probes)), 2)
        ref.update(z, _H, _hx, R=np.diag(rd), args=(probes, deltas), hx_args=(probes, deltas), residual=residual)
        fast.update(z, probes, deltas, rd)
        scale = max(np.abs(ref.P).max(), 1e-300)
        np.testing.assert_allclose(fast.x, ref.x, rtol=1e-12, atol=1e-12 * np.abs(ref.x).max())
        assert np.abs(fast.P - ref.P).max() <= 1e-12 * scale
        np.testing.assert_allclose(fast.y, ref.y, rtol=1e-12, atol=1e-12 * np.abs(z).max())
        np.testing.assert_allclose(fast.S, ref.S, rtol=1e-12, atol=1e-12 * np.abs(ref.S).max())


def test_transition_jacobian_is_the_derivative():
    rng = np.random.default_rng(5)
    n = 3
    x, _ = _state(rng, n)
    dt = 40.0
    F = transition_jacobian(x, dt, n)
    h = 1e-6 * np.maximum(np.abs(x), 1e-3)
    Fn = np.column_stack([(transition(x + h[i] * np.eye(x.size)[i], dt, n) - transition(x - h[i] * np.eye(x.size)[i], dt, n))
                          / (2 * h[i]) for i in range(x.size)])
    np.testing.assert_allclose(F, Fn, rtol=1e-6, atol=1e-6 * np.abs(F).max())
