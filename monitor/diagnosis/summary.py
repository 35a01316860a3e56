"""Diagnosis winner summary: stability margin, unstable speed ranges, governing rotor mode."""

from __future__ import annotations

import math

import numpy as np

from spiralwatch_errors import ModelError, SolverError
from model.thermal import mechanism_order

from .candidates import RPM, _finite, describe_location
from .likelihood import _fmt_dir
from .results import CandidateResult, WinnerSummary



def unstable_ranges(rpm, h, h_star, direction=None):
    """Speed ranges (from, to, direction) where h > h_star, crossings interpolated in ln h."""
    rpm = np.asarray(rpm, float)
    h = np.asarray(h, float)
    hs = np.asarray(h_star, float)
    marg = np.where(np.isfinite(hs), np.log(np.maximum(h, 1e-300)) - np.log(np.where(np.isfinite(hs), hs, 1.0)),
                    -np.inf)
    out = []
    start = None
    for i in range(len(rpm)):
        uns = marg[i] > 0
        if uns and start is None:
            if i == 0 or not np.isfinite(marg[i - 1]):
                start = rpm[i]
            else:
                a, b = marg[i - 1], marg[i]
                start = rpm[i - 1] + (rpm[i] - rpm[i - 1]) * (-a) / (b - a)
            d0 = None if direction is None else direction[i]
        if not uns and start is not None:
            a, b = marg[i - 1], marg[i]
            end = rpm[i] if not np.isfinite(b) else rpm[i - 1] + (rpm[i] - rpm[i - 1]) * a / (a - b)
            out.append((float(start), float(end), d0))
            start = None
    if start is not None:
        out.append((float(start), float(rpm[-1]), d0))
    return out


def _mac(a, b):
    return float(abs(np.vdot(a, b)) ** 2 / (np.vdot(a, a).real * np.vdot(b, b).real + 1e-300))


def governing_mode(system, speed_rad_s, hotspots, shape, mechanism="displacement", n_modes=12):
    """The rotor mode that governs the hot-spot loop at the speed.

    Modal expansion of the receptance, H(iW) = sum_r phi_r psi_r^T / ((iW - lam_r)
    psi_r^T A'(lam_r) phi_r) (+ conjugate modes and the residual of the others), with left
    vectors psi_r from inverse iteration on A(lam_r)^T. Mode r contributes L_r to the loop
    gain g (forward hot-spot displacement per unit forward bow of the thermal mode
    ``shape``); the governing mode has the largest |L_r| (share |L_r| / sum |L_r|, the
    paper's "largest influence on the hot spot behaviour"). ``destabilising_share`` is
    Re(i^k L_r) / Re(i^k g), the part of the destabilising component of G_k = i^k g it
    carries (THEORY.md section 6; None where G_k has none).
    """
    from model.campbell import modes as _modes

    md = _modes(system, speed_rad_s, n_modes)
    if not len(md.wd_rad_s):
        return None
    k = mechanism_order(mechanism)
    dyn = system.dynamic_stiffness(speed_rad_s)
    names = list(hotspots)
    hs = [system.hotspot(nm) for nm in names]
    x = np.asarray(shape, complex)
    T = np.hstack([h.T for h in hs])
    f = np.asarray(system.K_R @ (T @ x), complex)
    wfw = np.array([0.5 * (x[2 * j] + 1j * x[2 * j + 1]) for j in range(len(hs))])  # forward bow per hot spot
    nw = float(np.vdot(wfw, wfw).real) or 1.0

    def gain(resp_at):  # forward displacement at the hot spots, projected on the bow
        fw = np.array([0.5 * (v[0] + 1j * v[1]) for v in resp_at])
        return complex(np.vdot(wfw, fw) / nw)

    rng = np.random.default_rng(0)
    lam0 = 1j * speed_rad_s
    L = np.zeros(len(md.wd_rad_s), complex)
    for r, (lam, phi) in enumerate(zip(md.eigenvalues, md.shapes)):
        try:
            sh = lam * (1 + 1e-9) + 1e-12 * abs(lam)
            psi = rng.normal(size=system.n) + 0j
            for _ in range(3):
                psi = dyn.solve(sh, psi, trans=1)
                psi /= np.linalg.norm(psi)
        except SolverError:
            continue
        den = psi @ dyn.derivative_apply(lam, phi)
        if abs(den) == 0:
            continue
        amp = (psi @ f) / ((lam0 - lam) * den)
        L[r] = gain([h.S @ (amp * phi) for h in hs])
    xr = dyn.solve(lam0, f)
    Ltot = gain([h.S @ xr for h in hs])
    w = 1j**k
    share = np.abs(L) / (np.abs(L).sum() or 1.0)
    destab = (w * L).real / (w * Ltot).real if (w * Ltot).real > 0 else np.full(len(L), np.nan)
    order = np.argsort(share)[::-1]

    def entry(i):
        hf = float(md.horizontal_fraction[i])
        return {
            "index": int(i),
            "frequency_hz": float(md.wd_rad_s[i] / (2 * math.pi)),
            "frequency_cpm": float(md.wd_rad_s[i] * 60 / (2 * math.pi)),
            "damping_ratio": float(md.damping_ratio[i]),
            "whirl": md.whirl[i],
            "orientation": "horizontal" if hf >= 0.75 else "vertical" if hf <= 0.25 else "mixed",
            "horizontal_fraction": hf,
            "share": float(share[i]),
            "destabilising_share": _finite(destab[i]),
        }

    out = entry(int(order[0]))
    out["runner_up"] = entry(int(order[1])) if len(order) > 1 else None
    return out


def default_chart_speeds(system, obs_speeds_rpm):
    rated = system.rated_speed * 30 / math.pi if system.rated_speed else None
    top = 1.5 * rated if rated else 1.3 * max(obs_speeds_rpm)
    top = max(top, 1.2 * max(obs_speeds_rpm))
    return np.linspace(0.05 * top / 1.5, top, 120)


def chart_for(system, hotspots, mechanism, q, speeds_rpm, h_max=1e4):
    from model.stability import stability_chart

    ch = stability_chart(system, np.asarray(speeds_rpm, float) * RPM, mechanisms=[mechanism], q=q,
                         hotspots=list(hotspots), h_max=h_max)
    hs = ch.governing(mechanism)
    i0 = 0
    dirs = []
    for s in range(len(ch.speeds_rad_s)):
        hrow = ch.h_star[i0, s]
        if np.all(np.isnan(hrow)):
            dirs.append(None)
            continue
        j = int(np.nanargmin(hrow))
        dirs.append(_fmt_dir(ch.omega_rad_s[i0, s, j]))
    return ch, hs, dirs


def summarize_winner(system, winner: CandidateResult, obs, family: str, *, operating_speed_rpm=None,
                     chart_speeds_rpm=None) -> WinnerSummary:
    """Margins, unstable speed ranges and governing mode for the winning candidate."""
    c = winner.candidate
    k = mechanism_order(c.mechanism)
    q, p = winner.q, winner.p

    def h_at(rpm):
        return p * (np.asarray(rpm, float) * RPM) ** (k + 1) / q

    spir = [o for o in obs if o.heat_input] or list(obs)
    rated = system.rated_speed * 30 / math.pi if system.rated_speed else None
    if operating_speed_rpm is None:
        near = [o for o in spir if rated and abs(o.speed_rpm - rated) <= 0.02 * rated]
        operating_speed_rpm = (rated if near else max(spir, key=lambda o: o.t_end - o.t_start).speed_rpm)
    speeds = np.asarray(chart_speeds_rpm if chart_speeds_rpm is not None
                        else default_chart_speeds(system, [o.speed_rpm for o in obs]), float)
    extra = [operating_speed_rpm] + ([rated] if rated else []) + [o.speed_rpm for o in obs]
    allspeeds = np.unique(np.concatenate([speeds, extra]))
    ch, hs, dirs = chart_for(system, c.hotspots, c.mechanism, q, allspeeds)
    hh = h_at(allspeeds)

    def lookup(rpm):
        i = int(np.argmin(np.abs(allspeeds - rpm)))
        v = hs[i]
        return float(v) if np.isfinite(v) else None

    hso = lookup(operating_speed_rpm)
    ho = float(h_at(operating_speed_rpm))
    hsr = lookup(rated) if rated else None
    hr = float(h_at(rated)) if rated else None
    ranges = tuple(unstable_ranges(allspeeds, hh, hs, dirs))
    # governing rotor mode at the operating speed: from the matched hot-spot mode's response
    gm = None
    seg = min(spir, key=lambda o: abs(o.speed_rpm - operating_speed_rpm))
    fit = next((f for f in winner.segments if abs(f.speed_rpm - seg.speed_rpm) < 1e-9), None)
    if fit is not None:
        try:
            gm = governing_mode(system, operating_speed_rpm * RPM, c.hotspots, fit.shape, c.mechanism)
        except (SolverError, ModelError, np.linalg.LinAlgError):
            gm = None
    segs = []
    for o, hseg in zip(obs, winner.h):
        hst = lookup(o.speed_rpm)
        status = o.growth_label.replace("_", " ")
        if not o.heat_input:
            segs.append({"speed_rpm": o.speed_rpm, "observed": "straight return (heat input off)",
                         "direction": None, "period_min": None, "q_measured": -o.alpha_per_s, "h": 0.0,
                         "h_star": hst, "margin": None})
            continue
        segs.append({
            "speed_rpm": o.speed_rpm, "observed": status, "direction": o.direction,
            "period_min": 2 * math.pi / abs(o.omega_rad_s) / 60 if o.omega_rad_s else None,
            "h": _finite(hseg), "h_star": hst,
            "margin": (hst / hseg) if (hst and hseg) else None,
            # what the candidate's own h vs h* says (the observed label may disagree: evidence
            # "growth vs h*")
            "model_growth": None if not hseg else ("growing" if hst and hseg > hst else "decaying"),
        })
    direction = max(spir, key=lambda o: o.t_end - o.t_start).direction
    if ranges:
        parts = []
        for a, b, d in ranges:
            if b >= allspeeds[-1] - 1e-9:
                parts.append(f"unstable above {a:.0f} rpm" + (f" ({d})" if d else ""))
            elif a <= allspeeds[0] + 1e-9:
                parts.append(f"unstable below {b:.0f} rpm" + (f" ({d})" if d else ""))
            else:
                parts.append(f"unstable {a:.0f}-{b:.0f} rpm" + (f" ({d})" if d else ""))
        where = ", ".join(parts)
    else:
        where = f"stable at every speed {allspeeds[0]:.0f}-{allspeeds[-1]:.0f} rpm"
    kind = describe_location(family.split("+"))
    if "+" not in family:
        label = f"{family} (the {kind})" if kind else family
    elif len(c.hotspots) > 1:  # a family verdict: say which member explains the data
        label = f"{family} together" + (f" (the {kind})" if kind else "")
    else:
        label = f"{c.hotspots[0]} alone (" + (f"the {describe_location(c.hotspots)}, " if kind else "") + \
            f"family {family})"
    sentence = f"{label}, heat input proportional to {c.mechanism}, {direction}, {where}"
    return WinnerSummary(
        family=family, hotspots=c.hotspots, mechanism=c.mechanism, direction=direction, q=q, p=p,
        operating_speed_rpm=float(operating_speed_rpm), h_operating=ho, h_star_operating=hso,
        margin=(hso / ho) if hso else None, rated_speed_rpm=rated, h_rated=hr, h_star_rated=hsr,
        margin_rated=(hsr / hr) if (hsr and hr) else None, unstable_ranges=ranges,
        chart_speeds_rpm=tuple(float(x) for x in allspeeds), chart_h_star=tuple(_finite(x) for x in hs),
        chart_h=tuple(float(x) for x in hh), chart_direction=tuple(dirs), governing_mode=gm,
        segments=tuple(segs), sentence=sentence,
    )
