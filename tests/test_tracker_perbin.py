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
