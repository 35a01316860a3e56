"""The per-bin fast paths of the tracker against the plain formulas they replace: the
deferred estimate (its arrays computed when first read), the change detector's test."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from monitor.io.records import Sample
from monitor.tracking.assess import _rotating_of
from monitor.tracking.detector import ChangeDetector
from monitor.tracking.ekf import _dphi1, _lam_scalars, transition, transition_jacobian
from monitor.tracking.filtering import whiten
from monitor.tracking.results import SpiralEstimate
from monitor.tracking.tracker import SpiralTracker

T0 = 1.7e9


def _spiral(n=2, period=1800.0, seed=0, dt=10.0, pre=1800.0, turns=1.5, gap=(2500.0, 400.0)):
    """A steady vector of n probes turning from T0 + pre, with a dropout (start, length after T0)."""
    rng = np.random.default_rng(seed)
    lam = complex(math.log(1.5) / period, 2 * math.pi / period)
    c = rng.uniform(30, 60, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b = 5.0 * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    out = []
    for tk in T0 + np.arange(0.0, pre + turns * period, dt):
        if gap[0] <= tk - T0 < gap[0] + gap[1]:
            continue
        for j in range(n):
            z = c[j] + (b[j] * (np.exp(lam * (tk - T0 - pre)) - 1) if tk - T0 >= pre else 0)
            z += 0.35 * complex(rng.standard_normal(), rng.standard_normal())
            out.append(Sample.from_phasor(float(tk), f"P{j}", z, 3600.0))
    return out


def _run(n, seed):
    tr = SpiralTracker()
    late, now = [], []
    prev = None
    for s in _spiral(n=n, seed=seed):
        e = tr.update(s)
        if e is not None and e is not prev:
            late.append(e)  # read only at the end, after the filter moved on
            now.append(tr.assess._build_estimate().to_dict())  # the same estimate, computed at once
            prev = e
    return tr, late, now


@pytest.mark.parametrize("n", [1, 3])
def test_deferred_estimate_is_the_estimate_at_its_time(n):
    """An estimate whose arrays are read long after it was built (the filter's x and P
    changed in between, in place or not) holds the values of its own time."""
    tr, late, now = _run(n, seed=n)
    assert all("_fill" in e.__dict__ for e in late[-50:])  # not computed yet
    assert len(late) > 100 and any(e.state != "steady" for e in late)
    assert [e.to_dict() for e in late] == now


def test_deferred_arrays_equal_the_scalar_delta_method():
    """The vectorised rotating parts, their variances and the chi2 equal the per-probe
    Python formula (:func:`_rotating_of`) on the same x and P."""
    tr = SpiralTracker()
    checked = 0
    for i, s in enumerate(_spiral(n=3, seed=7)):
        tr.update(s)
        if i % 97 or tr.filter.frozen or tr.filter.ekf is None:
            continue
        x, P = tr.filter.ekf.x, tr.filter.ekf.P
        e = tr.assess._build_estimate()
        if not math.isfinite(e.omega_rad_s):
            continue
        chi = 0.0
        for j in range(3):
            r, vr = _rotating_of(x, P, j)
            assert abs(e.rotating_um[j] - r) <= 1e-12 * abs(r)
            assert abs(e.rotating_std_um[j] ** 2 - vr) <= 1e-10 * vr
            chi += abs(r) ** 2 / vr
        assert e.rotating_chi2 == pytest.approx(chi, rel=1e-12)
        checked += 1
    assert checked >= 5


def test_deferred_estimate_behaves_as_a_value():
    """Every field is there (given or computed), copies and pickles are complete, replace
    works, a missing attribute is an AttributeError, the arrays are read-only."""
    tr, late, _ = _run(1, seed=3)
    names = {f.name for f in dataclasses.fields(SpiralEstimate)}
    e = late[-1]
    assert "_fill" in e.__dict__  # not computed yet
    p = pickle.loads(pickle.dumps(e))
    assert "_fill" not in p.__dict__ and set(p.__dict__) == names
    assert p.to_dict() == e.to_dict()
    assert set(e.__dict__) == names
    r = dataclasses.replace(late[-2], state="x")
    assert r.state == "x" and r.to_dict()["centre_um"] == late[-2].to_dict()["centre_um"]
    with pytest.raises(AttributeError):
        e.no_such_field  # noqa: B018
    with pytest.raises(ValueError):
        e.centre_um[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.t = 0.0


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 9])
def test_detector_test_equals_the_numpy_formula(n):
    """ChangeDetector.test (Python floats up to 7 probes) returns exactly what its numpy
    form returns, on random sums with empty cells, huge values, NaN and few rows."""
    rng = np.random.default_rng(n)
    det = ChangeDetector(1e-6, n)
    seen = set()
    for it in range(400):
        det.S = (rng.normal(size=(9, n)) + 1j * rng.normal(size=(9, n))) * 10 ** rng.uniform(-1, 1.5, (9, n))
        det.V = np.where(rng.random((9, n)) < 0.2, 0.0, rng.uniform(0.5, 60, (9, n)))
        if it % 50 == 0:
            det.S[rng.integers(9), rng.integers(n)] = complex(math.nan, 0.0)
        det.rows = int(rng.integers(0, 1100))
        got = det.test()
        want = det._test_arrays() if det.rows >= 5 else (False, None)
        assert got == want and type(got[1]) is type(want[1])
        seen.add(got[0])
    assert seen == {True, False}


def _jacobian_plain(x, dt, n):
    """F = df/dx as numpy builds it (the formula ekf._jacobian had), for the comparison."""
    lam, E, F1 = _lam_scalars(x, dt)
    F2 = _dphi1(lam, dt)
    F = np.eye(4 * n + 2)
    v = x[2 : 4 * n : 4] + 1j * x[3 : 4 * n : 4]
    dp, dv = v * F2, v * dt * E
    for j in range(n):
        k, m = 4 * j, 4 * n + 2
        F[k : k + 2, k + 2 : k + 4] = [[F1.real, -F1.imag], [F1.imag, F1.real]]
        F[k + 2 : k + 4, k + 2 : k + 4] = [[E.real, -E.imag], [E.imag, E.real]]
        F[k : k + 2, m - 2 :] = [[dp[j].real, -dp[j].imag], [dp[j].imag, dp[j].real]]
        F[k + 2 : k + 4, m - 2 :] = [[dv[j].real, -dv[j].imag], [dv[j].imag, dv[j].real]]
    return F


@pytest.mark.parametrize("n", [1, 2, 5])
def test_jacobian_and_transition_equal_the_plain_formulas(n):
    """FastEKF.step's F (filled from Python floats) and f(x) are exactly the numpy formulas."""
    rng = np.random.default_rng(10 + n)
    for _ in range(200):
        x = rng.normal(0, 20, 4 * n + 2)
        x[2 : 4 * n : 2] *= 10 ** rng.uniform(-4, 0)
        x[-2:] = rng.normal(0, 1e-4), rng.normal(0, 3e-3) * rng.integers(0, 2)
        dt = float(rng.choice([0.0, 1e-3, 10.0, rng.uniform(1, 600)]))
        assert np.array_equal(transition_jacobian(x, dt, n), _jacobian_plain(x, dt, n))
        lam, E, F1 = _lam_scalars(x, dt)
        v = x[2 : 4 * n : 4] + 1j * x[3 : 4 * n : 4]
        want = x.copy()
        p = x[0 : 4 * n : 4] + 1j * x[1 : 4 * n : 4] + F1 * v
        want[0 : 4 * n : 4], want[1 : 4 * n : 4] = p.real, p.imag
        want[2 : 4 * n : 4], want[3 : 4 * n : 4] = (E * v).real, (E * v).imag
        assert np.array_equal(transition(x, dt, n), want)


def test_whiten_equals_the_numpy_formula():
    """Filter's whitened innovations in Python floats are numpy's, bit for bit (also for
    zeros, signed zeros, a singular block and huge values)."""
    rng = np.random.default_rng(2)
    for it in range(500):
        k = int(rng.integers(1, 6))
        A = rng.normal(size=(2 * k, 2 * k)) * 10 ** rng.uniform(-3, 3)
        S = A @ A.T + np.diag(rng.uniform(0, 1, 2 * k))
        y = rng.normal(size=2 * k) * 10 ** rng.uniform(-3, 3)
        if it % 5 == 0:
            y[rng.integers(2 * k)] = rng.choice([0.0, -0.0])
        if it % 7 == 0:
            S[0, 0] = S[0, 1] = 0.0
        d = np.diagonal(S)
        l11 = np.sqrt(np.maximum(d[0::2], 1e-300))
        l21 = np.diagonal(S, 1)[0::2] / l11
        l22 = np.sqrt(np.maximum(d[1::2] - l21 * l21, 1e-300))
        e1 = y[0::2] / l11
        want = e1 + 1j * ((y[1::2] - l21 * e1) / l22)
        got = np.array(whiten(y, S))
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64))



def test_deferred_post_gap_is_computed_only_when_read():
    """The state machine reads the post-dropout test only when its other conditions hold;
    read, it is the test's value; after expire it cannot be computed any more."""
    from monitor.tracking.states import DeferredPostGap, PostGap

    calls = []

    def compute():
        calls.append(1)
        return PostGap(z=5.0, sign=1, omega=1e-3, omega_std=1e-4)

    d = DeferredPostGap(compute)
    assert calls == []
    assert (d.z, d.sign, d.omega, d.omega_std) == (5.0, 1, 1e-3, 1e-4) and d.agrees(1.1e-3, 1e-4)
    assert calls == [1]
    d.expire()
    assert d.z == 5.0  # a computed value stays
    e = DeferredPostGap(compute)
    e.expire()
    with pytest.raises(RuntimeError):
        e.z  # noqa: B018


def test_state_machine_same_with_a_deferred_post_gap():
    """Random evidence: the state machine's alarms and states are the same whether the
    post-dropout test is given or deferred, and a deferred one is computed only sometimes."""
    from monitor.tracking.config import TrackerConfig
    from monitor.tracking.states import DeferredPostGap, Evidence, PostGap, StateMachine

    rng = np.random.default_rng(4)
    cfg = TrackerConfig()
    a, b = StateMachine(cfg), StateMachine(cfg)
    computed = total = 0
    states = set()
    for i in range(3000):
        om = float(rng.choice([-1, 1]) * rng.uniform(2e-4, 5e-3))
        pg = PostGap(z=float(rng.uniform(0, 12)), sign=int(rng.choice([-1, 1])),
                     omega=om * float(rng.uniform(0.5, 1.5)), omega_std=abs(om) * 0.1)
        kw = dict(t=float(i), z=float(rng.uniform(0, 12)), chi=float(rng.uniform(0, 80)), k=2, omega=om,
                  omega_std=abs(om) * float(rng.uniform(0.01, 0.3)), turned=float(rng.uniform(0, 8)),
                  moving=bool(rng.random() < 0.9), adequate=bool(rng.random() < 0.8),
                  prev_sign=int(rng.choice([-1, 1])), noise_ready=True, age_s=float(rng.uniform(0, 5e4)),
                  data_s=float(rng.uniform(0, 5e4)), speed_moved_rpm=float(rng.random() < 0.05) * 30.0)
        seen = []
        d = DeferredPostGap(lambda pg=pg: seen.append(1) or pg)
        assert a.step(Evidence(post=pg, **kw)) == b.step(Evidence(post=d, **kw))
        assert (a.state, a.direction, a.confirmed_period) == (b.state, b.direction, b.confirmed_period)
        computed += len(seen)
        total += 1
        states.add(a.state)
    assert 0 < computed < total and len(states) == 3
