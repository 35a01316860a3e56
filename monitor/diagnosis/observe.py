"""From a recording (MCAP or CSV) to the diagnosis's inputs.

1. read the samples (good quality only) and the events;
2. cut the record into steady-speed segments (speed within max(5 rpm, 0.3 %) for at least
   ``min_segment_s``) and those at heat-input events (brushes_in / brushes_out,
   heat_ratio, load, field_current): a piece after brushes_out (or heat_ratio 0) has the
   heat input off;
3. fit z_j(t) = c_j + b_j exp((alpha + i omega) t) to all probes of each piece at once
   (monitor.tracking.batch.fit_spiral; onset profiled where no event marks the start). A spiral
   needs a significant rotating part and a quarter turn; a long piece whose late part no
   longer grows gives a growing (early) and a limit-circle (late) observation; a heat-off
   piece with a significant straight decay measures q.

:func:`observations_from_recording` returns the :class:`monitor.diagnosis.diagnosis.SegmentObservation`
list for :func:`monitor.diagnosis.diagnosis.diagnose`; the replay and ``spiralwatch diagnose`` share it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from spiralwatch_errors import SpiralwatchError
from monitor.io.records import DataError, SampleTable

RPM = math.pi / 30.0
HEAT_EVENTS = ("brushes_in", "brushes_out", "heat_ratio")
SPLIT_EVENTS = HEAT_EVENTS + ("load", "field_current")


# --------------------------------------------------------------------------- segmentation


def phasor_table(samples):
    """(t (N,), Z (N, n) complex NaN-filled, probes, speed (N,)) from a samples DataFrame or a
    :class:`~monitor.io.records.SampleTable` (``read_any(..., frame=False)``: no pandas)."""
    if isinstance(samples, SampleTable):
        good = np.array([q == "good" for q in samples.quality], dtype=bool)
        if not good.any():
            raise DataError("the recording has no good-quality samples")
        probe = [p for p, g in zip(samples.probe, good) if g]
        cols = [samples.t_s[good], samples.amplitude_um_pp[good], samples.phase_lag_deg[good], samples.speed_rpm[good]]
    else:
        df = samples[samples["quality"] == "good"]
        if df.empty:
            raise DataError("the recording has no good-quality samples")
        probe = df["probe"].tolist()
        cols = [df[c].to_numpy(float) for c in ("t_s", "amplitude_um_pp", "phase_lag_deg", "speed_rpm")]
    t, amp, lag, speed = (np.asarray(c, float) for c in cols)
    probes = list(dict.fromkeys(probe))
    t_all = np.unique(t)
    idx = {p: i for i, p in enumerate(probes)}
    Z = np.full((t_all.size, len(probes)), np.nan + 0j)
    row = np.searchsorted(t_all, t)
    col = np.array([idx[p] for p in probe], dtype=int)
    z = 0.5 * amp * np.exp(-1j * np.deg2rad(lag))
    Z[row, col] = z
    sp = np.full(t_all.size, np.nan)
    sp_sum = np.bincount(row, weights=speed, minlength=t_all.size)
    cnt = np.bincount(row, minlength=t_all.size)
    ok = cnt > 0
    sp[ok] = sp_sum[ok] / cnt[ok]
    return t_all, Z, probes, sp


def steady_segments(t, speed, *, min_duration_s=1200.0, tol_rpm=5.0, tol_rel=0.003, min_rpm=100.0):
    """[(t_start, t_end, rpm)] of runs at a steady speed of at least ``min_duration_s``."""
    out = []
    start = 0
    ref = speed[0]
    vals = [speed[0]]

    def close(i_end):
        if i_end <= start:
            return
        rpm = float(np.median(vals))
        if rpm >= min_rpm and t[i_end - 1] - t[start] >= min_duration_s:
            out.append((float(t[start]), float(t[i_end - 1]), rpm))

    for i in range(1, len(t)):
        tol = max(tol_rpm, tol_rel * abs(ref))
        if abs(speed[i] - ref) > tol:
            close(i)
            start, ref, vals = i, speed[i], [speed[i]]
        else:
            vals.append(speed[i])
            if len(vals) < 20:
                ref = float(np.median(vals))
    close(len(t))
    return out


def heat_state(events, t):
    """Heat input at time t from the events: True (on), False (off) or None (no heat events)."""
    state = None
    for e in events:
        if e.t > t:
            break
        if e.kind == "brushes_in":
            state = True
        elif e.kind == "brushes_out":
            state = False
        elif e.kind == "heat_ratio":
            state = bool(e.value) if e.value is not None else state
    if state is None and any(e.kind in HEAT_EVENTS for e in events):
        # heat events exist but none before t: the state before the first one is its opposite
        first = next(e for e in events if e.kind in HEAT_EVENTS)
        state = first.kind == "brushes_out" or (first.kind == "heat_ratio" and not first.value)
    return state


def pieces(segments, events, *, min_duration_s=1200.0):
    """Steady segments cut at the heat and load events: dicts t0, t1, rpm, heat, event_start."""
    out = []
    cuts = sorted(e.t for e in events if e.kind in SPLIT_EVENTS)
    for t0, t1, rpm in segments:
        inner = [c for c in cuts if t0 < c < t1]
        bounds = [t0] + inner + [t1]
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b - a < min_duration_s:
                continue
            ev = next((e for e in events if e.kind in SPLIT_EVENTS and abs(e.t - a) < 1e-6), None)
            out.append({"t0": a, "t1": b, "rpm": rpm, "heat": heat_state(events, a + 1e-3),
                        "event_start": ev.kind if ev is not None else None})
    return out


# --------------------------------------------------------------------------- fitting


def _fit(t, Z, onset):
    from monitor.tracking.batch import fit_spiral

    with np.errstate(all="ignore"):
        return fit_spiral(t, Z, onset=onset)


def _profile_end(ts, Zs, whole, n_cand=10):
    """Best split (spiral fit, return fit, t_end) of a piece, or None if one spiral is as good."""
    span = float(ts[-1] - ts[0])
    rss_whole = whole.chi2_red * whole.n_samples
    best = None

    def consider(t_e):
        nonlocal best
        a_sel, b_sel = ts <= t_e, ts >= t_e
        if a_sel.sum() < 20 or b_sel.sum() < 20:
            return
        try:
            a = _fit(ts[a_sel], Zs[a_sel], "auto")
            b = _fit(ts[b_sel], Zs[b_sel], None)
        except (SpiralwatchError, ValueError, np.linalg.LinAlgError):
            return
        rss = a.chi2_red * a.n_samples + b.chi2_red * b.n_samples
        if best is None or rss < best[0]:
            best = (rss, a, b, float(t_e))

    for t_e in np.linspace(ts[0] + 0.3 * span, ts[-1] - max(600.0, 0.1 * span), n_cand):
        consider(t_e)
    if best is None or best[0] > 0.5 * rss_whole:
        return None
    step = (0.7 * span - max(600.0, 0.1 * span)) / max(n_cand - 1, 1)
    for t_e in np.linspace(best[3] - step, best[3] + step, 9):  # refine the end time
        consider(t_e)
    return best[1], best[2], best[3]


def _saturation_within(ts, Zs, fit, *, n_sigma=5.0):
    """Does the growth rate fall inside one spiral fit? (a heat input saturating with amplitude)

    Fits z_j = c_j + b_j exp(lam0 tau + beta tau^2 / 2), tau = t - t0 (the eigenvalue drifting
    linearly, lam(tau) = lam0 + beta tau), by variable projection on (lam0, beta) with the
    noise of ``fit``. Saturation scales lam + q down, so a falling growth rate (Re beta < 0)
    or a slowing spiral (Im beta against omega), by ``n_sigma`` standard deviations and with a
    chi^2 gain above n_sigma^2, means the piece is not one exponential spiral: its
    single-exponential (alpha, omega) is then biased low (the spiral levels off within the window, e.g. the shipped speed survey's
    3500 and 3600 rpm runs, whose heat ratio falls from 1.7 to 1.0 within 35 min).

    Returns None (no significant saturation) or (lam0, lam0_std, beta, beta_std).
    """
    from scipy.optimize import least_squares

    tau = ts - ts[0]
    ok = np.isfinite(Zs)
    sig = np.where(np.asarray(fit.sigma_um) > 0, fit.sigma_um, 1.0)
    ts_scale = max(float(tau[-1]), 1.0)

    # per probe j, z_j = c_j + b_j g(tau) by linear least squares over its finite samples, in
    # the centred form (b_j = sum (g - mean g)* (z - mean z) / sum |g - mean g|^2, the same
    # solution as lstsq of [1, g]), all probes at once; residuals in probe order, real then
    # imaginary parts of each
    w = ok.astype(float)
    nj = np.maximum(w.sum(0), 1.0)
    Zf = np.where(ok, Zs, 0.0)
    z_mean = Zf.sum(0) / nj
    keep = ok.T.ravel()  # (probe, sample) order
    # the real vector: per probe the real parts of its residuals, then their imaginary parts
    counts = ok.sum(0)
    first = np.repeat(np.cumsum(counts) - counts, counts)  # start of each residual's probe
    pos_re = np.arange(int(counts.sum())) + first
    pos_im = pos_re + np.repeat(counts, counts)

    def resid(x):
        lam0, beta = complex(x[0], x[1]) / ts_scale, complex(x[2], x[3]) / ts_scale**2
        with np.errstate(over="ignore", invalid="ignore"):
            g = np.exp(lam0 * tau + 0.5 * beta * tau**2)
            dg = g[:, None] - (w.T @ g / nj)[None, :]
            dg = np.where(ok, dg, 0.0)
            dz = np.where(ok, Zf - z_mean, 0.0)
            den = np.sum(np.abs(dg) ** 2, axis=0)
            b = np.sum(np.conj(dg) * dz, axis=0) / np.where(den > 0, den, np.inf)
            r = ((dz - b * dg) / sig).T.ravel()[keep]
        out = np.empty(2 * r.size)
        out[pos_re], out[pos_im] = r.real, r.imag
        return np.where(np.isfinite(out), out, 1e6)

    x0 = np.array([fit.alpha_per_s * ts_scale, fit.omega_rad_s * ts_scale, 0.0, 0.0])
    try:
        r0 = resid(x0)
        sol = least_squares(resid, x0, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=400)
        dof = max(sol.fun.size - 4 - 4 * Zs.shape[1], 1)
        s2 = max(float(sol.fun @ sol.fun) / dof, 1.0)
        cov = np.linalg.pinv(sol.jac.T @ sol.jac) * s2
    except (ValueError, np.linalg.LinAlgError):
        return None
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    beta, beta_std = sol.x[2] / ts_scale**2, std[2] / ts_scale**2
    gain = float(r0 @ r0 - sol.fun @ sol.fun) / s2  # chi^2 improvement of the two extra parameters
    # saturation scales lam + q (both alpha + q and omega) down: the growth rate falls, or the
    # spiral slows (Im beta against omega) while the growth is too poorly determined to show it
    beta_w, beta_w_std = sol.x[3] / ts_scale**2, std[3] / ts_scale**2
    slows = beta_w * np.sign(fit.omega_rad_s) < -n_sigma * beta_w_std
    if not ((beta < -n_sigma * beta_std or slows) and gain > n_sigma**2):
        return None
    lam0 = complex(sol.x[0], sol.x[1]) / ts_scale
    return lam0, complex(std[0], std[1]) / ts_scale, complex(beta, sol.x[3] / ts_scale**2), beta_std


def _observation(fit, rpm, t0, t1, probes, growth=None, heat=True, label=""):
    from monitor.diagnosis.diagnosis import SegmentObservation

    turns = abs(fit.omega_rad_s) * (t1 - t0) / (2 * math.pi)
    sa = max(float(fit.alpha_std), 1e-12)
    return SegmentObservation(
        speed_rpm=rpm, t_start=t0, t_end=t1, alpha_per_s=float(fit.alpha_per_s), alpha_std=sa,
        omega_rad_s=float(fit.omega_rad_s), omega_std=max(float(fit.omega_std), 1e-12), turns_observed=turns,
        probes=tuple(probes), b=tuple(complex(x) for x in fit.b_um), b_std=tuple(float(x) for x in fit.b_std_um),
        growth=growth, heat_input=heat, label=label)


def _significance(fit):
    b, s = np.asarray(fit.b_um), np.asarray(fit.b_std_um)
    s = np.where(s > 0, s, np.inf)
    return float(np.sum(np.abs(b) ** 2 / s**2))


def _hm(t, t_ref):
    d = t - t_ref
    h, r = divmod(abs(d), 3600.0)
    return f"{'-' if d < 0 else ''}{int(h)}:{int(r // 60):02d}"


def observations_from_recording(rec, *, min_segment_s=1200.0, min_turns=0.25, significance=25.0,
                                max_period_s=12 * 3600.0):
    """(observations, rows): SegmentObservation list and a report row per piece."""
    t, Z, probes, speed = phasor_table(rec.samples)
    t_ref = (rec.metadata.start_time if rec.metadata is not None and rec.metadata.start_time else float(t[0]))
    events = sorted(rec.events or (), key=lambda e: e.t)
    segs = steady_segments(t, speed, min_duration_s=min_segment_s)
    obs, rows = [], []
    for pc in pieces(segs, events, min_duration_s=min_segment_s):
        sel = (t >= pc["t0"]) & (t <= pc["t1"])
        ts, Zs = t[sel], Z[sel]
        keep = np.isfinite(Zs).sum(0) >= 6
        if keep.sum() == 0:
            continue
        Zs, pr = Zs[:, keep], [p for p, k in zip(probes, keep) if k]
        label = f"{_hm(pc['t0'], t_ref)}-{_hm(pc['t1'], t_ref)}"
        row = {"t_start": pc["t0"], "t_end": pc["t1"], "label": label, "speed_rpm": pc["rpm"], "heat": pc["heat"],
               "probes": pr, "status": None, "used": False}
        rows.append(row)
        heat_off = pc["heat"] is False
        onset = None if (pc["event_start"] in HEAT_EVENTS or heat_off) else "auto"
        try:
            fit = _fit(ts, Zs, onset)
        except (SpiralwatchError, ValueError, np.linalg.LinAlgError) as err:
            row["status"] = f"fit failed: {err}"
            continue
        ret = None
        if onset == "auto" and fit.chi2_red > 4.0:
            # no event marks the end either: a spiral followed by a straight return (heat input
            # stopped) or by a steady vector does not fit one spiral; profile the end time
            split = _profile_end(ts, Zs, fit)
            if split is not None:
                fit, ret, t_end = split
                sel_r = ts >= t_end
                row["end_detected"] = t_end
                ts, Zs = ts[ts <= t_end], Zs[ts <= t_end]
                if ret is not None and ret.alpha_per_s < -3 * ret.alpha_std and \
                        abs(ret.omega_rad_s) < max(3 * ret.omega_std, 0.1 * abs(fit.omega_rad_s)) and \
                        _significance(ret) >= significance:
                    tr0 = float(t[sel][sel_r][0]) if np.any(sel_r) else t_end
                    obs.append(_observation(ret, pc["rpm"], tr0, float(pc["t1"]), pr, heat=False,
                                            label=f"{_hm(tr0, t_ref)}-{_hm(pc['t1'], t_ref)}"))
                    rows.append({"t_start": tr0, "t_end": pc["t1"], "label": obs[-1].label, "speed_rpm": pc["rpm"],
                                 "heat": False, "probes": pr, "used": True, "alpha_per_s": ret.alpha_per_s,
                                 "alpha_std": ret.alpha_std, "omega_rad_s": ret.omega_rad_s,
                                 "omega_std": ret.omega_std,
                                 "status": f"straight return (inferred: omega ~ 0), q = {-ret.alpha_per_s:.3g} 1/s"})
                t_on0 = fit.onset_s if fit.onset_s is not None else float(ts[0])
                row["label"] = label = f"{_hm(t_on0, t_ref)}-{_hm(t_end, t_ref)}"
        t_on = fit.onset_s if fit.onset_s is not None else float(ts[0])
        span = float(ts[-1] - t_on)
        turns = abs(fit.omega_rad_s) * span / (2 * math.pi)
        sig = _significance(fit)
        row.update({"alpha_per_s": fit.alpha_per_s, "alpha_std": fit.alpha_std, "omega_rad_s": fit.omega_rad_s,
                    "omega_std": fit.omega_std, "turns": turns, "significance": sig, "onset": fit.onset_s})
        turning = (sig >= significance and abs(fit.omega_rad_s) >= 3 * fit.omega_std and turns >= min_turns
                   and 2 * math.pi / abs(fit.omega_rad_s) <= max_period_s)
        if heat_off and turning and turns >= 0.5:
            # the events say the heat input is off, yet the vector turns: another hot spot is
            # active (the event switched, e.g., the brushes of one that is not the cause)
            heat_off = False
            row["heat"] = None
            row["note"] = "heat input off according to the events, but the vector turns: analysed as a spiral"
        if heat_off:
            if fit.alpha_per_s < -3 * fit.alpha_std and sig >= significance:
                obs.append(_observation(fit, pc["rpm"], t_on, float(ts[-1]), pr, heat=False, label=label))
                row.update(status=f"straight return, q = {-fit.alpha_per_s:.3g} 1/s", used=True)
            else:
                row["status"] = "heat input off, no significant decay"
            continue
        if sig < significance or abs(fit.omega_rad_s) < 3 * fit.omega_std:
            row["status"] = "no significant rotation"
            continue
        if 2 * math.pi / abs(fit.omega_rad_s) > max_period_s:
            row["status"] = (f"no spiral: slow drift (period {2 * math.pi / abs(fit.omega_rad_s) / 3600:.0f} h, "
                             f"beyond the {max_period_s / 3600:g} h of hot-spot spirals)")
            continue
        if turns < min_turns:
            obs.append(_observation(fit, pc["rpm"], t_on, float(ts[-1]), pr, label=label))
            row["status"] = f"rotation suspected ({turns:.2f} turns < {min_turns:g})"
            continue
        # a spiral whose growth falls off (the heat input saturates with the amplitude):
        # the early part is nearly linear, the late part saturated or on a limit circle
        period = 2 * math.pi / abs(fit.omega_rad_s)
        done = False
        if turns >= 0.9 and span >= 2 * min_segment_s:
            w_e = min(max(0.6 * period, min_segment_s), 0.5 * span)
            # a whole turn: the unbalance response deforms a limit circle (the orbit, hence the heat
            # input, varies around it), which a part of a turn would read as growth or decay
            w_l = min(max(1.0 * period, min_segment_s), 0.5 * span)
            e_sel = (ts >= t_on) & (ts <= t_on + w_e)
            l_sel = ts >= ts[-1] - w_l
            try:
                fe = _fit(ts[e_sel], Zs[e_sel], None)
                fl = _fit(ts[l_sel], Zs[l_sel], None)
            except (SpiralwatchError, ValueError, np.linalg.LinAlgError):
                fe = fl = None
            # saturation: the late growth rate is well below the early one, both statistically
            # and by at least 40 % (a single-exponential fit of a window is biased by a few %
            # by the other, faster-decaying thermal modes and by the start transient)
            if fe is not None and fl is not None and fe.alpha_per_s > 3 * fe.alpha_std and \
                    fl.alpha_per_s < fe.alpha_per_s - 3 * math.hypot(fe.alpha_std, fl.alpha_std) and \
                    fl.alpha_per_s < 0.6 * fe.alpha_per_s:
                per_l = 2 * math.pi / max(abs(fl.omega_rad_s), 1e-12)
                lc = abs(fl.alpha_per_s) < 2.5 * fl.alpha_std or abs(fl.alpha_per_s) * per_l < 0.15
                t_e1 = float(ts[e_sel][-1])
                obs.append(_observation(fe, pc["rpm"], t_on, t_e1, pr, growth="growing", label=label + " early"))
                obs.append(_observation(fl, pc["rpm"], float(ts[l_sel][0]), float(ts[-1]), pr,
                                        growth="limit_circle" if lc else "saturating", label=label + " late"))
                row.update(status=f"spiral growing, then {'a limit circle' if lc else 'saturating'} "
                                  f"({turns:.1f} turns)", used=True,
                           split={"early": [t_on, t_e1], "late": [float(ts[l_sel][0]), float(ts[-1])],
                                  "alpha_early": fe.alpha_per_s, "alpha_late": fl.alpha_per_s,
                                  "period_early_min": 2 * math.pi / abs(fe.omega_rad_s) / 60,
                                  "period_late_min": per_l / 60})
                done = True
        sat = None
        if not done and fit.alpha_per_s is not None:
            on = ts >= t_on
            sat = _saturation_within(ts[on], Zs[on], fit) if on.sum() >= 20 else None
        if not done and sat is not None:
            # one window, growth falling within it: the onset eigenvalue lam0 is the nearest to
            # the linear heat input; its error is at least the difference to the plain fit
            # (the drift model is only a first-order description); labelled saturating, so the
            # diagnosis keeps q from it and bounds the linear heat input from below only
            lam0, lam_std, beta, _ = sat
            d = abs(lam0 - complex(fit.alpha_per_s, fit.omega_rad_s))
            o = _observation(fit, pc["rpm"], t_on, float(ts[-1]), pr, growth="saturating", label=label)
            o = replace(o, alpha_per_s=float(lam0.real), omega_rad_s=float(lam0.imag), eig_drift=beta,
                        alpha_std=float(max(lam_std.real, d, o.alpha_std)),
                        omega_std=float(max(lam_std.imag, d, o.omega_std)))
            obs.append(o)
            row.update(status=f"spiral, {o.direction}, saturating within the piece (onset alpha {lam0.real:+.2e} 1/s, "
                              f"omega {lam0.imag:+.2e} rad/s; drift {beta.real:+.1e}, {beta.imag:+.1e} 1/s^2), "
                              f"{turns:.2f} turns",
                       used=True, saturation={"alpha_onset": lam0.real, "omega_onset": lam0.imag,
                                              "alpha_drift": beta.real, "omega_drift": beta.imag})
        elif not done:
            obs.append(_observation(fit, pc["rpm"], t_on, float(ts[-1]), pr, label=label))
            o = obs[-1]
            row.update(status=f"spiral, {o.direction}, {o.growth_label.replace('_', ' ')}, {turns:.2f} turns"
                       + (" (turns although the events say heat off)" if row.get("note") else ""), used=True)
    obs.sort(key=lambda o: o.t_start)
    rows.sort(key=lambda r: r["t_start"])
    return obs, rows, t_ref


