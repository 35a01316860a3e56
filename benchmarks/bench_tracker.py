"""Spiral tracker benchmark (issue 5): detection, direction, delay, efficiency, false alarms, speed.

1. A generated matrix of spiral cases (:func:`build_matrix`, written down below and
   printed with ``--list``): 2 directions x 5 growths per turn (1/2, 1/sqrt 2, 1 = limit
   circle, sqrt 2, 2) x 4 sizes of the rotating part (3, 5, 10, 30 times the noise, for
   the strongest probe) x 8 replicates = 320 cases. Each replicate draws, stratified
   (a Latin hypercube over the replicates): the period (log-uniform 20 min to 5 h), the
   mean sample interval (log-uniform 1 s to 60 s; intervals jittered, half of the cases
   with independent times per probe), the number of probes (1 to 8, each probe its own
   centre and rotating part between 0.4 and 1 of the strongest), the noise (0.3 to 1 um)
   and the steady time before the onset (0.25 to 1 period). The vector is steady, then
   turns from where it was: z_j = c_j + b_j exp((alpha + i omega)(t - t_s)),
   c_j + b_j = the steady vector. Runs to 1.25 turns after the onset.
2. No-spiral data: 8 streams of 4 days (32 days) with noise, outliers and dropouts, slow
   drifts along lines (ramps, exponential thermal approaches), steps along lines (load
   changes), a vector oscillating along a line (load cycles, daily cycle), speed changes
   (steps and ramps, the vector jumps), probes failing and coming back with an offset,
   bad-quality runs, outlier bursts, and all of these together (:func:`no_spiral_streams`).
3. Metrics, with the targets of the issue:
   - direction correct in >= 99 % of confirmed spirals;
   - delay from the onset to ``spiral confirmed`` for |b| >= 5 sigma: median <= 0.25 and
     95th percentile <= 0.5 of a period (a case not confirmed by 1.25 turns counts as
     infinitely late);
   - after one full turn, RMS over cases of (estimate - truth) / CRB for omega and alpha
     <= 1.5 (CRB: full Fisher information of c, b, alpha, omega with c unknown, for the
     same sample times from the onset to one turn after, :func:`monitor.tracking.crb.crb`);
   - no ``spiral confirmed`` in the no-spiral data (nor before the onset of a spiral case);
   - replay throughput >= 20,000 vectors/s per core (the tracker's loop only, CPU time);
   - (no target) the end of a spiral: latency from the heat input stopping (the vector then
     returns along a straight line) to ``spiral ended``, on 40 cases (:func:`build_end_cases`).

The issue-12 suite (the default) also prints a lower bound of the delay with gap time
counted: the delay of a tracker that confirms the instant it has seen 0.05 (0.1) turn of
post-onset data, before and after dropouts together (:func:`data_bound_turns`). Half of the
cases have a dropout of up to 0.7 turn within 0.15 turn of the onset, so no tracker that
needs at least that much data can have a gap-counted p95 below the bound's.

    python benchmarks/bench_tracker.py [--workers 2] [--cases N] [--days-scale 1] [--json] [--list]
        [--only 9,17] [--streams 7] [--random-streams 20] [--no-runups] [--checkpoint-hours 0]

Takes about 5 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from monitor.tracking.batch import fit_spiral  # noqa: E402
from monitor.tracking.crb import crb  # noqa: E402
from monitor.io.records import Event, Sample  # noqa: E402
from monitor.tracking.tracker import SpiralTracker, TrackerConfig  # noqa: E402

T0 = 1.7e9  # epoch of the synthetic recordings, s
SPEED = 3600.0
GROWTHS = (0.5, 2**-0.5, 1.0, 2**0.5, 2.0)
SNRS = (3.0, 5.0, 10.0, 30.0)
DIRECTIONS = (1, -1)
REPLICATES = 8


# =========================================================================== the matrix


def build_matrix(seed: int = 20261212, replicates: int = REPLICATES) -> list:
    """The spiral cases, deterministic for a seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    combos = [(d, g, s) for d in DIRECTIONS for g in GROWTHS for s in SNRS]
    cases = []
    for r in range(replicates):
        # stratified draws: for each factor a permutation of the combos over strata
        n = len(combos)
        u_per = (rng.permutation(n) + rng.random(n)) / n
        u_dt = (rng.permutation(n) + rng.random(n)) / n
        probes = (rng.permutation(n) % 8) + 1
        for i, (d, g, s) in enumerate(combos):
            P = float(np.exp(np.log(1200.0) + u_per[i] * np.log(18000.0 / 1200.0)))
            dt = float(np.exp(u_dt[i] * np.log(60.0)))
            cases.append({
                "id": len(cases), "direction": d, "growth_per_turn": float(g), "snr": float(s), "period_s": round(P, 1),
                "dt_s": round(dt, 3), "n_probes": int(probes[i]), "jitter": round(float(rng.uniform(0.2, 0.9)), 3),
                "independent_times": bool(rng.random() < 0.5), "sigma_um": round(float(rng.uniform(0.3, 1.0)), 3),
                "pre_turns": round(float(rng.uniform(0.25, 1.0)), 3), "post_turns": 1.25,
                "seed": int(rng.integers(2**31)),
            })
    return cases


def _times(rng, t_end, dt, jitter):
    n = int(t_end / dt * 1.3) + 20
    steps = dt * (1 + jitter * rng.uniform(-1, 1, n))
    t = np.cumsum(steps)
    return t[t < t_end]


def spiral_samples(case):
    """(samples, truth) of one matrix case (or of an end case, :func:`build_end_cases`)."""
    rng = np.random.default_rng(case["seed"])
    P = case["period_s"]
    om = case["direction"] * 2 * math.pi / P
    al = math.log(case["growth_per_turn"]) / P
    lam = complex(al, om)
    n = case["n_probes"]
    sig = case["sigma_um"]
    pre = case["pre_turns"] * P
    off = case.get("off_turns")  # end case: the heat input stops off_turns after the onset
    t_end = pre + (case["post_turns"] if off is None else off + case["after_turns"]) * P
    ts = T0 + pre
    t_off = ts + off * P if off is not None else math.inf
    q = 1.0 / (case["tau_turns"] * P) if off is not None else 0.0
    c0 = rng.uniform(20, 80, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    u = np.r_[1.0, rng.uniform(0.4, 1.0, n - 1)]
    b = case["snr"] * sig * u * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    c = c0 - b
    gaps = case.get("gaps") or []  # [start, length] in s after T0: no sample of any probe
    t_end += sum(g[1] for g in gaps)  # the gap time is added: the same data after the onset
    if case["independent_times"]:
        times = [T0 + _times(rng, t_end, case["dt_s"], case["jitter"]) for _ in range(n)]
    else:
        tt = T0 + _times(rng, t_end, case["dt_s"], case["jitter"])
        times = [tt] * n
    for a, L in gaps:
        times = [t[(t < T0 + a) | (t >= T0 + a + L)] for t in times]
    rows = []
    for j in range(n):
        t = times[j]
        tau = t - ts
        z = np.where(tau < 0, c0[j], c[j] + b[j] * np.exp(lam * np.maximum(tau, 0)))
        if off is not None:  # no more rotation: the bow decays, the vector returns straight to c0
            z_off = c[j] + b[j] * np.exp(lam * (t_off - ts))
            z = np.where(t < t_off, z, c0[j] + (z_off - c0[j]) * np.exp(-q * np.maximum(t - t_off, 0.0)))
        z = z + sig / math.sqrt(2) * (rng.standard_normal(t.size) + 1j * rng.standard_normal(t.size))
        rows += [(float(tk), j, complex(zk)) for tk, zk in zip(t, z)]
    rows.sort(key=lambda r: (r[0], r[1]))
    samples = [Sample.from_phasor(t, f"P{j}", z, SPEED) for (t, j, z) in rows]
    return samples, {"ts": ts, "omega": om, "alpha": al, "b": b, "c": c, "times": times, "sigma": sig, "t_off": t_off}


def run_case(case):
    samples, tr = spiral_samples(case)
    cfg = TrackerConfig()
    trk = SpiralTracker(cfg)
    P = case["period_s"]
    ts = tr["ts"]
    one = None
    t_one = ts + P
    c0 = time.process_time()
    for s in samples:
        e = trk.update(s)
        if one is None and e is not None and e.t >= t_one:
            one = e
    cpu = time.process_time() - c0
    alarms = trk.alarms
    conf = [a for a in alarms if a.kind == "confirmed"]
    first = conf[0] if conf else None
    early = [a for a in conf if a.t < ts]
    out = {"id": case["id"], "vectors": len(samples), "cpu_s": cpu, "snr": case["snr"],
           "confirmed": first is not None and first.t >= ts, "false_before_onset": len(early),
           "delay_turns": (first.t - ts) / P if first is not None and first.t >= ts else math.inf,
           "direction_ok": None, "growth_at_confirm": None, "refits": trk.counters["refits"]}
    if first is not None and first.t >= ts:
        d = first.estimate.direction
        out["direction_ok"] = d == ("forward" if case["direction"] > 0 else "backward")
    # efficiency after one full turn
    mask_t = [(t >= ts) & (t <= t_one) for t in tr["times"]]
    tu = np.unique(np.concatenate([t[m] for t, m in zip(tr["times"], mask_t)]))
    mask = np.stack([np.isin(tu, t[m]) for t, m in zip(tr["times"], mask_t)], axis=1)
    bound = crb(tu, tr["b"], tr["alpha"], tr["omega"], tr["sigma"], t0=ts, mask=mask)
    out["crb_omega"], out["crb_alpha"] = bound.std_omega, bound.std_alpha
    if one is not None and math.isfinite(one.omega_rad_s):
        out["e_omega"] = (one.omega_rad_s - tr["omega"]) / bound.std_omega
        out["e_alpha"] = (one.alpha_per_s - tr["alpha"]) / bound.std_alpha
        out["std_ratio"] = one.omega_std / bound.std_omega
        out["state_one_turn"] = one.state
    else:
        out["e_omega"] = out["e_alpha"] = math.nan
        out["state_one_turn"] = one.state if one is not None else "none"
    # the batch estimator on the same stretch (onset to one turn), as the reference
    Z = np.full(mask.shape, np.nan + 0j)
    zs = {}
    for s in samples:
        if ts <= s.t <= t_one:
            zs[(s.t, int(s.probe[1:]))] = s.z
    idx = {t: i for i, t in enumerate(tu)}
    for (t, j), z in zs.items():
        Z[idx[t], j] = z
    try:
        bf = fit_spiral(tu, Z)
        out["batch_e_omega"] = (bf.omega_rad_s - tr["omega"]) / bound.std_omega
        out["batch_e_alpha"] = (bf.alpha_per_s - tr["alpha"]) / bound.std_alpha
    except Exception as err:  # noqa: BLE001 - recorded, reported as a batch failure
        out["batch_error"] = f"{type(err).__name__}: {err}"
        out["batch_e_omega"] = out["batch_e_alpha"] = math.nan
    return out


# =========================================================================== end of a spiral


def build_end_cases(cases: list, seed: int = 20261213) -> list:
    """Spiral cases whose heat input stops: one per combination of direction, growth and
    size (40), each from another replicate of the matrix. The spiral turns for one turn
    after its onset; then the rotation stops and every vector returns along a straight
    line to where it started, z_j = c0_j + (z_j(t_off) - c0_j) exp(-(t - t_off) / tau),
    with tau log-uniform from 1/20 to 1/2 of the period (the bow's thermal time constant;
    the paper test has 0.11). The run goes on for one more turn."""
    rng = np.random.default_rng(seed)
    n_combo = len(DIRECTIONS) * len(GROWTHS) * len(SNRS)
    out = []
    for i in range(n_combo):
        c = dict(cases[(i % REPLICATES) * n_combo + i])
        c.update(id=len(out), matrix_id=c["id"], off_turns=1.0, after_turns=1.0,
                 tau_turns=round(float(np.exp(np.log(0.05) + rng.random() * np.log(10.0))), 4))
        out.append(c)
    return out


def run_end_case(case):
    """Latency (turns) from the end of the heat input to ``spiral ended``."""
    samples, tr = spiral_samples(case)
    trk = SpiralTracker(TrackerConfig())
    c0 = time.process_time()
    for s in samples:
        trk.update(s)
    cpu = time.process_time() - c0
    P, t_off = case["period_s"], tr["t_off"]
    al = trk.alarms
    conf = [a for a in al if a.kind == "confirmed" and tr["ts"] <= a.t < t_off]
    ends = [a for a in al if a.kind == "ended"]
    out = {"id": case["id"], "snr": case["snr"], "vectors": len(samples), "cpu_s": cpu,
           "confirmed_before_off": bool(conf), "ended_before_off": 0, "latency_turns": math.nan,
           "reconfirmed_after_off": 0}
    if conf:
        early = [a for a in ends if conf[0].t < a.t < t_off]
        late = [a for a in ends if a.t >= t_off]
        out["ended_before_off"] = len(early)
        out["latency_turns"] = (late[0].t - t_off) / P if late else math.inf
        out["reconfirmed_after_off"] = sum(1 for a in al if a.kind == "confirmed" and late and a.t > late[0].t)
    return out


# =========================================================================== no-spiral streams

DAY = 86400.0


def no_spiral_streams(days_scale: float = 1.0) -> list:
    """Stream specs of the no-spiral data (8 x 4 days at days_scale = 1)."""
    d = 4.0 * days_scale
    return [
        {"name": "noise, outliers, dropouts", "days": d, "dt": 10.0, "probes": 1, "seed": 1,
         "defects": ["outliers", "dropouts"]},
        {"name": "linear drifts along lines", "days": d, "dt": 5.0, "probes": 2, "seed": 2, "defects": ["ramps"]},
        {"name": "thermal approaches and load steps", "days": d, "dt": 30.0, "probes": 3, "seed": 3,
         "defects": ["load_steps", "thermal"]},
        {"name": "oscillation along a line (load cycles, daily)", "days": d, "dt": 15.0, "probes": 2, "seed": 4,
         "defects": ["cycles", "daily"]},
        {"name": "speed changes", "days": d, "dt": 10.0, "probes": 2, "seed": 5, "defects": ["speed"]},
        {"name": "probes failing and coming back", "days": d, "dt": 20.0, "probes": 4, "seed": 6,
         "defects": ["outages", "bad_quality", "offsets"]},
        {"name": "outlier bursts and steps, sparse", "days": d, "dt": 60.0, "probes": 1, "seed": 7,
         "defects": ["bursts", "load_steps", "dropouts"]},
        {"name": "everything, dense", "days": d, "dt": 2.0, "probes": 3, "seed": 8,
         "defects": ["outliers", "dropouts", "ramps", "load_steps", "thermal", "cycles", "daily", "speed", "outages",
                     "bad_quality", "bursts", "amp_phase_noise"]},
    ]


QUIET_DEFECTS = ("outliers", "dropouts", "ramps", "load_steps", "thermal", "cycles", "daily", "speed", "outages",
                 "bad_quality", "offsets", "bursts", "amp_phase_noise")


def random_quiet_streams(n: int = 40, seed: int = 20261218, days: float = 2.0) -> list:
    """``n`` more no-spiral streams of ``days`` each, drawn at random: each defect of
    :data:`QUIET_DEFECTS` with probability 0.4 (at least one), 1 to 4 probes, logged every
    5, 10, 15, 30 or 60 s. They found a false "spiral confirmed" (a line motion reversing
    inside a dropout) that the 8 fixed streams did not."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        f = [d for d in QUIET_DEFECTS if rng.random() < 0.4] or [str(rng.choice(QUIET_DEFECTS))]
        out.append({"name": f"random {i}: " + ", ".join(f), "days": days, "dt": float(rng.choice([5, 10, 15, 30, 60])),
                    "probes": int(rng.integers(1, 5)), "seed": 100 + int(rng.integers(10**6)), "defects": f,
                    "random": True})
    return out


def stream_samples(spec):
    """(samples, events) of a no-spiral stream: every motion is along a fixed line per probe."""
    rng = np.random.default_rng(1000 + spec["seed"])
    D = spec["days"] * DAY
    n = spec["probes"]
    f = set(spec["defects"])
    t = _times(rng, D, spec["dt"], 0.5)
    K = t.size
    sig = rng.uniform(0.3, 0.8, n)
    base = rng.uniform(20, 80, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    dirs = np.exp(1j * rng.uniform(0, 2 * math.pi, n))  # the line of each probe
    u = np.zeros((K, n))  # position along the line, um
    events = []
    if "ramps" in f:  # drifts: ramps of 1 to 6 h, 2 to 15 um, at random times
        for _ in range(int(spec["days"] * 4)):
            a, L = rng.uniform(0, D), rng.uniform(3600, 6 * 3600)
            amp = rng.uniform(2, 15) * rng.choice([-1, 1])
            u += amp * np.clip((t - a) / L, 0, 1)[:, None] * rng.uniform(0.5, 1.0, n)[None, :]
    if "thermal" in f:  # exponential approaches (time constants 10 min to 2 h)
        for _ in range(int(spec["days"] * 3)):
            a, tc = rng.uniform(0, D), rng.uniform(600, 7200)
            amp = rng.uniform(3, 20) * rng.choice([-1, 1])
            u += amp * np.where(t > a, 1 - np.exp(-(t - a) / tc), 0)[:, None] * rng.uniform(0.5, 1.0, n)[None, :]
    if "load_steps" in f:  # load changes: a step and a lagged part along the line
        for _ in range(int(spec["days"] * 3)):
            a = rng.uniform(0, D)
            amp = rng.uniform(2, 12) * rng.choice([-1, 1])
            tc = rng.uniform(300, 3600)
            events.append(Event(t=T0 + a, kind="load", value=float(amp)))
            u += amp * np.where(t > a, 0.6 + 0.4 * (1 - np.exp(-(t - a) / tc)), 0)[:, None] * \
                rng.uniform(0.5, 1.0, n)[None, :]
    if "cycles" in f:  # load cycling along the line, periods 40 min to 6 h
        for _ in range(3):
            Pc = rng.uniform(2400, 6 * 3600)
            u += rng.uniform(2, 8) * np.sin(2 * math.pi * t / Pc + rng.uniform(0, 6.3))[:, None] * \
                rng.uniform(0.5, 1.0, n)[None, :]
    if "daily" in f:
        u += rng.uniform(3, 10) * np.cos(2 * math.pi * (t / DAY - 0.6))[:, None] * np.ones((1, n))
    z = base[None, :] + dirs[None, :] * u
    speed = np.full(K, SPEED)
    if "speed" in f:  # speed steps (the vector jumps to a new place) and ramps
        cur = SPEED
        for a in np.sort(rng.uniform(0, D, int(spec["days"] * 2))):
            new = float(rng.choice([3000.0, 3300.0, 3500.0, 3600.0]))
            ramp = rng.uniform(0, 1800)
            seg = t > a
            speed = np.where(seg, np.where(t < a + ramp, cur + (new - cur) * (t - a) / max(ramp, 1), new), speed)
            jump = rng.uniform(5, 30, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
            z = z + np.where(seg, 1.0, 0.0)[:, None] * jump[None, :] * np.clip((t - a) / max(ramp, 1), 0, 1)[:, None]
            cur = new
    noise = sig[None, :] / math.sqrt(2) * (rng.standard_normal((K, n)) + 1j * rng.standard_normal((K, n)))
    zn = z + noise
    keep = np.ones((K, n), bool)
    quality = np.full((K, n), "good", dtype=object)
    if "dropouts" in f:
        keep &= rng.random((K, n)) > 0.05
        for _ in range(int(spec["days"] * 2)):  # gaps of 5 min to 2 h
            a, L = rng.uniform(0, D), rng.uniform(300, 7200)
            keep &= ~((t > a) & (t < a + L))[:, None]
    if "outages" in f:  # a probe fails for 1 to 8 h, sometimes comes back with an offset
        for _ in range(int(spec["days"] * 2)):
            j = int(rng.integers(n))
            a, L = rng.uniform(0, D), rng.uniform(3600, 8 * 3600)
            keep[(t > a) & (t < a + L), j] = False
            if "offsets" in f and rng.random() < 0.5:
                zn[t >= a + L, j] += rng.uniform(3, 10) * dirs[j] * rng.choice([-1, 1])
    if "bad_quality" in f:
        for _ in range(int(spec["days"] * 3)):
            j = int(rng.integers(n))
            a, L = rng.uniform(0, D), rng.uniform(60, 1800)
            sel = (t > a) & (t < a + L)
            quality[sel, j] = "bad"
            zn[sel, j] = zn[sel, j] * rng.uniform(0, 3) + rng.normal(0, 20)  # garbage values
    if "outliers" in f:
        m = rng.random((K, n)) < 0.003
        zn[m] += rng.uniform(10, 60, m.sum()) * np.exp(1j * rng.uniform(0, 2 * math.pi, m.sum()))
    if "bursts" in f:
        for _ in range(int(spec["days"] * 6)):
            k0 = int(rng.integers(K - 3))
            L = int(rng.integers(1, 4))
            j = int(rng.integers(n))
            zn[k0 : k0 + L, j] += rng.uniform(10, 60, L) * np.exp(1j * rng.uniform(0, 2 * math.pi, L))
    amp = 2 * np.abs(zn)
    lag = np.rad2deg(-np.angle(zn)) % 360.0
    if "amp_phase_noise" in f:  # amplitude and phase noise on top (anisotropic)
        amp = np.abs(amp + 0.3 * rng.standard_normal(amp.shape))
        lag = (lag + 0.3 * rng.standard_normal(lag.shape)) % 360.0
    samples = []
    for k in range(K):
        tk = T0 + float(t[k])
        for j in range(n):
            if keep[k, j]:
                samples.append(Sample(tk, f"P{j}", float(amp[k, j]), float(lag[k, j]), float(speed[k]),
                                      quality[k, j]))
    return samples, events


def run_stream(spec):
    samples, events = stream_samples(spec)
    trk = SpiralTracker(TrackerConfig())
    ev = sorted(events, key=lambda e: e.t)
    ie = 0
    c0 = time.process_time()
    for s in samples:
        while ie < len(ev) and ev[ie].t <= s.t:
            trk.event(ev[ie])
            ie += 1
        trk.update(s)
    cpu = time.process_time() - c0
    kinds = {}
    for a in trk.alarms:
        kinds[a.kind] = kinds.get(a.kind, 0) + 1
    conf = [a for a in trk.alarms if a.kind == "confirmed"]
    return {"name": spec["name"], "days": spec["days"], "random": bool(spec.get("random")),
            "vectors": len(samples), "cpu_s": cpu, "alarms": kinds,
            "false_confirmed": len(conf), "examples": [a.reason for a in conf[:3]],
            "outliers": trk.counters["outliers"], "steps": trk.counters["steps"],
            "segments": trk.counters["segments"], "rejected": sum(trk.counters["rejected"].values())}


# =========================================================================== throughput


def throughput(seconds=8 * 3600.0, probes=4, dt=1.0):
    """Vectors/s of a tight update loop over a 4-probe, 1 s replay with a spiral in it."""
    case = {"id": -1, "direction": 1, "growth_per_turn": 1.4, "snr": 10.0, "period_s": 3600.0, "dt_s": dt,
            "n_probes": probes, "jitter": 0.3, "independent_times": False, "sigma_um": 0.5,
            "pre_turns": seconds / 3600.0 / 2, "post_turns": seconds / 3600.0 / 2, "seed": 7}
    samples, _ = spiral_samples(case)
    trk = SpiralTracker(TrackerConfig())
    upd = trk.update
    c0 = time.process_time()
    for s in samples:
        upd(s)
    cpu = time.process_time() - c0
    return {"vectors": len(samples), "cpu_s": cpu, "per_s": len(samples) / cpu, "probes": probes, "dt_s": dt}


# =========================================================================== issue 12: imperfect plant data


def build_gap_matrix(seed: int = 20261217, replicates: int = REPLICATES) -> list:
    """Spiral cases with dropouts (issue 12): the combinations of the matrix (2 directions
    x 5 growths x 4 sizes) x ``replicates``, logged at 1 s or 10 s (alternating per
    replicate stratum), 1 to 8 probes, periods log-uniform 20 min to 5 h, and 1 to 3
    dropouts of all probes, each 0.05 to 0.7 turn long. In half of the cases the first
    dropout starts within 0.15 turn after the onset, before any tracker can have a period
    estimate; the others are at uniform times from the start to 0.3 turn before the end.
    The gap time is added to the run, so every case has 1.25 turns of data after its onset."""
    rng = np.random.default_rng(seed)
    combos = [(d, g, s) for d in DIRECTIONS for g in GROWTHS for s in SNRS]
    cases = []
    for r in range(replicates):
        n = len(combos)
        u_per = (rng.permutation(n) + rng.random(n)) / n
        probes = (rng.permutation(n) % 8) + 1
        dts = np.where(rng.permutation(n) % 2 == 0, 1.0, 10.0)
        for i, (d, g, s) in enumerate(combos):
            P = float(np.exp(np.log(1200.0) + u_per[i] * np.log(18000.0 / 1200.0)))
            pre = float(rng.uniform(0.25, 1.0))
            early = bool(rng.random() < 0.5)
            k = int(rng.integers(1, 4))
            gaps = []
            t_run = (pre + 1.25) * P
            for m in range(k):
                L = float(rng.uniform(0.05, 0.7)) * P
                if m == 0 and early:
                    a = pre * P + float(rng.uniform(0.0, 0.15)) * P
                else:
                    a = float(rng.uniform(0.0, max(t_run - 0.3 * P, 1.0)))
                gaps.append([round(a, 1), round(L, 1)])
            gaps.sort()
            merged = []  # shift later gaps so that gaps do not overlap (each keeps its length)
            for a, L in gaps:
                if merged and a < merged[-1][0] + merged[-1][1] + 60.0:
                    a = merged[-1][0] + merged[-1][1] + 60.0
                merged.append([a, L])
            cases.append({
                "id": len(cases), "direction": d, "growth_per_turn": float(g), "snr": float(s), "period_s": round(P, 1),
                "dt_s": float(dts[i]), "n_probes": int(probes[i]), "jitter": round(float(rng.uniform(0.2, 0.5)), 3),
                "independent_times": bool(rng.random() < 0.5), "sigma_um": round(float(rng.uniform(0.3, 1.0)), 3),
                "pre_turns": round(pre, 3), "post_turns": 1.25, "seed": int(rng.integers(2**31)),
                "gaps": merged, "early_gap": early,
            })
    return cases


def data_bound_turns(case, q):
    """The delay, gap time counted, of a tracker that confirms the instant it has seen ``q``
    turn of data after the onset in all, before and after dropouts together (so it may infer
    across a gap). It is a lower bound for every tracker that needs at least ``q`` turn of
    post-onset data: the gap-counted delay target cannot be met below it. In turns."""
    P = case["period_s"]
    t, ts, need = case["pre_turns"] * P, case["pre_turns"] * P, q * P  # s after T0, like the gaps
    for a, L in sorted(case["gaps"]):
        if a + L <= t:
            continue
        if a - t >= need:
            break
        need -= max(a - t, 0.0)
        t = a + L
    return (t + need - ts) / P


def _gap_of(t, gaps, P, ts):
    """The gap (index) that time t lies in or within a quarter period after, else None."""
    for i, (a, L) in enumerate(gaps):
        if T0 + a <= t <= T0 + a + L + 0.25 * P:
            return i
    return None


def run_gap_case(case):
    samples, tr = spiral_samples(case)
    trk = SpiralTracker(TrackerConfig())
    P, ts = case["period_s"], tr["ts"]
    nan_conf = 0
    c0 = time.process_time()
    for s in samples:
        e = trk.update(s)
        if e is not None and e.state == "spiral confirmed" and not math.isfinite(e.period_s):
            nan_conf += 1
    cpu = time.process_time() - c0
    al = trk.alarms
    conf = [a for a in al if a.kind == "confirmed" and a.t >= ts]
    first = conf[0] if conf else None
    ends = [a for a in al if a.kind == "ended" and first is not None and a.t > first.t]
    gap_ends = [a for a in ends if _gap_of(a.t, case["gaps"], P, ts) is not None]
    susp_early = [a for a in al if a.kind in ("suspected", "confirmed") and a.t < ts]
    out = {"id": case["id"], "snr": case["snr"], "dt_s": case["dt_s"], "n_probes": case["n_probes"],
           "early_gap": case["early_gap"], "vectors": len(samples), "cpu_s": cpu,
           "confirmed": first is not None, "delay_turns": (first.t - ts) / P if first is not None else math.inf,
           "direction_ok": None, "false_ends": len(ends), "false_ends_gap": len(gap_ends),
           "alarms_before_onset": len(susp_early), "nan_confirmed": nan_conf,
           "gap_alarms": sum(1 for a in al if a.kind == "gap")}
    out["delay_data_turns"] = math.inf
    if first is not None:
        out["direction_ok"] = first.estimate.direction == ("forward" if case["direction"] > 0 else "backward")
        # the same delay less the dropout time inside it: the time with data the tracker needed
        ov = sum(max(0.0, min(T0 + a + L, first.t) - max(T0 + a, ts)) for a, L in case["gaps"])
        out["delay_data_turns"] = (first.t - ts - ov) / P
    return out


def _resonance(W, Wn, zeta):
    """Unbalance response of one mode, r^2 / (1 - r^2 + 2 i zeta r), r = W / Wn: the phase
    lag -arg grows through the resonance (THEORY.md section 7)."""
    r = W / Wn
    return r * r / (1.0 - r * r + 2j * zeta * r)


def runup_streams() -> list:
    """Speed changes through a resonance at 1, 5 and 20 rpm/min (issue 12): a run-up 3000 ->
    3600 rpm and a coast-down 3600 -> 3000 rpm through a mode at 3300 rpm (damping 0.05),
    each with an hour steady before and after, and a drift inside one speed segment
    (3600 -> 3630 -> 3600 rpm, four times, within the 1 % tolerance) next to a sharp mode at
    3615 rpm (damping 0.01). Logged at 1 s (the 1 rpm/min run-up and coast-down at 5 s:
    10 h each), 2 or 3 probes, vector noise 0.3 to 0.6 um, speed scatter 1.5 rpm."""
    out = []
    for i, rate in enumerate((1.0, 5.0, 20.0)):
        for kind in ("run-up", "coast-down", "drift in segment"):
            out.append({"name": f"{kind} {rate:g} rpm/min", "kind": kind, "rate": rate, "seed": 100 + 10 * i + len(out),
                        "dt": 5.0 if (rate == 1.0 and kind != "drift in segment") else 1.0,
                        "probes": 2 + (len(out) % 2)})
    return out


def runup_samples(spec):
    rng = np.random.default_rng(spec["seed"])
    rate = spec["rate"] / 60.0  # rpm/s
    n = spec["probes"]
    if spec["kind"] == "drift in segment":
        leg = 30.0 / rate
        D = 8 * leg + 7200.0
        Wn, zeta = 3615.0, 0.01

        def speed(t):
            ph = np.clip(t - 3600.0, 0.0, 8 * leg) / leg  # 0..8 legs, up and down
            tri = np.where(np.floor(ph) % 2 == 0, ph % 1.0, 1.0 - ph % 1.0)
            return 3600.0 + 30.0 * np.where(ph >= 8, 0.0, tri)
    else:
        ramp = 600.0 / rate
        D = ramp + 7200.0
        Wn, zeta = 3300.0, 0.05
        a, b = (3000.0, 3600.0) if spec["kind"] == "run-up" else (3600.0, 3000.0)

        def speed(t):
            return a + (b - a) * np.clip((t - 3600.0) / ramp, 0.0, 1.0)
    t = _times(rng, D, spec["dt"], 0.3)
    W = speed(t)
    sig = rng.uniform(0.3, 0.6, n)
    U = rng.uniform(15, 40, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    run = rng.uniform(2, 8, n) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    H = _resonance(W, Wn, zeta)
    Wm = W + 1.5 * rng.standard_normal(t.size)  # measured speed, with its scatter
    samples = []
    for k in range(t.size):
        for j in range(n):
            z = run[j] + U[j] * H[k] + sig[j] / math.sqrt(2) * complex(rng.standard_normal(), rng.standard_normal())
            samples.append(Sample.from_phasor(T0 + float(t[k]), f"P{j}", z, float(Wm[k])))
    return samples


def run_runup(spec):
    samples = runup_samples(spec)
    trk = SpiralTracker(TrackerConfig())
    c0 = time.process_time()
    for s in samples:
        trk.update(s)
    cpu = time.process_time() - c0
    kinds = {}
    for a in trk.alarms:
        kinds[a.kind] = kinds.get(a.kind, 0) + 1
    rot = [a for a in trk.alarms if a.kind in ("suspected", "confirmed")]
    return {"name": spec["name"], "vectors": len(samples), "cpu_s": cpu, "alarms": kinds,
            "rotation_alarms": len(rot), "examples": [a.reason for a in rot[:2]]}


def quiet_samples(hours=24.0, probes=8, dt=1.0, seed=5):
    """A quiet machine: noise 0.3 to 0.6 um, a daily swing of 3 um along a line per probe,
    0.2 % outliers, at ``dt`` (s) for ``hours``."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(0.0, hours * 3600.0, dt)
    base = rng.uniform(20, 80, probes) * np.exp(1j * rng.uniform(0, 2 * math.pi, probes))
    dirs = np.exp(1j * rng.uniform(0, 2 * math.pi, probes))
    sig = rng.uniform(0.3, 0.6, probes)
    u = 3.0 * np.sin(2 * math.pi * (t - T0) / DAY)
    Z = base[None, :] + dirs[None, :] * u[:, None]
    Z = Z + sig / math.sqrt(2) * (rng.standard_normal(Z.shape) + 1j * rng.standard_normal(Z.shape))
    out = rng.random(Z.shape) < 0.002
    Z[out] += 30.0 * np.exp(1j * rng.uniform(0, 2 * math.pi, out.sum()))
    return [Sample.from_phasor(t[k], f"P{j}", Z[k, j], SPEED) for k in range(t.size) for j in range(probes)]


def checkpoint_study(hours=24.0, probes=8, after_h=1.0):
    """Checkpoint of an 8-probe tracker after ``hours`` at 1 Hz: JSON size, encode time
    (to_dict + json.dumps, median of 15), and whether a tracker restored from it gives the
    same alarms and estimates over the next ``after_h`` hours as the uninterrupted one."""
    samples = quiet_samples(hours + after_h, probes)
    k = int(hours * 3600) * probes
    trk = SpiralTracker(TrackerConfig())
    c0 = time.process_time()
    for s in samples[:k]:
        trk.update(s)
    cpu = time.process_time() - c0
    times = []
    for _ in range(15):
        w0 = time.perf_counter()
        text = json.dumps(trk.to_dict(), separators=(",", ":"))
        times.append(time.perf_counter() - w0)
    restored = SpiralTracker.from_dict(json.loads(text))
    n_al = len(trk.alarms)
    same = True
    for s in samples[k:]:
        e1, e2 = trk.update(s), restored.update(s)
        if (e1 is None) != (e2 is None) or (e1 is not None and json.dumps(e1.to_dict()) != json.dumps(e2.to_dict())):
            same = False
            break
    a1 = [a.to_dict() for a in trk.alarms[n_al:]]
    a2 = [a.to_dict() for a in restored.alarms[len(restored.alarms) - len(a1):]] if a1 else []
    same = same and json.dumps(a1) == json.dumps(a2)
    return {"bytes": len(text.encode()), "encode_ms": 1e3 * float(np.median(times)), "restore_same": bool(same),
            "vectors": k, "cpu_s": cpu, "alarms": n_al}


def _task(job):
    kind, arg = job
    return kind, {"gap": run_gap_case, "stream": run_stream, "runup": run_runup,
                  "checkpoint": lambda a: checkpoint_study(**a), "throughput": lambda a: throughput(**a)}[kind](arg)


def issue12(opts):
    """The benchmark set of issue 12, printed as one table."""
    cases = build_gap_matrix()
    if opts.cases is not None:
        cases = cases[:: max(len(cases) // max(opts.cases, 1), 1)][: opts.cases]
    if opts.only is not None:
        cases = [c for c in build_gap_matrix() if c["id"] in _ids(opts.only)] + cases * (opts.cases is not None)
        cases = list({c["id"]: c for c in cases}.values())
    streams = no_spiral_streams(opts.days_scale)
    if opts.streams is not None:
        streams = [s for i, s in enumerate(streams) if i in _ids(opts.streams)]
    streams += random_quiet_streams(opts.random_streams, seed=opts.random_seed)  # the first n of a draw for any n
    jobs = ([("checkpoint", {"hours": opts.checkpoint_hours})] * (opts.checkpoint_hours > 0)
            + [("runup", r) for r in runup_streams()] * (not opts.no_runups)
            + [("stream", s) for s in streams]
            + [("gap", c) for c in sorted(cases, key=lambda c: -c["period_s"] / c["dt_s"] * c["n_probes"])])
    wall = time.perf_counter()
    if opts.workers > 1:
        from multiprocessing import get_context

        with get_context("fork").Pool(opts.workers) as pool:
            res = pool.map(_task, jobs, chunksize=1)
    else:
        res = [_task(j) for j in jobs]
    best = throughput()
    wall = time.perf_counter() - wall
    gap = sorted([r for k, r in res if k == "gap"], key=lambda r: r["id"])
    st = [r for k, r in res if k == "stream" and not r["random"]]
    rq = [r for k, r in res if k == "stream" and r["random"]]
    ru = [r for k, r in res if k == "runup"]
    ck = next((r for k, r in res if k == "checkpoint"), {"bytes": 0, "encode_ms": 0.0, "restore_same": True})
    conf = [r for r in gap if r["confirmed"]]
    dir_acc = float(np.mean([r["direction_ok"] for r in conf])) if conf else math.nan
    big = [r for r in gap if r["snr"] >= 5]
    delays = [r["delay_turns"] for r in big]
    missed = [r["id"] for r in big if not r["confirmed"]]
    net = [r["delay_data_turns"] for r in big]
    by_id = {c["id"]: c for c in cases}
    bounds = {q: [data_bound_turns(by_id[r["id"]], q) for r in big] for q in (0.05, 0.1)}
    quiet_alarms = sum(s["alarms"].get("suspected", 0) + s["alarms"].get("confirmed", 0) for s in st)
    rq_alarms = {k: sum(s["alarms"].get(k, 0) for s in rq) for k in ("suspected", "confirmed", "data")}
    runup_alarms = sum(r["rotation_alarms"] for r in ru)
    vec = sum(r["vectors"] for r in gap + st + ru)
    cpu = sum(r["cpu_s"] for r in gap + st + ru)
    mixed = vec / cpu if cpu > 0 else math.nan
    rows = [
        ("direction correct (confirmed)", f"{100 * dir_acc:.1f} %", ">= 99 %", dir_acc >= 0.99),
        ("delay median, |b| >= 5 sigma, gap time counted", f"{_pct(delays, 50):.3f} turn", "<= 0.2", _pct(delays, 50) <= 0.2),
        ("delay p95", f"{_pct(delays, 95):.3f} turn", "<= 0.5", _pct(delays, 95) <= 0.5),
        ("delay less the dropout time in it, median (p95)", f"{_pct(net, 50):.3f} ({_pct(net, 95):.3f}) turn", "-",
         True),
        *[(f"bound: any tracker needing {q:g} turn of data, median (p95)",
           f"{_pct(b, 50):.3f} ({_pct(b, 95):.3f}) turn", "-", True) for q, b in bounds.items()],
        ("missed strong spirals (|b| >= 5 sigma)", f"{len(missed)} of {len(big)}", "0", not missed),
        ("false ends during gaps (all false ends)", f"{sum(r['false_ends_gap'] for r in gap)} "
         f"({sum(r['false_ends'] for r in gap)})", "0", sum(r["false_ends_gap"] for r in gap) == 0),
        ("'confirmed' with NaN estimates (updates)", f"{sum(r['nan_confirmed'] for r in gap)}", "0",
         sum(r["nan_confirmed"] for r in gap) == 0),
        (f"alarms on quiet days ({sum(s['days'] for s in st):.0f} d) + before onsets",
         f"{quiet_alarms} + {sum(r['alarms_before_onset'] for r in gap)}", "0",
         quiet_alarms + sum(r["alarms_before_onset"] for r in gap) == 0),
        (f"random quiet streams ({sum(s['days'] for s in rq):.0f} d): confirmed (suspected, data)",
         f"{rq_alarms['confirmed']} ({rq_alarms['suspected']}, {rq_alarms['data']})", "0 confirmed",
         rq_alarms["confirmed"] == 0),
        ("rotation alarms in run-ups/coast-downs/drifts", f"{runup_alarms}", "0", runup_alarms == 0),
        ("throughput, mixed set (best case)", f"{mixed:.0f} ({best['per_s']:.0f}) vectors/s", ">= 20,000", mixed >= 20000),
        (f"checkpoint, 8 probes after {opts.checkpoint_hours:g} h at 1 Hz", f"{ck['bytes'] / 1024:.1f} kB, "
         f"{ck['encode_ms']:.2f} ms", "<= 64 kB, 5 ms", ck["bytes"] <= 65536 and ck["encode_ms"] <= 5.0),
        ("restore equals uninterrupted", str(ck["restore_same"]), "True", ck["restore_same"]),
    ]
    out = {"wall_s": wall, "cases": len(gap), "confirmed": len(conf), "direction_accuracy": dir_acc,
           "delay_median_turns": _pct(delays, 50), "delay_p95_turns": _pct(delays, 95), "missed_strong": missed,
           "false_ends": sum(r["false_ends"] for r in gap), "false_ends_gap": sum(r["false_ends_gap"] for r in gap),
           "quiet_alarms": quiet_alarms, "runup_alarms": runup_alarms, "mixed_vectors_per_s": mixed,
           "best_vectors_per_s": best["per_s"],
           "delay_bound_turns": {f"{q:g}": {"median": _pct(b, 50), "p95": _pct(b, 95)} for q, b in bounds.items()},
           "checkpoint": ck, "streams": st, "random_streams": rq, "runups": ru, "per_case": gap,
           "targets": {name: {"value": v, "pass": bool(p)} for name, v, _, p in rows}}
    if opts.save:
        Path(opts.save).write_text(json.dumps(out, default=float))
    if opts.json:
        print(json.dumps(out, default=float))
        return 0 if all(p for *_, p in rows) else 1
    print(f"issue 12: {len(gap)} spiral cases with dropouts ({len(conf)} confirmed), {len(st)} quiet streams, "
          f"{len(ru)} speed changes; wall {wall:.0f} s")
    w = max(len(r[0]) for r in rows)
    print(f"{'metric':<{w}}  {'result':<28} {'target':<15} ")
    for name, v, target, p in rows:
        print(f"{name:<{w}}  {v:<28} {target:<15} {'PASS' if p else 'FAIL'}")
    for sub, sel in (("1 s", lambda r: r["dt_s"] == 1.0), ("10 s", lambda r: r["dt_s"] == 10.0),
                     ("gap within 0.15 turn of the onset", lambda r: r["early_gap"])):
        rr = [r for r in big if sel(r)]
        print(f"  {sub}: {len(rr)} strong cases, delay median {_pct([r['delay_turns'] for r in rr], 50):.3f}, "
              f"p95 {_pct([r['delay_turns'] for r in rr], 95):.3f} turn, missed {sum(not r['confirmed'] for r in rr)}, "
              f"{sum(r['vectors'] for r in rr) / max(sum(r['cpu_s'] for r in rr), 1e-9):.0f} vectors/s")
    for r in ru:
        print(f"  {r['name']}: {r['vectors']} vectors, alarms {r['alarms']}, {r['vectors'] / max(r['cpu_s'], 1e-9):.0f}"
              f" vectors/s {r['examples'][:1]}")
    for s in st:
        print(f"  quiet '{s['name']}': {s['days']:.1f} d, alarms {s['alarms']}, "
              f"{s['vectors'] / max(s['cpu_s'], 1e-9):.0f} vectors/s")
    for s in rq:
        if any(s["alarms"].get(k) for k in ("suspected", "confirmed", "data")):
            print(f"  quiet '{s['name']}': alarms {s['alarms']} {s['examples'][:1]}")
    print(f"  missed: {missed}; slowest: " + ", ".join(
        f"#{r['id']} {r['delay_turns']:.2f}" for r in sorted(big, key=lambda r: -r["delay_turns"])[:5]))
    return 0 if all(p for *_, p in rows) else 1


# =========================================================================== main


def _ids(text):
    """The case indices of a comma-separated list ("9,17,40"; "" or "none": no case)."""
    return {int(x) for x in text.split(",") if x.strip() and x.strip() != "none"}


def _pct(a, q):
    a = np.sort(np.asarray(a, float))
    if a.size == 0:
        return math.nan
    k = (a.size - 1) * q / 100
    lo, hi = int(math.floor(k)), int(math.ceil(k))
    if not math.isfinite(a[hi]):
        return math.inf if hi == lo or not math.isfinite(a[lo]) else math.inf
    return float(a[lo] + (a[hi] - a[lo]) * (k - lo))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cases", type=int, default=None, help="run only the first N cases (default all)")
    ap.add_argument("--days-scale", type=float, default=1.0, help="scale the no-spiral days (default 1: 32 days)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--list", action="store_true", help="print the case matrix and exit")
    ap.add_argument("--save", type=str, default=None, help="also write the JSON result to this file")
    ap.add_argument("--suite", choices=("issue12", "issue5"), default="issue12",
                    help="issue12: dropouts, quiet days, run-ups, checkpoint (default); issue5: the clean matrix")
    ap.add_argument("--checkpoint-hours", type=float, default=24.0,
                    help="hours at 1 Hz before the checkpoint (0: no checkpoint study)")
    ap.add_argument("--only", type=str, default=None,
                    help="issue12: run only these spiral cases, by id (\"9,17,40\"; with --cases, added to the subset)")
    ap.add_argument("--streams", type=str, default=None,
                    help="issue12: run only these quiet streams, by index 0-7 (\"7\"; \"none\": no stream)")
    ap.add_argument("--no-runups", action="store_true", help="issue12: skip the speed-change streams")
    ap.add_argument("--random-streams", type=int, default=20,
                    help="issue12: this many more quiet streams of 2 days, drawn at random (0: none; default 20)")
    ap.add_argument("--random-seed", type=int, default=20261218,
                    help="issue12: seed of that draw (another seed gives quiet streams the defaults never saw)")
    opts = ap.parse_args(argv)
    if opts.suite == "issue12" and not opts.list:
        return issue12(opts)
    cases = build_matrix() if opts.suite == "issue5" else build_gap_matrix()
    if opts.list:
        for c in cases:
            print(json.dumps(c))
        return 0
    end_cases = build_end_cases(cases)
    if opts.cases is not None:
        cases = cases[: opts.cases]
        end_cases = end_cases[: max(opts.cases // 8, 1)]
    streams = no_spiral_streams(opts.days_scale)
    wall = time.perf_counter()
    if opts.workers > 1:
        from multiprocessing import get_context

        with get_context("fork").Pool(opts.workers) as pool:
            st_async = pool.map_async(run_stream, streams, chunksize=1)
            end_async = pool.map_async(run_end_case, end_cases, chunksize=1)
            res = pool.map(run_case, sorted(cases, key=lambda c: -c["period_s"] / c["dt_s"] * c["n_probes"]),
                           chunksize=1)
            st = st_async.get()
            ends = end_async.get()
    else:
        res = [run_case(c) for c in cases]
        st = [run_stream(s) for s in streams]
        ends = [run_end_case(c) for c in end_cases]
    res.sort(key=lambda r: r["id"])
    tp = throughput()
    wall = time.perf_counter() - wall

    conf = [r for r in res if r["confirmed"]]
    dir_acc = float(np.mean([r["direction_ok"] for r in conf])) if conf else math.nan
    big = [r for r in res if r["snr"] >= 5]
    delays = [r["delay_turns"] for r in big]
    med, p95 = _pct(delays, 50), _pct(delays, 95)
    eo = np.array([r["e_omega"] for r in res], float)
    ea = np.array([r["e_alpha"] for r in res], float)
    ok = np.isfinite(eo) & np.isfinite(ea)
    rms_o = float(np.sqrt(np.mean(eo[ok] ** 2))) if ok.any() else math.nan
    rms_a = float(np.sqrt(np.mean(ea[ok] ** 2))) if ok.any() else math.nan
    beo = np.array([r["batch_e_omega"] for r in res], float)
    bea = np.array([r["batch_e_alpha"] for r in res], float)
    bok = np.isfinite(beo) & np.isfinite(bea)
    days = sum(s["days"] for s in st)
    false_ns = sum(s["false_confirmed"] for s in st)
    false_pre = sum(r["false_before_onset"] for r in res)
    vec = sum(r["vectors"] for r in res) + sum(s["vectors"] for s in st)
    cpu = sum(r["cpu_s"] for r in res) + sum(s["cpu_s"] for s in st)
    by_snr = {}
    for s in SNRS:
        rr = [r for r in res if r["snr"] == s]
        e = np.array([r["e_omega"] for r in rr], float)
        a = np.array([r["e_alpha"] for r in rr], float)
        m = np.isfinite(e) & np.isfinite(a)
        by_snr[str(s)] = {"cases": len(rr), "confirmed": sum(r["confirmed"] for r in rr),
                          "delay_median_turns": _pct([r["delay_turns"] for r in rr], 50),
                          "delay_p95_turns": _pct([r["delay_turns"] for r in rr], 95),
                          "rms_e_omega": float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else math.nan,
                          "rms_e_alpha": float(np.sqrt(np.mean(a[m] ** 2))) if m.any() else math.nan,
                          "no_estimate_at_one_turn": int((~m).sum())}
    targets = {
        "direction >= 99 % of confirmed": (dir_acc, dir_acc >= 0.99),
        "delay median <= 0.25 turn (|b| >= 5 sigma)": (med, med <= 0.25),
        "delay p95 <= 0.5 turn (|b| >= 5 sigma)": (p95, p95 <= 0.5),
        "RMS omega error / CRB <= 1.5 after one turn": (rms_o, rms_o <= 1.5),
        "RMS alpha error / CRB <= 1.5 after one turn": (rms_a, rms_a <= 1.5),
        "no 'spiral confirmed' in no-spiral data": (false_ns + false_pre, false_ns + false_pre == 0),
        "throughput >= 20,000 vectors/s (replay, 1 core)": (tp["per_s"], tp["per_s"] >= 20000),
    }
    e_conf = [r for r in ends if r["confirmed_before_off"]]
    e_big = [r for r in e_conf if r["snr"] >= 5]
    end = {"cases": len(ends), "confirmed_before_off": len(e_conf),
           "latency_median_turns": _pct([r["latency_turns"] for r in e_conf], 50),
           "latency_p95_turns": _pct([r["latency_turns"] for r in e_conf], 95),
           "latency_median_turns_snr5": _pct([r["latency_turns"] for r in e_big], 50),
           "latency_p95_turns_snr5": _pct([r["latency_turns"] for r in e_big], 95),
           "not_ended": sum(1 for r in e_conf if not math.isfinite(r["latency_turns"])),
           "ended_before_off": sum(r["ended_before_off"] for r in e_conf),
           "reconfirmed_after_off": sum(r["reconfirmed_after_off"] for r in e_conf), "per_case": ends}
    out = {
        "cases": len(res), "confirmed": len(conf), "direction_accuracy": dir_acc,
        "delay_median_turns": med, "delay_p95_turns": p95, "delay_cases": len(big),
        "rms_e_omega": rms_o, "rms_e_alpha": rms_a, "cases_with_estimate_at_one_turn": int(ok.sum()),
        "batch_rms_e_omega": float(np.sqrt(np.mean(beo[bok] ** 2))) if bok.any() else math.nan,
        "batch_rms_e_alpha": float(np.sqrt(np.mean(bea[bok] ** 2))) if bok.any() else math.nan,
        "by_snr": by_snr, "no_spiral_days": days, "false_confirmed_no_spiral": false_ns,
        "false_confirmed_before_onset": false_pre, "streams": st, "throughput": tp,
        "matrix_vectors_per_cpu_s": vec / cpu if cpu > 0 else math.nan, "wall_s": wall, "end": end,
        "targets": {k: {"value": v, "pass": bool(p)} for k, (v, p) in targets.items()},
        "per_case": res,
    }
    if opts.save:
        Path(opts.save).write_text(json.dumps(out, default=float))
    if opts.json:
        print(json.dumps(out, default=float))
        return 0
    print(f"spiral cases: {len(res)} ({len(conf)} confirmed), no-spiral data: {days:.0f} days, wall {wall:.0f} s")
    print(f"{'snr':>5} {'cases':>5} {'conf':>5} {'delay med':>9} {'p95':>6} {'rms e_w':>8} {'rms e_a':>8} {'no est':>6}")
    for s, b in by_snr.items():
        print(f"{float(s):5.0f} {b['cases']:5d} {b['confirmed']:5d} {b['delay_median_turns']:9.3f} "
              f"{b['delay_p95_turns']:6.3f} {b['rms_e_omega']:8.2f} {b['rms_e_alpha']:8.2f} "
              f"{b['no_estimate_at_one_turn']:6d}")
    missed = [r["id"] for r in res if not r["confirmed"]]
    slow = sorted(big, key=lambda r: -r["delay_turns"])[:5]
    worst = sorted([r for r in res if np.isfinite(r["e_omega"])], key=lambda r: -abs(r["e_omega"]))[:5]
    print(f"not confirmed by 1.25 turns: {missed}; slowest (|b| >= 5 sigma): "
          + ", ".join(f"#{r['id']} {r['delay_turns']:.2f}" for r in slow)
          + "; largest |e_omega|: " + ", ".join(f"#{r['id']} {r['e_omega']:+.1f}" for r in worst))
    print(f"batch estimator (onset to one turn): RMS e_omega {out['batch_rms_e_omega']:.2f}, "
          f"e_alpha {out['batch_rms_e_alpha']:.2f} (x CRB)")
    for s in st:
        print(f"  no-spiral '{s['name']}': {s['days']:.1f} d, {s['vectors']} vectors, alarms {s['alarms']}, "
              f"{s['vectors'] / max(s['cpu_s'], 1e-9):.0f} vectors/s")
    print(f"end of a spiral ({end['cases']} cases, heat input off after one turn, {end['confirmed_before_off']} "
          f"confirmed before): latency to 'spiral ended' median {end['latency_median_turns']:.3f} turn, p95 "
          f"{end['latency_p95_turns']:.3f} (|b| >= 5 sigma: {end['latency_median_turns_snr5']:.3f}, "
          f"{end['latency_p95_turns_snr5']:.3f}); not ended within a turn {end['not_ended']}, ended before the "
          f"switch-off {end['ended_before_off']}, confirmed again after the end {end['reconfirmed_after_off']}")
    print(f"throughput: {tp['per_s']:.0f} vectors/s ({tp['probes']} probes, {tp['dt_s']:.0f} s, {tp['vectors']} "
          f"vectors); whole benchmark {out['matrix_vectors_per_cpu_s']:.0f} vectors/s per core")
    for k, (v, p) in targets.items():
        print(f"{'PASS' if p else 'FAIL'}  {k}: {v:.4g}")
    return 0 if all(p for _, p in targets.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
