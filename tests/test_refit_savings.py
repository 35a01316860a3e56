"""The refit and change-test savings (branch refits) against the plain computations they replace.

The dating of :meth:`monitor.tracking.change.ChangeTest.split_time` starts its fits from
the previous look's minima (``split_fits`` of the regime record): compared here with the
cold dating on the same cells. A wide refit with a Wald z below 1 skips the omega = 0
profile: compared with that profile.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from scipy.stats import chi2 as _chi2

from monitor.tracking.batch import fit_window
from monitor.tracking.change import ChangeTest
from monitor.tracking.config import TrackerConfig

LAM = complex(0.0, 2 * math.pi / 1200)


def _chi2_isf(p, dof):
    return float(_chi2.isf(p, dof))


def _stop_case(seed, t_k=2400.0, n=2, t_end=3600.0, dt=10.0, sigma=0.3):
    """A spiral that stops at t_k and returns on a line, cells and the joint (misfitting) fit."""
    rng = np.random.default_rng(seed)
    c0 = 30 * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    b0 = rng.uniform(3, 7, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    tau = rng.uniform(300.0, 900.0)
    t = np.arange(0.0, t_end, dt)
    zk = c0 + b0 * (np.exp(LAM * t_k) - 1)
    rows = np.array([c0 + b0 * (np.exp(LAM * s) - 1) if s < t_k else zk + (c0 - zk) * (1 - math.exp(-(s - t_k) / tau))
                     for s in t])
    Z = rows + sigma / math.sqrt(2) * (rng.standard_normal(rows.shape) + 1j * rng.standard_normal(rows.shape))
    T = np.repeat(t[:, None], n, 1)
    W = np.full(Z.shape, 1.0 / sigma**2)
    return t, T, Z, W


def _look(ct, cfg, t, T, Z, W, K, reg, t_c):
    bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
    fit = fit_window(T[:K], Z[:K], W[:K], onset=0.0, starts=[LAM], bounds=bounds)
    return ct.split_time(t_c, (fit, T[:K], Z[:K], W[:K], None), reg, list(t[:K]))


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_warm_started_dating_decides_as_the_cold_dating(seed):
    """Look 1, then look 2 with two more rows: warm (from look 1's fits) and cold (the
    three starts of every separate fit, as before) give the same decision and date."""
    cfg = TrackerConfig()
    ct = ChangeTest(cfg, _chi2_isf, alarm=None, probes=["P0", "P1"])
    t, T, Z, W = _stop_case(seed)
    K1 = t.size - 2
    reg = {"moving": True, "inflated": True}
    assert _look(ct, cfg, t, T, Z, W, K1, reg, 2400.0) is None
    assert reg["split_waits"] == 1 and reg["split_fits"]  # dated, look again; the fits kept
    assert json.loads(json.dumps(reg)) == reg  # the record stays JSON (checkpointed)
    cold = copy.deepcopy(reg)
    cold.pop("split_fits")
    warm_t = _look(ct, cfg, t, T, Z, W, t.size, reg, 2400.0)
    cold_t = _look(ct, cfg, t, T, Z, W, t.size, cold, 2400.0)
    assert warm_t == cold_t and reg["split_at"] == cold["split_at"]
    assert warm_t is not None and abs(warm_t - 2400.0) <= 3 * cfg.bin


@pytest.mark.parametrize("seed", [23, 25, 26])
def test_a_wide_refit_of_a_motion_along_lines_skips_the_omega_0_profile(seed):
    """A vector approaching a new position along a line per probe (no rotation): the wide
    refit's Wald z is below 1, so the omega = 0 profile (H0) is not run; that profile,
    run here as the refit ran it before, gives a likelihood-ratio z below the suspicion
    threshold too: the state machine decides the same on either value."""
    from test_tracker_regime import C0, _scheduler_of, _track

    from monitor.tracking.batch import profile_onset

    d = np.array([8 * np.exp(0.3j), 5 * np.exp(2.1j)])
    tr = _track(lambda t: C0 + d * (1 - math.exp(-max(t - 600.0, 0.0) / 500.0)), t_end=2400.0, seed=seed)
    s = _scheduler_of(tr, {})
    reg = s.regimes.reg
    reg.update(search=True, lam=None, lam0=None)
    assert s.refit("test")
    assert reg["moving"] and reg["lam0"] is None  # H0 not profiled
    fit, T, Z, W, X = s.take_fit()
    z_wald = abs(fit.lam.imag) / fit.std_omega
    assert reg["z_lr"] == z_wald < 1.0
    cfg = tr.config
    span = T[-1, 0] - T[0, 0]
    cand = [T[-1, 0] - u * span for u in (1.0, 0.6, 0.36, 0.22, 0.13, 0.08)]
    st0 = [complex(fit.lam.real, 0.0), 0j, complex(-1.0 / span, 0.0), complex(-4.0 / span)]
    fit0 = profile_onset(T, Z, W, cand, starts=st0, bounds=(-cfg.alpha_max, cfg.alpha_grow_max, 0.0), X=X)
    z_lr = math.sqrt(max(2.0 * (fit0.rss - fit.rss), 0.0) / max(fit.inflation, 1.0))
    assert z_lr < 0.75 * tr._sm.thresholds[0]
