"""The circularity test (monitor.tracking.circularity) and the state machine's use of it."""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from monitor.tracking.circularity import counter_rotation_lr
from monitor.tracking.config import TrackerConfig
from monitor.tracking.states import CONFIRMED, STEADY, Deferred, StateMachine
from test_tracker_stages import _ev

P_S = 1800.0  # s
LAM = complex(math.log(0.8) / P_S, 2 * math.pi / P_S)  # forward, decaying to 0.8 per turn


def _cells(rng, n=3, K=120, sigma=0.5, t_end=0.6 * P_S, onset=0.1 * P_S, line=False, X=None):
    """(T, Z, W): K rows of n probes, a steady stretch then a spiral (or, with ``line``, an
    oscillation along a line of the same period)."""
    t = np.sort(rng.uniform(0.0, t_end, K))
    T = np.repeat(t[:, None], n, axis=1)
    c = rng.uniform(20, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b = rng.uniform(4, 8, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    tau = np.maximum(T - onset, 0.0)
    if line:
        d = np.exp(1j * rng.uniform(0, 2 * math.pi, n))  # each probe along its own line
        Z = c + d * np.abs(b) * np.sin(LAM.imag * tau)
    else:
        Z = c + b * (np.exp(LAM * tau) - 1.0)
    if X is not None:
        Z = Z + X @ (rng.normal(0, 2, (X.shape[1], n)) + 1j * rng.normal(0, 2, (X.shape[1], n)))
    Z = Z + sigma / math.sqrt(2) * (rng.standard_normal(Z.shape) + 1j * rng.standard_normal(Z.shape))
    return T, Z, np.full(Z.shape, 1.0 / sigma**2)


def test_a_circular_spiral_gives_chi2_with_2k_dof():
    rng = np.random.default_rng(3)
    lrs = []
    for _ in range(300):
        T, Z, W = _cells(rng)
        lr, k = counter_rotation_lr(T, Z, W, 0.1 * P_S, LAM)
        assert k == 3
        lrs.append(lr)
    # mean 6, std of the mean sqrt(12 / 300) = 0.2; the 99.9 % quantile exceeded about 0.3 times
    assert abs(np.mean(lrs) - 6.0) < 0.8, np.mean(lrs)
    assert np.mean(np.array(lrs) > chi2.isf(1e-3, 6)) < 0.02


def test_an_oscillation_along_a_line_is_not_circular():
    rng = np.random.default_rng(4)
    for _ in range(5):
        T, Z, W = _cells(rng, line=True)
        lr, k = counter_rotation_lr(T, Z, W, 0.1 * P_S, LAM)
        assert lr > chi2.isf(1e-8, 2 * k), lr


def test_speed_columns_are_profiled_out_and_thin_probes_left_out():
    rng = np.random.default_rng(5)
    K = 120
    u = np.linspace(-1.0, 1.0, K)
    X = np.column_stack([u, u**2])
    lrs = []
    for _ in range(100):
        T, Z, W = _cells(rng, K=K, X=X)
        lrs.append(counter_rotation_lr(T, Z, W, 0.1 * P_S, LAM, X=X)[0])
    assert abs(np.mean(lrs) - 6.0) < 1.2, np.mean(lrs)
    W[5:, 1] = 0.0  # probe 1 keeps 5 cells
    assert counter_rotation_lr(T, Z, W, 0.1 * P_S, LAM, X=X)[1] == 2


def test_only_the_rows_after_a_dropout_that_could_hide_an_eighth_turn_count():
    """A rotation is seen, never inferred across a dropout: a line oscillation before a
    dropout of 1/4 turn does not count; the same rows without the dropout do."""
    rng = np.random.default_rng(6)
    T, Zl, W = _cells(rng, t_end=1.2 * P_S, K=240, line=True)
    b = 6.0 * np.exp(1j * rng.uniform(0, 2 * math.pi, 3))
    Zs = 40.0 + b * (np.exp(LAM * np.maximum(T - 0.1 * P_S, 0.0)) - 1.0)
    Zs = Zs + 0.5 / math.sqrt(2) * (rng.standard_normal(T.shape) + 1j * rng.standard_normal(T.shape))
    before = T[:, 0] < 0.5 * P_S
    after = T[:, 0] >= 0.75 * P_S
    Z = np.where(before[:, None], Zl, Zs)
    assert counter_rotation_lr(T, Z, W, 0.1 * P_S, LAM)[0] > chi2.isf(1e-8, 6)
    Wg = np.where((before | after)[:, None], W, 0.0)  # the rows in between dropped out
    lr, k = counter_rotation_lr(T, Z, Wg, 0.1 * P_S, LAM)
    assert k == 3 and lr < chi2.isf(1e-4, 6), lr


def test_the_state_machine_raises_no_rotation_alarm_on_a_non_circular_rotation():
    cfg = TrackerConfig()
    q = chi2.isf(cfg.p_suspect, 6)
    sm = StateMachine(cfg)
    assert sm.step(_ev(k=3, circ=(q * 1.01, 3)))[0] == [] and sm.state == STEADY
    calls = []
    deferred = Deferred(lambda: calls.append(1) or (q * 0.99, 3))
    out, _ = sm.step(_ev(k=3, circ=deferred))
    assert [k for k, _ in out] == ["suspected", "confirmed"] and calls == [1]
    # a confirmed spiral is not tested again: its shape changing never ends it
    out, _ = sm.step(_ev(k=3, circ=(10 * q, 3)))
    assert out == [] and sm.state == CONFIRMED
    # not read when the other conditions fail
    sm2 = StateMachine(cfg)
    never = Deferred(lambda: calls.append(2) or (0.0, 3))
    sm2.step(_ev(k=3, z=1.0, circ=never))
    assert calls == [1] and sm2.state == STEADY
