"""The tracker's per-sample fast paths against the plain formulas they replace (issue 12,
throughput): the noise triples in flat lists, ProbeQuality's bookkeeping, the gate's
cached prediction in Python floats with a shared phi(lambda, tau), the noise floor of
``_sigma2`` and the binner's closing time. Equality is exact: the fast paths do the
same float operations in the same order."""

from __future__ import annotations

import json
import math

import numpy as np

from monitor.io.records import Sample
from monitor.tracking.ekf import _phi1
from monitor.tracking.noise import LN2, NoiseEstimator
from monitor.tracking.quality import ProbeQuality
from monitor.tracking.tracker import SpiralTracker, TrackerConfig
from monitor.tracking.window import Binner


def _json(d):
    return json.loads(json.dumps(d, allow_nan=False))


class _PlainNoise:
    """The noise estimator's formula, written plainly: every triple of consecutive samples
    of a probe no more than ``span`` apart gives |e|^2 / (1 + a^2 + (1 - a)^2); the estimate
    is the float32 median of the last 128 values / ln 2, refreshed at each of the first 128
    values and then every 16th."""

    def __init__(self, span):
        self.span, self.hist, self.vals, self.s2, self.since = span, [], [], None, 0

    def update(self, t, z):
        self.hist = (self.hist + [(t, z)])[-3:]
        if len(self.hist) < 3:
            return
        (t0, z0), (t1, z1), (t2, z2) = self.hist
        h1, h2 = t1 - t0, t2 - t1
        if not (h1 > 0 and h2 > 0 and t2 - t0 <= self.span):
            return
        a = h2 / (h1 + h2)
        e = z1 - (a * z0 + (1 - a) * z2)
        self.vals.append(np.float32((e.real * e.real + e.imag * e.imag) / (1 + a * a + (1 - a) * (1 - a))))
        self.since += 1
        n = len(self.vals)
        if n >= 5 and (n < 128 or self.since >= 16):
            self.s2 = float(np.median(np.array(self.vals[-128:], np.float32))) / LN2
            self.since = 0


def test_noise_estimator_matches_the_plain_formula_and_round_trips_mid_triple():
    rng = np.random.default_rng(21)
    ne = NoiseEstimator(max_span_s=30.0)
    ne.add_probe()
    plain = _PlainNoise(30.0)
    t = 0.0
    for k in range(900):
        t += float(rng.choice([0.0, 1.0, 3.0, 40.0], p=[0.05, 0.75, 0.15, 0.05]))  # repeats and gaps
        z = complex(*rng.standard_normal(2)) * (0.3 + k / 600)
        ne.update(0, t, z)
        plain.update(t, z)
        assert ne._n[0] == len(plain.vals) and ne._s2[0] == plain.s2
        if k % 97 in (0, 1, 2):  # a checkpoint holding 0, 1 or 2 of the last samples
            ne = NoiseEstimator.from_dict(_json(ne.to_dict()))
    assert len(plain.vals) > 300


def test_noise_checkpoint_keeps_the_old_layout():
    ne = NoiseEstimator(max_span_s=30.0)
    for _ in range(3):
        ne.add_probe()
    ne.update(1, 5.0, 1 + 2j)
    for t in (1.0, 2.0):
        ne.update(2, t, complex(t, -t))
    assert ne.to_dict()["last"] == [[], [[5.0, 1.0, 2.0]], [[1.0, 1.0, -1.0], [2.0, 2.0, -2.0]]]


def test_probe_quality_matches_the_plain_formula():
    rng = np.random.default_rng(22)
    q = ProbeQuality()
    q.add_probe()
    frac, seen, flagged = 0.0, 0, False
    for k in range(3000):
        bad = bool(rng.random() < (0.9 if (k // 300) % 2 else 0.05))
        out = q.record(0, bad)
        seen += 1
        frac += ((1.0 if bad else 0.0) - frac) / min(seen, 32)
        want = None
        if not flagged and seen >= 32 and frac > 0.5:
            flagged, want = True, "bad"
        elif flagged and frac < 0.2:
            flagged, want = False, "good"
        assert out == want and q.frac[0] == frac and q.flagged[0] == flagged


def _tracker(seed, n=3, t_end=3000.0, dt=5.0):
    rng = np.random.default_rng(seed)
    tr = SpiralTracker(TrackerConfig())
    c = [30 + 10j, -20 + 5j, 12 - 7j][:n]
    for t in np.arange(0.0, t_end, dt):
        for j in range(n):
            z = c[j] + 6 * np.exp(2j * np.pi * t / 1500.0) * (1 + t / 3000) + 0.2 * complex(*rng.standard_normal(2))
            tr.update(Sample.from_phasor(float(t), f"P{j}", z, 3600.0))
    return tr, rng


def _d2_plain(tr, j, t, z):
    """The gate's distance from the filter's state itself (numpy scalars, no cache)."""
    x, P = tr.filter.ekf.x, tr.filter.ekf.P
    k = 4 * j
    reg = tr.regime.reg
    mis = reg["misfit_um2"][j] if reg is not None and j < len(reg["misfit_um2"]) else 0.0
    s2 = (tr._sigma2(j) + mis) / 2
    a, b, d = P[k, k] + s2, P[k, k + 1], P[k + 1, k + 1] + s2
    tau = t - tr.filter.t_x
    p = complex(x[k], x[k + 1])
    if tau:
        p = p + _phi1(complex(x[-2], x[-1]), tau) * complex(x[k + 2], x[k + 3])
        g = 0.5 * (P[k + 2, k + 2] + P[k + 3, k + 3]) * tau * tau
        a, d = a + g, d + g
    yr, yi = z.real - p.real, z.imag - p.imag
    return (d * yr * yr - 2 * b * yr * yi + a * yi * yi) / (a * d - b * b)


def test_gate_d2_matches_the_plain_formula():
    for seed in (23, 24):
        tr, rng = _tracker(seed)
        g = tr.gate
        g.refresh()
        assert tr.filter.ekf is not None and all(tr.filter.in_ekf)
        for _ in range(200):
            t = tr.filter.t_x + float(rng.choice([0.0, 1.0, 2.5, rng.uniform(0, 8 * tr._bin_s)]))
            for j in rng.permutation(3):  # the probes of one time share phi(lambda, tau)
                z = complex(*rng.standard_normal(2)) * 3 + tr.filter.pos(j)
                assert g.d2(j, t, z) == _d2_plain(tr, j, t, z)


def test_sigma2_matches_the_plain_formula():
    tr, _ = _tracker(25, n=2)
    cfg = tr.config
    tr._add_probe("P9")  # a probe outside the filter: the floor without the phase term
    for j in range(3):
        s2 = tr._ne.sigma2(j)
        s2 = 1.0 if s2 is None else s2
        amp = abs(tr.filter.pos(j)) if tr.filter.in_ekf[j] else 0.0
        floor = (0.5 * cfg.noise_floor_um_pp) ** 2 + (amp * math.radians(cfg.phase_noise_floor_deg)) ** 2
        assert tr._sigma2(j) == max(s2, floor, 1e-12)
    tr2 = SpiralTracker(TrackerConfig(noise_um=0.4, noise_floor_um_pp=1.0))  # configured noise, under the floor
    tr2._add_probe("A")
    assert tr2._sigma2(0) == max(0.4**2, (0.5 * 1.0) ** 2, 1e-12) == 0.25


def test_binner_closing_time_is_t0_plus_bin_and_survives_a_checkpoint():
    b = Binner(7.5)
    assert not b.due(1e9) and b.t_end == math.inf
    b.add(0, 3.25, 1 + 1j, 3600.0)
    assert b.t_end == 3.25 + 7.5 and not b.due(10.74) and b.due(10.75)
    b2 = Binner.from_dict(_json(b.to_dict()))
    assert b2.t_end == b.t_end and b2.due(10.75)
    b.close()
    assert b.t_end == math.inf and not b.due(11.0)
