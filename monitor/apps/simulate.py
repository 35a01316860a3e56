"""Slow-time simulator of spiral vibration: hot-spot bows, the 1x vectors they make, a historian.

Model (THEORY.md sections 4-7; docs/scenario.md gives the scenario file). The state is
the rotor-fixed thermal bow of each simulated hot spot, w_j = x~_h,j + i x~_v,j (um).
Averaged over a revolution (the thermal time scale is far longer than 1/W), the thermal
equation dx~_T/dt = p W s~ - q x~_T reads

    dw_j/dt = p_j W (iW)^k_j f_j(|sigma_j|) sigma_j - q_j w_j,
    sigma = G(W) w + sigma_u(W)                                   (model.response)

with sigma_j the forward (rotor-fixed) part of hot spot j's 1x displacement (bow plus
residual unbalance), k_j = 0, 1, 2 for the displacement, velocity and acceleration
mechanisms, and f_j an optional amplitude saturation (1 without one; with one the heat
ratio falls with vibration level, so a growing spiral settles on a limit circle):

    rational:  f = 1 / (1 + r^2),     tanh:  f = tanh(r) / r,     r = 2 |sigma_j| / s_pp

(s_pp = ``saturation_um_pp``, the hot-spot orbit, peak to peak, at which f = 1/2 or
tanh(1) = 0.76). Without saturation the system is linear between events and is
advanced exactly with the matrix exponential; with one, by scipy's DOP853. Its
linearisation has the quasi-static thermal eigenvalues lambda_T - iW (exact to O(q/W));
the truth table carries both those and model.thermal.thermal_modes' exact ones.

Probe p reads the 1x phasor (um, 0-peak; signal Re(z exp(i W t)))

    z_p = P_u,p(W) + P_w,p(W) w + runout_p + drift_p(t) + daily_p(t) + walk_p(t) + k_p (L_f(t) - L_ref)

(L_f: the load through a first-order lag, k_p the load sensitivity: a load change moves
the vector along a straight line). A sample is A = gain 2 |z_p| + bias + noise,
phase lag = -arg z_p + bias + noise, taken at the historian's scan times (interval and
jitter), minus dropouts and outages, then stored by exception (amplitude or phase moved
more than a deadband since the last stored value, or a heartbeat).

The speed schedule is steps and linear ramps; a ramp is followed as a staircase of
``ramp_step_rpm`` steps (the response matrices depend on speed; they are computed per
distinct speed, one banded LU each, and cached).

>>> sc = parse_scenario(tomllib.loads(text), source="x.toml")       # doctest: +SKIP
>>> sim = simulate(sc)                                              # doctest: +SKIP
>>> sim.recording.samples.head()                                    # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.linalg as sla
from scipy.integrate import solve_ivp

import model
from model.response import bow_response, mechanism_factor, unbalance_response
from model.thermal import HeatInput, mechanism_order, thermal_modes
from monitor.apps.scenario import DAY, ProbeSpec, RPM, SCHEMA, Scenario, ScenarioError, Storage, load_scenario, parse_scenario

# load_scenario, parse_scenario and ScenarioError are re-exported: docs/scenario.md imports them from here
__all__ = ["Simulation", "simulate", "resolve_q", "speed_at", "fit_spiral", "SpiralFit", "phasors",
           "load_scenario", "parse_scenario", "ScenarioError", "Scenario"]
from monitor.io.records import SAMPLE_COLUMNS, Event, Metadata, ProbeInfo, Recording
from spiralwatch_errors import SpiralwatchError

# =========================================================================== parsing helpers


# =========================================================================== scenario


# =========================================================================== simulation


@dataclass(frozen=True, eq=False)
class Simulation:
    """What :func:`simulate` returns: the recording, its segments and a JSON-ready summary."""

    recording: Recording
    segments: tuple
    summary: dict
    warnings: tuple = ()


def _resolve_machine(sc: Scenario, spec: str | None = None):
    spec = sc.machine if spec is None else spec
    p = Path(spec)
    if not p.is_absolute():
        cand = Path(sc.base_dir) / p
        if cand.exists():
            p = cand
    return model.load_machine(p if p.exists() else spec)


def resolve_q(sc: Scenario, system) -> Scenario:
    """Fix q of the hot spots that give ``q_period_s`` instead of q.

    Hot spots with the same (q_period_s, q_machine, h_speed_rpm) form a group sharing one q:
    the one for which the leading thermal mode (``model.thermal.thermal_modes``, all of the
    group active with their h at h_speed_rpm on q_machine, default the scenario's machine)
    turns with period q_period_s. Since lambda_T - iW scales with q at fixed h to
    O(q/W), q_{n+1} = q_n T(q_n) / T_target converges in a few steps.
    """
    import dataclasses

    groups: dict = {}
    for h in sc.hotspots:
        if h.q_period_s is not None:
            groups.setdefault((h.q_period_s, h.q_machine, h.h_speed_rpm), []).append(h)
    if not groups:
        return sc
    solved = {}
    for (target, mach, hs_rpm), members in groups.items():
        sysm = system if mach is None else _resolve_machine(sc, mach)
        W = hs_rpm * RPM

        def period(q):
            inputs = [HeatInput(h.name, h.mechanism, q, h.h * q / W ** (mechanism_order(h.mechanism) + 1))
                      for h in members]
            tm = thermal_modes(sysm, W, inputs)
            i = int(np.argmax(tm.alpha_per_s))
            return float(tm.period_s[i])

        q = 1e-3
        for _ in range(30):
            T = period(q)
            if not math.isfinite(T):
                raise ScenarioError(f"[[hotspot]] {members[0].name!r}: q_period_s={target:g} s: the thermal mode "
                                    f"does not turn at {hs_rpm:g} rpm on {sysm.name!r} ({sc.source})")
            q_new = q * T / target
            if abs(q_new - q) <= 1e-10 * q:
                q = q_new
                break
            q = q_new
        for h in members:
            solved[h.name] = q
    hot = []
    for h in sc.hotspots:
        if h.name in solved:
            q = solved[h.name]
            h = dataclasses.replace(h, q=q, p=h.h * q / (h.h_speed_rpm * RPM) ** (mechanism_order(h.mechanism) + 1))
        hot.append(h)
    return dataclasses.replace(sc, hotspots=tuple(hot))


def _speed_pieces(sc: Scenario):
    """[(t0, t1, rpm_used, ramp)] constant-speed pieces covering [0, duration]; ramps as staircases."""
    pieces = []
    entries = list(sc.schedule)
    cur = entries[0].speed_rpm
    t = 0.0
    for k, e in enumerate(entries):
        if e.t > t:
            pieces.append((t, e.t, cur, None))
        if e.ramp_s > 0 and e.speed_rpm != cur:
            n = max(1, int(math.ceil(abs(e.speed_rpm - cur) / sc.ramp_step_rpm)))
            edges = np.linspace(e.t, e.t + e.ramp_s, n + 1)
            for i in range(n):
                frac = (i + 0.5) / n
                pieces.append((edges[i], edges[i + 1], cur + frac * (e.speed_rpm - cur), (e.t, e.ramp_s, cur, e.speed_rpm)))
            t = e.t + e.ramp_s
        else:
            t = e.t
        cur = e.speed_rpm
    if t < sc.duration_s:
        pieces.append((t, sc.duration_s, cur, None))
    return pieces


def speed_at(sc: Scenario, times) -> np.ndarray:
    """The scheduled speed (rpm) at ``times`` (s after the start): steps and linear ramps."""
    times = np.asarray(times, float)
    out = np.full(times.shape, sc.schedule[0].speed_rpm)
    cur = sc.schedule[0].speed_rpm
    for e in sc.schedule:
        if e.ramp_s > 0:
            frac = np.clip((times - e.t) / e.ramp_s, 0.0, 1.0)
            sel = times >= e.t
            out = np.where(sel, cur + frac * (e.speed_rpm - cur), out)
        else:
            out = np.where(times >= e.t, e.speed_rpm, out)
        cur = e.speed_rpm
    return out


class _Responses:
    """Per-speed response matrices (cached): probe and hot-spot phasors of bow and unbalance."""

    def __init__(self, system, hot_names, probe_idx, unbalance):
        self.system, self.hot, self.idx, self.unb = system, hot_names, probe_idx, unbalance
        self.cache: dict = {}

    def at(self, rpm: float):
        key = round(float(rpm), 9)
        hit = self.cache.get(key)
        if hit is None:
            W = key * RPM
            dyn = self.system.dynamic_stiffness(W)
            m = len(self.hot)
            if m:
                br = bow_response(self.system, W, self.hot, dynamic=dyn)
                G, Pw = np.array(br.forward), np.array(br.probe_complex)[self.idx]
            else:
                G, Pw = np.zeros((0, 0), complex), np.zeros((len(self.idx), 0), complex)
            if self.unb and W > 0:
                ur = unbalance_response(self.system, W, self.unb, self.hot, dynamic=dyn)
                su, Pu = np.array(ur.forward) * 1e6, np.array(ur.probe)[self.idx] * 1e6
            else:
                su, Pu = np.zeros(m, complex), np.zeros(len(self.idx), complex)
            hit = (G, Pw, su, Pu)
            if len(self.cache) > 20000:
                self.cache.clear()
            self.cache[key] = hit
        return hit


def _sat(kind: str, r):
    r = np.asarray(r, float)
    if kind == "rational":
        return 1.0 / (1.0 + r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > 1e-8, np.tanh(r) / np.where(r > 1e-8, r, 1.0), 1.0 - r * r / 3.0)


def _advance_linear(A, b, w0, t0, times):
    """w(t) for dw/dt = A w + b from w(t0) = w0, exactly (matrix exponential), at sorted ``times``."""
    m = len(w0)
    aug = np.zeros((m + 1, m + 1), complex)
    aug[:m, :m], aug[:m, m] = A, b
    y = np.append(w0, 1.0)
    out = np.empty((len(times), m), complex)
    tp = t0
    for i, t in enumerate(times):
        if t > tp:
            y = sla.expm((t - tp) * aug) @ y
            tp = t
        out[i] = y[:m]
    return out


def simulate(sc: Scenario, *, system=None, progress=None) -> Simulation:
    """Run a scenario: the 1x samples a historian would store, the events, metadata and truth.

    Parameters
    ----------
    sc : Scenario
        From :func:`load_scenario` or :func:`parse_scenario`.
    system : RotorSystem, optional
        The machine (default: loaded from ``sc.machine``).
    progress : callable(done, total), optional

    Returns
    -------
    Simulation
        ``recording`` (monitor.io.records.Recording: samples DataFrame, events, Metadata,
        truth DataFrame), ``segments`` (one dict per constant-speed, constant-input
        piece with its thermal eigenvalue) and ``summary`` (JSON-ready).
    """
    system = system if system is not None else _resolve_machine(sc)
    sc = resolve_q(sc, system)
    warnings: list[str] = []
    seq = np.random.SeedSequence(sc.seed)
    rng_jit, rng_noise, rng_drop, rng_walk, rng_bad, rng_speed = (np.random.default_rng(s) for s in seq.spawn(6))

    # ---- probes
    pinfo = dict(sc.probe_overrides)
    include = sc.probe_names
    defaults = sc.probe_defaults
    machine_probes = [p.name for p in system.probes]
    names = list(include) if include is not None else machine_probes
    for nm in list(names) + list(pinfo):
        if nm not in machine_probes:
            raise ScenarioError(f"probe {nm!r} is not a probe of machine {system.name!r} "
                                f"(has: {', '.join(machine_probes) or 'none'}) ({sc.source})")
    for nm in pinfo:
        if nm not in names:
            raise ScenarioError(f"[probe.{nm!r}]: probe not in [probes] names ({sc.source})")
    if not names:
        raise ScenarioError(f"machine {system.name!r} has no probes to record ({sc.source})")
    specs = []
    for nm in names:
        kw = dict(defaults)
        kw.update(pinfo.get(nm, {}))
        specs.append(ProbeSpec(nm, **kw))
    pidx = [machine_probes.index(nm) for nm in names]
    for o in sc.outages:
        for nm in o.probes:
            if nm not in names:
                raise ScenarioError(f"[[outage]]: probe {nm!r} is not recorded (have: {', '.join(names)}) ({sc.source})")

    # ---- hot spots
    hot = list(sc.hotspots)
    for h in hot:
        system.hotspot(h.name)  # ModelError naming the known ones
    hot_names = [h.name for h in hot]
    m = len(hot)

    # ---- unbalance (optionally scaled and turned to a target vector)
    unb = list(sc.unbalance)
    if sc.unbalance_target is not None:
        tg = sc.unbalance_target
        tsys = system if tg.get("machine") is None else _resolve_machine(sc, tg["machine"])
        tprobes = [p.name for p in tsys.probes]
        rpm_t = tg["speed_rpm"] or sc.schedule[0].speed_rpm
        if rpm_t <= 0:
            raise ScenarioError(f"[unbalance_target]: give speed_rpm (the start speed is 0) ({sc.source})")
        if "probe" in tg:
            if tg["probe"] not in tprobes:
                raise ScenarioError(f"[unbalance_target]: probe {tg['probe']!r} is not a probe of machine "
                                    f"{tsys.name!r} ({sc.source})")
            z0 = unbalance_response(tsys, rpm_t * RPM, unb).probe[tprobes.index(tg["probe"])] * 1e6
            zt = 0.5 * tg["amplitude_um_pp"] * np.exp(-1j * np.deg2rad(tg["phase_lag_deg"]))
            what = f"probe {tg['probe']!r}"
        else:
            tsys.hotspot(tg["hotspot"])  # ModelError naming the known ones
            z0 = unbalance_response(tsys, rpm_t * RPM, unb, [tg["hotspot"]]).forward[0] * 1e6
            zt = 0.5 * tg["orbit_um_pp"] * z0 / abs(z0) if abs(z0) else 0
            what = f"hot spot {tg['hotspot']!r}"
        if abs(z0) == 0:
            raise ScenarioError(f"[unbalance_target]: the unbalance gives no response at {what} ({sc.source})")
        fac = zt / z0
        unb = [(w, me * abs(fac), ang + np.rad2deg(np.angle(fac))) for w, me, ang in unb]
    resp = _Responses(system, hot_names, pidx, unb)

    # ---- warnings: speeds outside bearing tables (where samples are taken)
    pieces = _speed_pieces(sc)
    rpms = np.array(sorted({round(pc[2], 6) for pc in pieces if pc[2] >= max(sc.min_speed_rpm, 1e-9)}))
    by_range: dict = {}
    for t in system.tables:
        if len(t.speeds) > 1 and len(rpms):
            lo, hi = t.speeds[0] / RPM, t.speeds[-1] / RPM
            out = rpms[(rpms < lo * (1 - 1e-9)) | (rpms > hi * (1 + 1e-9))]
            if len(out):
                by_range.setdefault((lo, hi, out.min(), out.max()), []).append(t.name)
    for (lo, hi, a, b), tabs in by_range.items():
        which = f"{tabs[0]!r}" if len(tabs) == 1 else f"{tabs[0]!r} and {len(tabs) - 1} more"
        rng = f"{a:.0f} rpm" if a == b else f"{a:.0f}-{b:.0f} rpm"
        warnings.append(f"speeds {rng} lie outside the coefficient table of {which} ({lo:g}-{hi:g} rpm): "
                        "coefficients held at the table end")

    # ---- time grids
    D = sc.duration_s
    n_scan = int(math.floor(D / sc.interval_s + 1e-9)) + 1
    scan = np.arange(n_scan) * sc.interval_s
    if sc.jitter_s > 0:
        scan = scan + rng_jit.uniform(-sc.jitter_s, sc.jitter_s, n_scan)
    scan = np.clip(scan, 0.0, D)
    n_tr = int(math.floor(D / sc.truth_interval_s + 1e-9)) + 1
    truth_t = np.arange(n_tr) * sc.truth_interval_s
    all_t = np.unique(np.concatenate([scan, truth_t]))

    # ---- pieces: constant speed and constant inputs
    cuts = sorted({ev.t for ev in sc.events if 0 < ev.t < D})
    split = []
    for (a, b, rpm, ramp) in pieces:
        inner = [c for c in cuts if a < c < b]
        edges = [a, *inner, b]
        split += [(edges[i], edges[i + 1], rpm, ramp) for i in range(len(edges) - 1) if edges[i + 1] > edges[i]]
    pieces = split

    active = {h.name: h.active for h in hot}
    pval = {h.name: h.p for h in hot}
    qval = {h.name: h.q for h in hot}
    load_target, load_f = sc.load_initial, sc.load_initial
    ev_i = 0
    events_out = []
    for e in sc.schedule:
        if e.ramp_s > 0:
            txt = f"ramp to {e.speed_rpm:g} rpm over {e.ramp_s:g} s"
        else:
            txt = f"speed {e.speed_rpm:g} rpm"
        events_out.append(Event(sc.start + e.t, "speed", float(e.speed_rpm), txt))

    w = np.zeros(m, complex)
    W_all = np.empty((len(all_t), m), complex)
    seg_of_t = np.empty(len(all_t), int)
    load_all = np.empty(len(all_t))
    segments = []
    eig_cache: dict = {}
    npieces = len(pieces)
    for ip, (a, b, rpm, ramp) in enumerate(pieces):
        # events at the start of this piece
        while ev_i < len(sc.events) and sc.events[ev_i].t <= a + 1e-9:
            ev = sc.events[ev_i]
            ev_i += 1
            txt = ev.text
            if ev.kind in ("brushes_in", "brushes_out"):
                for nm in ev.hotspots:
                    active[nm] = ev.kind == "brushes_in"
                txt = txt or f"{'brushes in' if ev.kind == 'brushes_in' else 'brushes out'} ({', '.join(ev.hotspots)})"
            elif ev.kind == "heat_ratio":
                for nm in ev.hotspots:
                    h = next(x for x in hot if x.name == nm)
                    if ev.q is not None:
                        qval[nm] = ev.q
                    if ev.value is not None:
                        k = mechanism_order(h.mechanism)
                        pval[nm] = ev.value * qval[nm] / (h.h_speed_rpm * RPM) ** (k + 1)
                    elif ev.p is not None:
                        pval[nm] = ev.p
                txt = txt or f"heat ratio ({', '.join(ev.hotspots)})"
            elif ev.kind == "load":
                load_target = ev.value
                txt = txt or f"load {ev.value:g} {sc.load_unit}"
            if ev.logged:
                events_out.append(Event(sc.start + ev.t, ev.kind, ev.value, txt))
        last = ip == npieces - 1
        sel = np.flatnonzero((all_t >= a) & ((all_t <= b) if last else (all_t < b)))
        G, Pw, su, Pu = resp.at(rpm)
        W = rpm * RPM
        gain = np.array([(pval[h.name] * W * mechanism_factor(W, h.mechanism)) if active[h.name] else 0.0
                         for h in hot], complex)
        q = np.array([qval[h.name] for h in hot])
        A = -np.diag(q).astype(complex) + gain[:, None] * G
        bvec = gain * su
        sat = [(j, h) for j, h in enumerate(hot) if active[h.name] and h.saturation_um_pp is not None and W > 0]
        times = all_t[sel]
        if m == 0:
            traj, w_end = np.zeros((len(times), 0), complex), w
        elif not sat:
            traj = _advance_linear(A, bvec, w, a, times) if len(times) else np.zeros((0, m), complex)
            w_end = _advance_linear(A, bvec, w, a, np.array([b]))[0]
        else:
            qd = -np.diag(q).astype(complex)
            spp = np.array([h.saturation_um_pp or np.inf for h in hot])
            kinds = [h.saturation for h in hot]
            sat_mask = np.array([h.saturation_um_pp is not None for h in hot])

            def rhs(t, y, G=G, su=su, gain=gain, qd=qd):
                ww = y[:m] + 1j * y[m:]
                sig = G @ ww + su
                f = np.ones(m)
                for j in range(m):
                    if sat_mask[j]:
                        f[j] = _sat(kinds[j], 2 * abs(sig[j]) / spp[j])
                dw = gain * f * sig + qd @ ww
                return np.concatenate([dw.real, dw.imag])

            y0 = np.concatenate([w.real, w.imag])
            te = np.concatenate([times, [b]]) if (len(times) == 0 or times[-1] < b) else times
            sol = solve_ivp(rhs, (a, b), y0, method="DOP853", t_eval=te, rtol=1e-9,
                            atol=1e-9 * max(1.0, float(np.max(np.abs(y0)) if len(y0) else 1.0)))
            if not sol.success:
                raise SpiralwatchError(f"bow integration failed on [{a:g}, {b:g}] s: {sol.message}")
            Y = sol.y[:m] + 1j * sol.y[m:]
            traj = Y[:, : len(times)].T
            w_end = Y[:, -1]
        W_all[sel] = traj
        # load through its first-order lag
        if sc.load_tau_s > 0:
            load_all[sel] = load_target + (load_f - load_target) * np.exp(-(times - a) / sc.load_tau_s)
            load_f = load_target + (load_f - load_target) * math.exp(-(b - a) / sc.load_tau_s)
        else:
            load_all[sel] = load_target
            load_f = load_target
        seg_of_t[sel] = len(segments)
        # thermal eigenvalue of this piece
        act = tuple((h.name, h.mechanism, qval[h.name], pval[h.name]) for h in hot if active[h.name])
        key = (round(rpm, 9), act, tuple(q))
        if key not in eig_cache:
            eig_cache[key] = _eigen(system, W if rpm >= sc.min_speed_rpm else 0.0, hot, act, qval, A)
        ex = eig_cache[key]
        heat = {h.name: {"active": bool(active[h.name]), "p": pval[h.name], "q_per_s": qval[h.name],
                         "h": pval[h.name] * W ** (mechanism_order(h.mechanism) + 1) / qval[h.name]} for h in hot}
        segments.append({"t0_s": a, "t1_s": b, "speed_rpm": rpm, "ramp": ramp is not None,
                         "active": [x[0] for x in act], "load": load_target, "heat": heat, **ex})
        w = w_end
        if progress is not None:
            progress(ip + 1, npieces)
    # events after the last piece start (at t = duration) are logged too
    while ev_i < len(sc.events):
        ev = sc.events[ev_i]
        ev_i += 1
        if ev.logged:
            events_out.append(Event(sc.start + ev.t, ev.kind, ev.value, ev.text))
    events_out.sort(key=lambda e: e.t)

    # ---- the noiseless 1x phasor of every probe at every time
    speed_lin = speed_at(sc, all_t)
    npb = len(specs)
    Z = np.empty((len(all_t), npb), complex)
    for iseg, seg in enumerate(segments):
        sel = seg_of_t == iseg
        if not np.any(sel):
            continue
        G, Pw, su, Pu = resp.at(seg["speed_rpm"])
        Z[sel] = Pu[None, :] + W_all[sel] @ Pw.T
    walk_grid_dt = max(60.0, sc.interval_s)
    ng = int(math.ceil(D / walk_grid_dt)) + 2
    grid = np.arange(ng) * walk_grid_dt
    for j, ps in enumerate(specs):
        off = ps.runout + ps.drift_per_day * (all_t / DAY) + ps.load_sensitivity * (load_all - sc.load_reference)
        if ps.daily:
            tod = ((sc.start + all_t) % DAY) / 3600.0
            off = off + ps.daily * np.cos(2 * np.pi * (tod - ps.daily_peak_hour) / 24.0)
        if ps.random_walk_per_sqrt_h > 0:
            s = ps.random_walk_per_sqrt_h / 2.0 * math.sqrt(walk_grid_dt / 3600.0)  # um pp -> 0-peak
            inc = s / math.sqrt(2) * (rng_walk.standard_normal(ng) + 1j * rng_walk.standard_normal(ng))
            inc[0] = 0
            walk = np.cumsum(inc)
            off = off + np.interp(all_t, grid, walk.real) + 1j * np.interp(all_t, grid, walk.imag)
        Z[:, j] = Z[:, j] + off
        below = speed_lin < sc.min_speed_rpm
        Z[below, j] = np.nan

    # ---- truth table
    ti = np.searchsorted(all_t, truth_t)
    truth = {"t_s": sc.start + truth_t, "speed_rpm": speed_lin[ti], "load": load_all[ti]}
    seg_t = seg_of_t[ti]
    truth["active_hotspots"] = [",".join(segments[s]["active"]) for s in seg_t]
    for key_ in ("alpha_per_s", "omega_rad_s", "period_s", "sim_alpha_per_s", "sim_omega_rad_s"):
        truth[key_] = np.array([segments[s][key_] for s in seg_t], float)
    truth["direction"] = [segments[s]["direction"] for s in seg_t]
    for j, ps in enumerate(specs):
        truth[f"z_re_um[{ps.name}]"] = Z[ti, j].real
        truth[f"z_im_um[{ps.name}]"] = Z[ti, j].imag
    sig = np.empty((len(ti), m), complex)  # forward 1x displacement of each hot spot (um)
    fsat = np.ones((len(ti), m))
    for iseg in np.unique(seg_t):
        sel = seg_t == iseg
        G, _, su, _ = resp.at(segments[iseg]["speed_rpm"])
        sig[sel] = W_all[ti[sel]] @ G.T + su[None, :]
    for j, h in enumerate(hot):
        truth[f"bow_h_um[{h.name}]"] = W_all[ti, j].real
        truth[f"bow_v_um[{h.name}]"] = W_all[ti, j].imag
        truth[f"orbit_um_pp[{h.name}]"] = 2 * np.abs(sig[:, j])
        h_now = np.array([segments[s]["heat"][h.name]["h"] if segments[s]["heat"][h.name]["active"] else 0.0
                          for s in seg_t])
        f = _sat(h.saturation, 2 * np.abs(sig[:, j]) / h.saturation_um_pp) if h.saturation_um_pp else np.ones(len(ti))
        truth[f"h_eff[{h.name}]"] = h_now * f
        fsat[:, j] = f
    # eigenvalue at the saturated heat ratios (frozen at each row): equals alpha/omega without saturation
    truth["alpha_eff_per_s"] = truth["alpha_per_s"].copy()
    truth["omega_eff_rad_s"] = truth["omega_rad_s"].copy()
    if any(h.saturation_um_pp for h in hot):
        cache: dict = {}
        for r in range(len(ti)):
            seg = segments[seg_t[r]]
            W = seg["speed_rpm"] * RPM
            act = [(j, h) for j, h in enumerate(hot) if seg["heat"][h.name]["active"]]
            if not act or seg["speed_rpm"] < sc.min_speed_rpm or all(fsat[r, j] == 1.0 for j, _ in act):
                continue
            key = (round(seg["speed_rpm"], 9), tuple((h.name, round(float(fsat[r, j]), 3)) for j, h in act))
            if key not in cache:
                inputs = [HeatInput(h.name, h.mechanism, seg["heat"][h.name]["q_per_s"],
                                    seg["heat"][h.name]["p"] * round(float(fsat[r, j]), 3)) for j, h in act]
                try:
                    tm = thermal_modes(system, W, inputs)
                    i = int(np.argmax(tm.alpha_per_s))
                    cache[key] = (float(tm.alpha_per_s[i]), float(tm.omega_rad_s[i]))
                except SpiralwatchError:
                    cache[key] = (math.nan, math.nan)
            truth["alpha_eff_per_s"][r], truth["omega_eff_rad_s"][r] = cache[key]
    truth_df = pd.DataFrame(truth)

    # ---- samples: scans, noise, dropouts, outages, storage by exception
    si = np.searchsorted(all_t, scan)
    rows = []
    stored = 0
    for j, ps in enumerate(specs):
        z = Z[si, j]
        ok = np.isfinite(z)
        amp = ps.gain * 2 * np.abs(np.where(ok, z, 0)) + ps.bias_um_pp
        lag = np.rad2deg(-np.angle(np.where(ok, z, 0))) + ps.bias_deg
        if ps.noise_um_pp > 0:
            amp = amp + ps.noise_um_pp * rng_noise.standard_normal(n_scan)
        if ps.noise_deg > 0:
            lag = lag + ps.noise_deg * rng_noise.standard_normal(n_scan)
        neg = amp < 0  # a negative noisy amplitude is a small vector pointing the other way
        amp = np.abs(amp)
        lag = np.mod(lag + 180.0 * neg, 360.0)
        keep = ok.copy()
        if ps.dropout_fraction > 0:
            keep &= rng_drop.random(n_scan) >= ps.dropout_fraction
        for o in sc.outages:
            if not o.probes or ps.name in o.probes:
                keep &= ~((scan >= o.t0) & (scan < o.t1))
        qual = np.full(n_scan, "good", dtype=object)
        if ps.bad_fraction > 0:
            qual[rng_bad.random(n_scan) < ps.bad_fraction] = "bad"
        idx = np.flatnonzero(keep)
        if sc.storage is not None:
            idx = _by_exception(scan[idx], amp[idx], lag[idx], qual[idx], sc.storage, idx)
        stored += len(idx)
        spd = speed_lin[si[idx]]
        if sc.speed_noise_rpm > 0:
            spd = spd + sc.speed_noise_rpm * rng_speed.standard_normal(len(idx))
        rows.append(pd.DataFrame({"t_s": sc.start + scan[idx], "probe": ps.name, "amplitude_um_pp": amp[idx],
                                  "phase_lag_deg": lag[idx], "speed_rpm": spd, "quality": qual[idx]}))
    samples = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=list(SAMPLE_COLUMNS))
    samples = samples.sort_values(["t_s", "probe"], kind="stable").reset_index(drop=True)[list(SAMPLE_COLUMNS)]
    samples["quality"] = samples["quality"].astype(str)

    # ---- metadata
    rotor_probes = {}
    try:
        rotor_probes = {p.name: p for p in model.load_rotor(system.source).probes} if system.source else {}
    except (SpiralwatchError, OSError, ValueError):
        rotor_probes = {}
    pis = []
    for nm in names:
        sp_ = system.probe(nm)
        rp = rotor_probes.get(nm)
        kind = "pedestal" if (rp is not None and rp.target == "pedestal") else sp_.kind
        pis.append(ProbeInfo(nm, float(sp_.z) if np.isfinite(sp_.z) else None, float(sp_.angle_deg), kind,
                             rp.bearing if rp is not None else None))
    extra = {
        "simulator": SCHEMA,
        "scenario": sc.name,
        "scenario_source": Path(sc.source).name,
        "seed": sc.seed,
        "duration_s": sc.duration_s,
        "sample_interval_s": sc.interval_s,
        "jitter_s": sc.jitter_s,
        "storage": None if sc.storage is None else vars(sc.storage).copy(),
        "hotspots": [{"name": h.name, "mechanism": h.mechanism, "q_per_s": h.q, "p": h.p, "h": h.h,
                      "h_speed_rpm": h.h_speed_rpm, "active_at_start": h.active, "q_period_s": h.q_period_s,
                      "q_machine": h.q_machine,
                      "saturation_um_pp": h.saturation_um_pp, "saturation": h.saturation} for h in hot],
        "unbalance": [{"where": w_, "me_kg_m": me, "angle_deg": ang} for w_, me, ang in unb],
        "load_unit": sc.load_unit,
        "noise": {ps.name: {"amplitude_um_pp": ps.noise_um_pp, "phase_deg": ps.noise_deg} for ps in specs},
    }
    meta = Metadata(machine=system.name, probes=tuple(pis), start_time=sc.start,
                    source=f"spiralwatch simulate {Path(sc.source).name}",
                    description=sc.description or sc.name, extra=extra)
    rec = Recording(samples=samples, events=tuple(events_out), metadata=meta, truth=truth_df)
    summary = _summary(sc, system, specs, segments, n_scan, stored, samples, events_out, warnings)
    return Simulation(recording=rec, segments=tuple(segments), summary=summary, warnings=tuple(warnings))


def _eigen(system, W, hot, act, qval, A) -> dict:
    """Model (exact reduced) and simulator (averaged, linearised) thermal eigenvalue of a piece."""
    out = {"alpha_per_s": math.nan, "omega_rad_s": math.nan, "period_s": math.nan, "direction": "none",
           "sim_alpha_per_s": math.nan, "sim_omega_rad_s": math.nan, "eig_note": ""}
    if not hot:
        return out
    ev = np.linalg.eigvals(A)
    lead = ev[np.argmax(ev.real)]
    out["sim_alpha_per_s"], out["sim_omega_rad_s"] = float(lead.real), float(lead.imag)
    if W <= 0:
        out["eig_note"] = "standstill or below min_speed_rpm"
        out["alpha_per_s"], out["omega_rad_s"] = -float(min(qval.values())), 0.0
        return out
    if act:
        inputs = [HeatInput(nm, mech, q, p) for nm, mech, q, p in act]
    else:  # no heat input: every bow decays, not turning (lambda = -q + iW exactly)
        inputs = [HeatInput(h.name, h.mechanism, qval[h.name], 0.0) for h in hot]
    try:
        tm = thermal_modes(system, W, inputs)
    except SpiralwatchError as err:
        try:
            tm = thermal_modes(system, W, inputs, method="dense")
            out["eig_note"] = f"dense solver ({err})"
        except SpiralwatchError as err2:
            out["eig_note"] = f"failed: {err2}"
            return out
    i = int(np.argmax(tm.alpha_per_s))
    om = 0.0 if not act else float(tm.omega_rad_s[i])  # p = 0: -q + iW exactly, no turning
    out.update(alpha_per_s=float(tm.alpha_per_s[i]), omega_rad_s=om,
               period_s=(2 * math.pi / abs(om)) if om else math.inf,
               direction=("none" if om == 0 else "forward" if om > 0 else "backward"))
    return out


def _by_exception(t, amp, lag, qual, st: Storage, idx):
    """Indices (into ``idx``) a historian stores: changed by more than a deadband, or heartbeat."""
    keep = []
    last_t = -math.inf
    last_a = last_p = None
    last_q = None
    for i in range(len(t)):
        store = last_a is None or (t[i] - last_t) >= st.heartbeat_s - 1e-9 or qual[i] != last_q
        if not store:
            dp = abs((lag[i] - last_p + 180.0) % 360.0 - 180.0)
            store = abs(amp[i] - last_a) > st.deadband_um_pp or dp > st.deadband_deg
        if store:
            keep.append(i)
            last_t, last_a, last_p, last_q = t[i], amp[i], lag[i], qual[i]
    return idx[np.array(keep, int)] if keep else idx[:0]


def _summary(sc, system, specs, segments, n_scan, stored, samples, events, warnings) -> dict:
    segs = []
    for s in segments:  # merge staircase pieces of a ramp into one entry
        if segs and s["ramp"] and segs[-1]["ramp"] and abs(segs[-1]["t1_s"] - s["t0_s"]) < 1e-9 \
                and segs[-1]["active"] == s["active"]:
            segs[-1]["t1_s"] = s["t1_s"]
            segs[-1]["speed_rpm_end"] = s["speed_rpm"]
            for k in ("alpha_per_s", "omega_rad_s", "period_s", "sim_alpha_per_s", "sim_omega_rad_s"):
                segs[-1][k] = None  # varies along a ramp (the truth table has it per step)
            segs[-1]["direction"] = None
            continue
        segs.append({k: s[k] for k in ("t0_s", "t1_s", "speed_rpm", "ramp", "active", "load", "alpha_per_s",
                                       "omega_rad_s", "period_s", "direction", "sim_alpha_per_s", "sim_omega_rad_s")})
    return {
        "scenario": sc.name,
        "source": sc.source,
        "machine": system.name,
        "start": sc.start_iso,
        "start_time_s": sc.start,
        "duration_s": sc.duration_s,
        "seed": sc.seed,
        "probes": [p.name for p in specs],
        "hotspots": [h.name for h in sc.hotspots],
        "heat_inputs": [{"name": h.name, "mechanism": h.mechanism, "q_per_s": h.q, "p": h.p, "h": h.h,
                         "h_speed_rpm": h.h_speed_rpm} for h in sc.hotspots],
        "scans": int(n_scan),
        "samples": int(len(samples)),
        "stored_fraction": float(stored / max(1, n_scan * len(specs))),
        "events": [{"t_s": e.t, "kind": e.kind, "value": e.value, "text": e.text} for e in events],
        "segments": segs,
        "warnings": list(warnings),
    }


# =========================================================================== checking helper


@dataclass(frozen=True)
class SpiralFit:
    """z(t) = c + b exp((alpha + i omega)(t - t0)) fitted to 1x phasors (um)."""

    c: complex
    b: complex
    alpha_per_s: float
    omega_rad_s: float
    t0: float
    rms_um: float

    @property
    def period_s(self) -> float:
        return 2 * math.pi / abs(self.omega_rad_s) if self.omega_rad_s else math.inf

    @property
    def direction(self) -> str:
        return "forward" if self.omega_rad_s > 0 else "backward" if self.omega_rad_s < 0 else "none"


def fit_spiral(t, z, *, omega0: float | None = None, alpha0: float = 0.0) -> SpiralFit:
    """Least-squares fit of z(t) = c + b exp((alpha + i omega)(t - t0)) (scipy least_squares).

    A check of the simulator (and of shipped recordings), not the monitor's tracker. c and
    b enter linearly and are eliminated (variable projection); (alpha, omega) start from
    ``omega0`` or from a scan over spiral periods of 5 min to 12 h in both directions.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t, float)
    z = np.asarray(z, complex)
    ok = np.isfinite(z)
    t, z = t[ok], z[ok]
    if len(t) < 6:
        raise ValueError("fit_spiral needs at least 6 finite phasors")
    t0 = float(t[0])
    tt = t - t0
    span = max(tt[-1], 1.0)

    def lin(al, om):
        e = np.exp(np.clip((al + 1j * om) * tt, -700, 700))
        X = np.column_stack([np.ones_like(e), e])
        cb, *_ = np.linalg.lstsq(X, z, rcond=None)
        return cb, z - X @ cb

    def res(x):
        _, r = lin(x[0] / span, x[1] / span)
        return np.concatenate([r.real, r.imag])

    if omega0 is None:
        best = None
        for per in np.geomspace(300.0, 12 * 3600.0, 60):
            for sgn in (1, -1):
                for al in (-2.0, 0.0, 2.0):
                    r = res([al, sgn * 2 * np.pi / per * span])
                    c = float(r @ r)
                    if best is None or c < best[0]:
                        best = (c, al, sgn * 2 * np.pi / per * span)
        x0 = [best[1], best[2]]
    else:
        x0 = [alpha0 * span, omega0 * span]
    sol = least_squares(res, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=4000)
    al, om = sol.x[0] / span, sol.x[1] / span
    cb, r = lin(al, om)
    return SpiralFit(complex(cb[0]), complex(cb[1]), float(al), float(om), t0, float(np.sqrt(np.mean(np.abs(r) ** 2))))


def phasors(samples: pd.DataFrame, probe: str):
    """(t_s, complex phasor um) of one probe from a samples table (good samples only)."""
    s = samples[(samples["probe"] == probe) & (samples["quality"] == "good")]
    z = 0.5 * s["amplitude_um_pp"].to_numpy() * np.exp(-1j * np.deg2rad(s["phase_lag_deg"].to_numpy()))
    return s["t_s"].to_numpy(float), z
