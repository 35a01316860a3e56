"""The report's sections: findings in plain language, machine and data, polar plots and
trends, estimates, detection timeline and alarms, diagnosis, stability chart, Campbell
diagram, what-ifs, method; and the page that holds them (:func:`render_page`)."""

from __future__ import annotations

import html
import math
import time
from pathlib import Path

import numpy as np

from spiralwatch_errors import SpiralwatchError

from monitor.apps.report import figures as rp
from monitor.apps.report.markup import (
    CSS,
    MECH_INPUT,
    MECH_RATIO,
    RPM,
    SCRIPT,
    SECTIONS,
    Raw,
    Report,
    _badge,
    _clock,
    _dur,
    _e,
    _f,
    _fin,
    _g,
    _img,
    _interval_digits,
    _period_interval_min,
    _period_min,
    _period_text,
    _pm,
    _since,
    _strip_tags,
    _table,
    _utc,
    _version,
)

def _probe_table_rows(fits):
    rows = []
    for f in fits:
        o = f["obs"]
        for j, p in enumerate(f["probes"]):
            z0, z1 = f["Z"][0, j], f["Z"][-1, j]
            rows.append([f"{o.label} ({o.speed_rpm:.0f} rpm)", p, _f(2 * abs(z0), ".1f"),
                         _f(np.rad2deg(-np.angle(z0)) % 360, ".0f"), _f(2 * abs(z1), ".1f"),
                         _f(np.rad2deg(-np.angle(z1)) % 360, ".0f")])
    return rows


def _location_phrase(family: str) -> tuple[str, bool]:
    from monitor.diagnosis.diagnosis import describe_location

    names = family.split("+")
    kind = describe_location(names)
    plural = len(names) > 1
    if kind:
        return f"The {kind} ({', '.join(names)})", plural
    return f"Hot spot{'s' if plural else ''} {', '.join(names)}", plural


def _main_obs(obs):
    spir = [o for o in obs if o.heat_input]
    return max(spir, key=lambda o: (o.turns_observed >= 0.25, o.t_end - o.t_start)) if spir else None


def _growth_words(o) -> str:
    g = o.growth_label
    if g == "growing":
        gpt = math.exp(2 * math.pi * o.alpha_per_s / abs(o.omega_rad_s)) if o.omega_rad_s else math.nan
        dbl = math.log(2) / o.alpha_per_s / 3600 if o.alpha_per_s > 0 else math.nan
        return f"growing (×{gpt:.2f} per turn, amplitude of the rotating part doubles every {dbl:.1f} h)"
    if g == "decaying":
        return "decaying"
    if g == "limit_circle":
        return "on a limit circle (no longer growing)"
    if g == "saturating":
        return "still growing but saturating"
    return g.replace("_", " ")


def _findings(ctx):
    """(headline, status, [finding sentences])."""
    f = []
    d = ctx.diag
    s = d.summary if d is not None else None
    confirmed = [a for a in ctx.res.alarms if a.kind == "confirmed"]
    suspected = [a for a in ctx.res.alarms if a.kind == "suspected"]
    spir = [o for o in ctx.obs if o.heat_input and o.turns_observed >= 0.25]
    mo = _main_obs(ctx.obs)
    status = "ok"
    if not spir and not confirmed:
        headline = "No spiral vibration found"
        f.append("The 1x vectors show no significant rotating part in any steady-speed piece: no hot-spot "
                 "(Newkirk) spiral in this recording.")
        if suspected:
            f.append(f"The tracker suspected a rotation {len(suspected)} time(s) (first at {_utc(suspected[0].t)}) "
                     "but never confirmed it.")
        if ctx.diag_error and ctx.system is not None:
            f.append(f"Diagnosis: {ctx.diag_error}.")
        return headline, status, f
    status = "warning"
    if d is not None and d.identifiable and d.winner is not None:
        loc, plural = _location_phrase(d.winner_family)
        verb = "are" if plural else "is"
        f.append(Raw(f"<b>{_e(loc)} {verb} the hot spot</b>: heat input proportional to the "
                     f"{_e(MECH_INPUT.get(d.winner.mechanism, d.winner.mechanism))} there "
                     f"(probability {d.winner_probability:.2f}; {_e(_runner_up(d))})."))
    elif d is not None:
        f.append(Raw(f"<b>Hot spot not identified.</b> {_e(d.reason[:1].upper() + d.reason[1:])}."))
    elif ctx.diag_error:
        f.append(f"Diagnosis not available: {ctx.diag_error}.")
    for o in spir[:3]:
        lo, hi = _period_interval_min(o.omega_rad_s, o.omega_std)
        f.append(f"{o.direction.capitalize()} spiral at {o.speed_rpm:.0f} rpm "
                 f"({_clock(o.t_start)}–{_clock(o.t_end)} UTC): period {_period_text(o)}, {_growth_words(o)}; "
                 f"{o.turns_observed:.1f} turns observed.")
    if mo is not None and mo.growth_label in ("growing", "saturating"):
        status = "alert"
    if s is not None:
        checks = [(s.operating_speed_rpm, s.h_operating, s.h_star_operating, s.margin)]
        if s.rated_speed_rpm is not None and s.h_rated is not None and \
                abs(s.rated_speed_rpm - s.operating_speed_rpm) >= 1:
            checks.append((s.rated_speed_rpm, s.h_rated, s.h_star_rated, s.margin_rated))
        for rpm, h, hs, m in checks:
            rated = s.rated_speed_rpm is not None and abs(rpm - s.rated_speed_rpm) < 1
            tag = " (rated)" if rated else ""
            if hs is None:
                f.append(f"At {rpm:.0f} rpm{tag} no threshold exists for this mechanism: spirals decay.")
            elif m is not None and m < 1:
                status = "alert"
                f.append(Raw(f"<b>Threshold exceeded at {rpm:.0f} rpm{tag} by a factor {h / hs:.2f}</b>: "
                             f"heat ratio h = {MECH_RATIO[s.mechanism]} = {h:.3g} against the threshold "
                             f"h* = {hs:.3g}, so spirals grow there."))
            else:
                f.append(f"At {rpm:.0f} rpm{tag} the heat ratio h = {h:.3g} is below the threshold h* = {hs:.3g} "
                         f"(margin h*/h = {m:.2f}): spirals decay there.")
        if s.unstable_ranges:
            parts = [f"{a:.0f}–{b:.0f} rpm" + (f" ({dd})" if dd else "") for a, b, dd in s.unstable_ranges]
            f.append(f"Speed range(s) where spirals grow with this hot spot: {', '.join(parts)} "
                     f"(chart {s.chart_speeds_rpm[0]:.0f}–{s.chart_speeds_rpm[-1]:.0f} rpm).")
        else:
            f.append(f"No speed between {s.chart_speeds_rpm[0]:.0f} and {s.chart_speeds_rpm[-1]:.0f} rpm is unstable "
                     "with the estimated heat input.")
        f.append(f"Thermal time constant 1/q = {1 / s.q / 60:.1f} min (q = {s.q:.3g} 1/s).")
        gm = s.governing_mode
        if gm:
            f.append(f"The rotor mode governing the hot spot at {s.operating_speed_rpm:.0f} rpm is the "
                     f"{gm['frequency_hz']:.1f} Hz ({gm['frequency_cpm']:.0f} cpm) {gm['orientation']} "
                     f"{gm['whirl']}-whirl mode ({100 * gm['share']:.0f} % of the hot-spot loop).")
        if s.margin_rated is not None and s.margin_rated < 1:
            f.append(f"To be stable at rated speed the heat input must fall by at least "
                     f"{100 * (1 - s.margin_rated):.0f} % (or the threshold rise by a factor "
                     f"{1 / s.margin_rated:.2f}).")
    if confirmed:
        a = confirmed[0]
        onset = mo.t_start if mo is not None else None
        lag = f", {(a.t - onset) / 60:.0f} min after the fitted onset" if onset and a.t > onset else ""
        f.append(f"The tracker confirmed the spiral at {_utc(a.t)}{lag}"
                 + (f" (first suspected at {_clock(suspected[0].t)} UTC)" if suspected else "") + ".")
    elif spir:
        f.append("The online tracker did not confirm a spiral; the batch fit of the steady piece found it.")
    for o in ctx.obs:
        if not o.heat_input:
            f.append(f"After the heat input stopped ({_clock(o.t_start)} UTC) the vectors returned along a straight "
                     f"line: q measured directly = {-o.alpha_per_s:.3g} 1/s "
                     f"(time constant {-1 / o.alpha_per_s / 60:.0f} min).")
            break
    for wi, default in ctx.whatifs:
        dct = wi.to_dict()
        b, a = dct["before"], dct["after"]
        verdict = "stable" if a["stable_at_rated"] else "still unstable"
        f.append(f"What-if “{dct['name'] or 'modification'}”{' (default study)' if default else ''}: at rated "
                 f"{dct['rated_speed_rpm']:.0f} rpm the margin h*/h goes from {_f(b['margin_rated'], '.2f')} to "
                 f"{_f(a['margin_rated'], '.2f')}: {verdict} at rated speed.")
    sat = d.saturation if d is not None else None
    if sat is not None and sat.status == "identified":
        f.append(f"Limit circle: the spiral levelled off; with the model the heat input is h0 = {sat.h0:.3g} "
                 f"(×/÷{sat.h0_factor:.3g}) at {sat.reference_speed_rpm:.0f} rpm at small amplitude, falling as "
                 f"h0 f(s / s_sat) with the hot-spot orbit s, s_sat = {sat.s_sat_um_pp:.3g} µm pp "
                 f"(×/÷{sat.s_sat_factor:.3g}; {sat.law_kind} law assumed); the predicted circle is drawn on the "
                 "polar plots.")
    elif sat is not None:
        f.append(f"Limit circle: {sat.message}.")
    fc = ctx.res.final.forecast if ctx.res.final is not None else None
    if fc is not None and _fin(fc.t_s):
        f.append(f"Forecast: {fc.probe} reaches {fc.limit_um_pp:g} µm pp at about {_utc(fc.t_s)}.")
    if d is not None:
        for n in d.notes:
            f.append(Raw(f'<span class="note">Note: {_e(n)}.</span>'))
    if d is not None and d.identifiable:
        from monitor.diagnosis.diagnosis import describe_location

        kind = describe_location(d.winner_family.split("+"))
        where = f"{kind} ({d.winner_family})" if kind else d.winner_family
        headline = f"Spiral vibration (Newkirk effect) from the {where}"
        if s is not None and s.margin is not None and s.margin < 1:
            headline += f" — threshold exceeded at {s.operating_speed_rpm:.0f} rpm by ×{1 / s.margin:.2f}"
        elif s is not None and s.margin is not None:
            headline += f" — below the threshold at {s.operating_speed_rpm:.0f} rpm (margin ×{s.margin:.2f})"
    else:
        headline = "Spiral vibration (Newkirk effect) detected" + ("" if d is None else " — hot spot not identified")
    return headline, status, f


def _runner_up(d) -> str:
    if len(d.families) < 2:
        return "no runner-up"
    fam, mech, p = d.families[1]
    return f"runner-up {fam}{' / ' + mech if mech else ''} {p:.2g}"


def _tables_text(tables) -> str:
    """'2 speed-dependent and 1 constant bearing/seal tables': a table with one speed, or
    with the same coefficients at every speed, is constant."""
    def constant(t):
        blocks = [b for b in (t.K, t.C, t.M) if b is not None]
        return len(t.speeds) == 1 or all(np.allclose(b, b[0], rtol=1e-12, atol=0.0) for b in blocks)

    n_const = sum(constant(t) for t in tables)
    n_var = len(tables) - n_const
    parts = ([f"{n_var} speed-dependent"] if n_var else []) + ([f"{n_const} constant"] if n_const else [])
    return f"{' and '.join(parts) or 'no'} bearing/seal coefficient table{'s' if len(tables) != 1 else ''}"


def _sec_data(ctx) -> str:
    rec, sys_, meta = ctx.rec, ctx.system, ctx.rec.metadata
    df = rec.samples
    t0, t1 = float(df["t_s"].min()), float(df["t_s"].max())
    good = int((df["quality"] == "good").sum()) if "quality" in df else len(df)
    rej_reader = rec.report.n_rejected if rec.report is not None else 0
    rej_tracker = sum(ctx.res.rejected.values())
    sp = df["speed_rpm"].to_numpy(float)
    rows = [
        ["recording", Raw(f"<code>{_e(ctx.path.name)}</code>")],
        ["description", (meta.description if meta is not None and meta.description else "–")],
        ["source", (meta.source if meta is not None and meta.source else "–")],
        ["time span", f"{_utc(t0)} – {_utc(t1)} ({_dur(t1 - t0)})"],
        ["samples", f"{len(df)} ({good} good; {rej_reader} rejected on reading, {rej_tracker} refused by the tracker)"],
        ["speed", f"{np.nanmin(sp):.0f}–{np.nanmax(sp):.0f} rpm"],
    ]
    if sys_ is not None:
        rows += [
            ["machine", Raw(f"<b>{_e(sys_.name)}</b> <span class='muted'>({_e(Path(str(sys_.source)).name or '-')})"
                            "</span>")],
            ["rated speed", f"{sys_.rated_speed / RPM:.0f} rpm" if sys_.rated_speed else "–"],
            ["hot spots", ", ".join(f"{h.name}" + (f" (z = {h.z:.3g} m)" if _fin(h.z) else "") for h in sys_.hotspots)
             or "none declared"],
            ["model", f"{sys_.n} degrees of freedom, {_tables_text(sys_.tables)}"],
        ]
    else:
        rows.append(["machine", "none (no model sections)"])
    out = ['<div class="cols"><div>', _table(["", ""], rows, "kv", num=()), "</div><div>"]
    # probes
    prow = []
    per_probe = df.groupby("probe")
    info = {p.name: p for p in (meta.probes if meta is not None else ())}
    model_probes = {p.name: p for p in (sys_.probes if sys_ is not None else ())}
    for name in ctx.probes:
        g = per_probe.get_group(name)
        dt = np.median(np.diff(np.sort(g["t_s"].to_numpy(float)))) if len(g) > 1 else math.nan
        pi = info.get(name) or model_probes.get(name)
        z = getattr(pi, "z_m", getattr(pi, "z", None)) if pi is not None else None
        ang = getattr(pi, "angle_deg", None) if pi is not None else None
        prow.append([name, _f(z, ".3f"), _f(ang, ".0f"), str(len(g)), _f(dt, ".0f"),
                     "yes" if name in model_probes else ("–" if sys_ is None else "no")])
    out.append(_table(["probe", "z (m)", "angle (deg)", "samples", "median interval (s)", "in model"], prow,
                      num=(1, 2, 3, 4)))
    out.append("</div></div>")
    ev = [e for e in rec.events]
    if ev:
        erow = [[_utc(e.t), _since(e.t, ctx.t_ref), e.kind, f"{e.value:g}" if _fin(e.value) else "–", e.text or "–"]
                for e in ev]
        out.append("<h3>Machine events</h3>")
        out.append(_table(["time (UTC)", "since start (h:mm)", "event", "value", "text"], erow, num=(1, 3)))
    return "".join(out)


def _limit_caption(ctx) -> str:
    """Caption sentence for the predicted limit circles ('' without any)."""
    if not ctx.limit_circles:
        return ""
    sat = ctx.diag.saturation
    return (f" Purple dashed: the limit circle the diagnosis predicts (h0 = {sat.h0:.3g} x/{sat.h0_factor:.2g} at "
            f"{sat.reference_speed_rpm:.0f} rpm, s_sat = {sat.s_sat_um_pp:.3g} µm pp x/{sat.s_sat_factor:.2g}, "
            f"{sat.law_kind} law assumed; model.limit), centred on the fitted centre of the piece.")


def _sec_vibration(ctx, figs: list) -> str:
    in_piece = np.zeros(ctx.t.size, bool)
    for r in ctx.rows:
        in_piece |= (ctx.t >= r["t_start"]) & (ctx.t <= r["t_end"])
    if not in_piece.any():
        in_piece[:] = True
    from monitor.sinks.polar import probe_angles

    angles = probe_angles(ctx.rec.metadata, ctx.probes)
    if ctx.orientation == "fixed":
        where = "phase lag clockwise from the +x axis (fixed orientation)"
    else:
        where = ("Bently orientation: 0° lag at each probe's angle (" + ", ".join(f"{p} {a:g}°" for p, a in
                 angles.items()) + "), phase lag drawn against the rotation, i.e. clockwise")
    out = [_img(rp.polar_plots(ctx.probes, ctx.t, ctx.Z, in_piece, ctx.fits, ctx.rec.events, ctx.t_ref,
                               angles=angles, orientation=ctx.orientation, circles=ctx.limit_circles),
                "polar plots",
                f"Polar plots of the 1x vectors (radius: amplitude in µm pp; {where}), coloured "
                "by time inside the steady-speed pieces; black: the spiral fitted to each piece. A forward spiral "
                "turns counter-clockwise, a backward one clockwise." + _limit_caption(ctx), figs)]
    out.append(_img(rp.trends(ctx.probes, ctx.t, ctx.Z, ctx.speed, ctx.fits, ctx.rec.events, ctx.res.alarms,
                              ctx.t_ref),
                    "trends",
                    "Amplitude, phase lag and speed against time with the fitted spirals (lines), the machine events "
                    "(dotted) and the tracker alarms (markers on the time axis).", figs))
    out.append(_sec_bode(ctx, figs))
    return "".join(out)


def _speed_changes(ctx) -> bool:
    """True when the recording's speed spans more than max(50 rpm, 2 %): a run-up,
    coast-down or speed survey, for which a Bode plot is worth drawing."""
    sp = ctx.speed[np.isfinite(ctx.speed)] if ctx.speed is not None else np.zeros(0)
    return bool(sp.size) and float(sp.max() - sp.min()) > max(50.0, 0.02 * float(sp.max()))


def _sec_bode(ctx, figs: list) -> str:
    """A Bode plot (1x amplitude and phase lag against speed) per probe when the recording
    has speed changes, with the model's 1x critical speeds marked when a machine is given."""
    if not _speed_changes(ctx):
        return ""
    from monitor.apps.report.runup import bode_figure, critical_speeds_rpm

    crit, note = None, ""
    if ctx.system is not None:
        sp = ctx.speed[np.isfinite(ctx.speed)]
        try:
            crit = critical_speeds_rpm(ctx.system, (float(sp.min()), float(sp.max())))
        except SpiralwatchError as err:
            note = f" Critical speeds not marked: {err}."
    out = []
    for probe in ctx.probes:
        out.append(_img(bode_figure(ctx.rec, probes=[probe], critical_speeds=crit, title=f"Bode plot {probe}"),
                        f"Bode plot {probe}",
                        f"1x amplitude (um pp) and phase lag (deg) of {probe} against speed"
                        + (", the model's 1x critical speeds dashed" if crit else "") + "." + note, figs))
    return "".join(out)


def _sec_estimates(ctx) -> str:
    out = ['<p class="lead">Spiral z<sub>j</sub>(t) = c<sub>j</sub> + b<sub>j</sub> e<sup>(α + iω)(t − t<sub>0</sub>)'
           "</sup> fitted to all probes of each steady-speed piece at once (batch fit). Intervals are 95 % "
           "(±1.96 σ).</p>"]
    rows = []
    for o in ctx.obs:
        if o.heat_input:
            lo, hi = _period_interval_min(o.omega_rad_s, o.omega_std)
            dg = max(1, _interval_digits(lo, hi, 0))
            per = Raw(f"{_period_min(o.omega_rad_s):.{dg}f} <span class='muted'>({lo:.{dg}f}–"
                      f"{hi:.{dg}f})</span>")
            gpt = _f(math.exp(2 * math.pi * o.alpha_per_s / abs(o.omega_rad_s)), ".2f") if o.omega_rad_s else "–"
            dirn = o.direction
        else:
            per, gpt, dirn = "–", "–", "straight return"
        rows.append([o.label, f"{_clock(o.t_start)}–{_clock(o.t_end)}", _f(o.speed_rpm), "on" if o.heat_input else "off",
                     dirn, per, _pm(o.alpha_per_s, o.alpha_std), gpt, _f(o.turns_observed, ".2f"),
                     o.growth_label.replace("_", " ")])
    if rows:
        out.append(_table(["piece (h:mm since start)", "UTC", "speed (rpm)", "heat input", "direction",
                           "period (min), 95 %", "growth rate α (1/s)", "growth per turn (×)", "turns", "growth"],
                          rows, num=(2, 5, 6, 7, 8)))
    else:
        out.append("<p>No spiral fitted: no steady-speed piece has a significant rotating part.</p>")
    other = [r for r in ctx.rows if not r.get("used")]
    if other:
        out.append("<h3>Pieces without a spiral</h3>")
        out.append(_table(["piece", "speed (rpm)", "status"],
                          [[r["label"], _f(r["speed_rpm"]), r.get("status") or "–"] for r in other], num=(1,)))
    if ctx.fits:
        out.append("<h3>Vectors at the start and end of each fitted piece</h3>")
        out.append(_table(["piece", "probe", "start (µm pp)", "start lag (deg)", "end (µm pp)", "end lag (deg)"],
                          _probe_table_rows(ctx.fits), num=(2, 3, 4, 5)))
    f = ctx.res.final
    if f is not None:
        out.append("<h3>Online tracker at the end of the recording</h3>")
        lo, hi = f.period_interval_s
        fc = f.forecast
        kv = [
            ["state", Raw(f"<b>{_e(f.state)}</b>")],
            ["direction", f.direction],
            ["period", Raw(f"{_f(f.period_s / 60, '.1f')} min <span class='muted'>(95 %: {_f(lo / 60, '.1f')}–"
                           f"{_f(hi / 60, '.1f')})</span>") if _fin(f.period_s) else "–"],
            ["growth rate α", Raw(f"{_pm(f.alpha_per_s, f.alpha_std)} 1/s ({_e(f.growth)})")
             if _fin(f.alpha_per_s) else "–"],
            ["growth per turn", _f(f.growth_per_turn, ".3f")],
            ["regime since", _utc(f.t0) if _fin(f.t0) else "–"],
            ["turned", f"{f.turned_rad / (2 * math.pi):.2f} turns" if _fin(f.turned_rad) else "–"],
            ["speed", f"{f.speed_rpm:.0f} rpm"],
            ["forecast", (f"{fc.probe} reaches {fc.limit_um_pp:g} µm pp at {_utc(fc.t_s)} (90 %: "
                          f"{_utc(fc.t_lo_s) if _fin(fc.t_lo_s) else '–'} – {_utc(fc.t_hi_s) if _fin(fc.t_hi_s) else 'beyond horizon'})")
             if fc is not None and _fin(fc.t_s) else "none (no limit reached within the horizon)"],
        ]
        out.append(_table(["", ""], kv, "kv", num=()))
    return "".join(out)


def _collapse_alarms(alarms):
    """Alarm rows; runs of speed-step ("segment") alarms collapse into one row."""
    rows, run = [], []

    def flush():
        if not run:
            return
        if len(run) <= 3:
            rows.extend([a.t, a.kind, a.state, ", ".join(a.probes), a.reason] for a in run)
        else:
            rows.append([run[0].t, "segment ×%d" % len(run), run[-1].state, "",
                         f"{len(run)} speed changes {_clock(run[0].t)}–{_clock(run[-1].t)} UTC (run-up / run-down): "
                         f"tracking restarts at each steady speed; first: {run[0].reason}"])
        run.clear()

    for a in alarms:
        if a.kind == "segment":
            run.append(a)
            continue
        flush()
        rows.append([a.t, a.kind, a.state, ", ".join(a.probes), a.reason])
    flush()
    return rows


def _sec_detection(ctx, figs: list) -> str:
    df = ctx.rec.samples
    t0, t1 = float(df["t_s"].min()), float(df["t_s"].max())
    out = [_img(rp.timeline(ctx.res.states, ctx.res.alarms, ctx.rec.events, ctx.rows, t0, t1, ctx.t_ref),
                "detection timeline",
                "Top: detection state of the online tracker (grey steady, orange rotation suspected, red spiral "
                "confirmed) with its alarms. Bottom: the steady-speed pieces the diagnosis analysed.", figs)]
    rows = _collapse_alarms(ctx.res.alarms)
    if rows:
        cls = {"confirmed": "hl-red", "suspected": "hl-amber"}
        body = []
        for t, kind, state, probes, reason in rows:
            k = str(kind).split(" ")[0]
            body.append([_utc(t, True), _since(t, ctx.t_ref),
                         Raw(f'<span class="{cls.get(k, "")}">{_e(kind)}</span>'), state, probes, reason])
        out.append(_table(["time (UTC)", "since start", "alarm", "state after", "probes", "reason"], body, "alarms",
                          num=(1,)))
    else:
        out.append("<p>No alarms.</p>")
    return "".join(out)


def _sec_diagnosis(ctx) -> str:
    d = ctx.diag
    if ctx.system is None:
        return "<p>No machine model: no diagnosis (give <code>--machine</code>).</p>"
    if d is None:
        return f"<p>Diagnosis not available: {_e(ctx.diag_error or 'no observations')}.</p>"
    out = []
    verdict = "identified" if d.identifiable else "not identifiable"
    out.append(f'<p class="verdict {"ok" if d.identifiable else "warn"}"><b>{_e(verdict.capitalize())}</b>: '
               f"{_e(d.reason)}</p>")
    rows = []
    obs_used = [d.observations[i] for i in d.used]
    for i, r in enumerate(d.ranking[:10]):
        h = [x for x in r.h if x is not None]
        hs = ", ".join(f"{x:.3g}" for x in h[:3]) if h else "–"
        q = Raw(f"{_g(r.q)} <span class='muted'>×/÷{r.q_factor:.2f}</span>") if _fin(r.q) and _fin(r.q_factor) \
            else _g(r.q)
        cand = r.label
        if ctx.lead is not None and r is ctx.lead:
            cand = Raw(f"<b>{_e(r.label)}</b>")
        rows.append([str(i + 1), cand, MECH_INPUT.get(r.mechanism, "–") if r.mechanism else "–",
                     Raw(f'<span class="bar" style="--w:{100 * r.probability:.1f}%"></span> {r.probability:.3f}'),
                     q, hs, f"{r.passed} / {r.failed}"])
    out.append(_table(["#", "candidate (hot spot / mechanism)", "heat input ~", "probability", "q (1/s)",
                       "heat ratio h at the pieces", "tests passed / failed"], rows, num=(0, 3, 4, 5, 6)))
    if len(d.families) > 1:
        fam = "; ".join(f"{f}{' / ' + m if m else ''} {p:.3g}" for f, m, p in d.families[:5])
        out.append(f"<p class='muted'>By location family and mechanism: {_e(fam)}.</p>")
    shown = [r for r in d.ranking if r.candidate is not None and r.evidence][:3]
    for r in shown:
        ev = [[e.test, _badge(e.passed), _g(e.value, 4), e.detail] for e in r.evidence]
        out.append(f"<h3>Evidence: {_e(r.label)} <span class='muted'>(P = {r.probability:.3g})</span></h3>")
        out.append(_table(["test", "result", "value", "detail"], ev, "evidence", num=(2,)))
    if obs_used and ctx.lead is not None:
        out.append(f"<p class='muted'>{len(obs_used)} of {len(d.observations)} fitted pieces used by the "
                   "likelihood.</p>")
    return "".join(out)


def _sec_stability(ctx, figs: list) -> str:
    if ctx.system is None:
        return "<p>No machine model.</p>"
    if ctx.lead is None or ctx.chart is None:
        return f"<p>No stability chart: {_e(ctx.diag_error or 'no candidate with an estimated q and heat ratio')}.</p>"
    from model.thermal import mechanism_order

    c, d = ctx.lead, ctx.diag
    k = mechanism_order(c.mechanism)
    rpm = np.asarray(ctx.chart_speeds, float)
    h = c.p * (rpm * RPM) ** (k + 1) / c.q
    points = []
    colours = {"growing": "#d0021b", "saturating": "#ef6c00", "limit_circle": "#f5a623", "decaying": "#2e7d32",
               "undetermined": "#9e9e9e"}
    for o, hh in zip(ctx.lead_obs, c.h):
        if not o.heat_input or hh is None:
            continue
        points.append((o.speed_rpm, hh, f"{o.speed_rpm:.0f} rpm, {o.growth_label.replace('_', ' ')}",
                       colours.get(o.growth_label, "#9e9e9e")))
    s = d.summary
    from monitor.diagnosis.diagnosis import unstable_ranges

    gov = ctx.chart.governing(c.mechanism)
    ranges = list(s.unstable_ranges) if s is not None else unstable_ranges(rpm, h, gov)
    rated = ctx.system.rated_speed / RPM if ctx.system.rated_speed else None
    ident = d.identifiable
    title = (f"{ctx.system.name}: {'identified' if ident else 'leading candidate (not identified)'} "
             f"{c.candidate.location} / heat input ~ {MECH_INPUT[c.mechanism]}, q = {c.q:.3g} 1/s")
    out = [_img(rp.stability(ctx.chart, c.mechanism, rated, (rpm, h), points, ranges, title), "stability chart",
                f"Threshold heat ratio h* = {MECH_RATIO[c.mechanism]} of hot spot(s) {c.candidate.location} against speed "
                "(blue; shaded above: spirals grow), the heat ratio estimated from the measured spirals extrapolated "
                f"as h ∝ {('Ω', 'Ω²', 'Ω³')[k]} (orange), the analysed pieces (dots) and the unstable speed ranges (red bands).",
                figs)]
    rows = []
    for o, hh in zip(ctx.lead_obs, c.h):
        i = int(np.argmin(np.abs(rpm - o.speed_rpm)))
        hs = gov[i] if np.isfinite(gov[i]) else None
        if not o.heat_input:
            rows.append([f"{o.speed_rpm:.0f}", o.label, "straight return (heat off)", "0", _g(hs), "–", "–"])
            continue
        m = hs / hh if (hs and hh) else None
        rows.append([f"{o.speed_rpm:.0f}", o.label, f"{o.direction}, {o.growth_label.replace('_', ' ')}", _g(hh),
                     _g(hs), _f(m, ".3f"),
                     Raw('<span class="hl-red">unstable</span>') if m is not None and m < 1 else
                     Raw('<span class="hl-green">stable</span>') if m is not None else "–"])
    if rated and (s is not None) and not any(abs(o.speed_rpm - rated) < 1 for o in ctx.lead_obs):
        rows.append([f"{rated:.0f}", "rated speed", "(extrapolated)", _g(s.h_rated), _g(s.h_star_rated),
                     _f(s.margin_rated, ".3f"), "unstable" if s.margin_rated is not None and s.margin_rated < 1
                     else "stable"])
    out.append(_table(["speed (rpm)", "piece", "observed", "heat ratio h", "threshold h*", "margin h*/h", "verdict"],
                      rows, num=(0, 3, 4, 5)))
    kv = [["hot spot(s)", c.candidate.location], ["mechanism", f"heat input ~ {MECH_INPUT[c.mechanism]} (h = "
                                                     f"{MECH_RATIO[c.mechanism]})"],
          ["q", Raw(f"{_g(c.q)} 1/s ×/÷{_f(c.q_factor, '.2f')} (time constant {1 / c.q / 60:.1f} min)")],
          ["p", Raw(f"{_g(c.p)} ×/÷{_f(c.p_factor, '.2f')}")]]
    if ranges:
        kv.append(["unstable ranges", ", ".join(f"{a:.0f}–{b:.0f} rpm" + (f" ({dd})" if dd else "")
                                                for a, b, dd in ranges)])
    else:
        kv.append(["unstable ranges", f"none in {rpm[0]:.0f}–{rpm[-1]:.0f} rpm"])
    if s is not None and s.governing_mode:
        gm = s.governing_mode
        kv.append(["governing rotor mode", f"{gm['frequency_hz']:.2f} Hz ({gm['frequency_cpm']:.0f} cpm), "
                                           f"{gm['orientation']}, {gm['whirl']} whirl, damping "
                                           f"{100 * gm['damping_ratio']:.1f} %, {100 * gm['share']:.0f} % of the loop "
                                           f"at {s.operating_speed_rpm:.0f} rpm"])
    out.append(_table(["", ""], kv, "kv", num=()))
    return "".join(out)


def _sec_campbell(ctx, figs: list) -> str:
    if ctx.system is None:
        return "<p>No machine model.</p>"
    if ctx.campbell is None:
        return f"<p>Campbell diagram not available{': ' + _e(ctx.campbell_error) if ctx.campbell_error else ''}.</p>"
    rated = ctx.system.rated_speed / RPM if ctx.system.rated_speed else None
    out = [_img(rp.campbell(ctx.campbell, rated, f"{ctx.system.name}: Campbell diagram (h / v: horizontal / "
                                                 "vertical mode)"), "Campbell diagram",
                "Damped natural frequencies and damping ratios of the rotor-bearing model against speed; circles: "
                "critical speeds (1x crossings).", figs, max_width=900)]
    cb = ctx.campbell
    rows = []
    for c in cb.critical_speeds:  # the columns of `spiralwatch model campbell`
        s = int(np.argmin(np.abs(cb.speeds_rad_s - c["speed_rad_s"])))
        hf = float(cb.horizontal_fraction[s, c["mode"]])
        hv = "–" if not math.isfinite(hf) else "h" if hf >= 0.75 else "v" if hf <= 0.25 else "h+v"
        rows.append([f"{c['speed_rpm']:.0f}", str(c["mode"]), c["whirl"], f"{float(cb.forward_fraction[s, c['mode']]):.2f}",
                     hv, f"{100 * c['damping_ratio']:.1f}"])
    if rows:
        out.append(_table(["critical speed (rpm)", "mode", "whirl", "forward share", "h/v", "damping (%)"], rows,
                          num=(0, 1, 3, 5)))
    return "".join(out)


def _sec_whatif(ctx, figs: list) -> str:
    if ctx.system is None:
        return "<p>No machine model.</p>"
    if not ctx.whatifs:
        why = "; ".join(ctx.whatif_errors) or ("no hot spot with an estimated heat ratio" if ctx.lead is None else
                                               "the machine has no rated speed")
        return f"<p>No what-if evaluated: {_e(why)}.</p>"
    out = []
    if all(default for _, default in ctx.whatifs):
        out.append("<p class='muted'>Default study (no modification file given): the heat input halved, e.g. "
                   "lower-friction brushes or a larger seal clearance. Pass <code>--whatif MOD.toml</code> for "
                   "bearing, pedestal, span or heat changes (docs/report.md).</p>")
    rows = []
    studies = []
    base = None
    for wi, _default in ctx.whatifs:
        dct = wi.to_dict()
        b, a = dct["before"], dct["after"]
        base = base or b["chart"]
        studies.append((dct["name"] or "modification", a["chart"]))
        rng = ", ".join(f"{x['from_rpm']:.0f}–{x['to_rpm']:.0f}" for x in a["unstable_ranges"]) or "none"
        rows.append([dct["name"] or "modification", "; ".join(dct["changes"]) or "–",
                     Raw(f"{_g(b['h_star_rated'])} → <b>{_g(a['h_star_rated'])}</b>"),
                     Raw(f"{_g(b['h_rated'])} → <b>{_g(a['h_rated'])}</b>"),
                     Raw(f"{_f(b['margin_rated'], '.2f')} → <b>{_f(a['margin_rated'], '.2f')}</b>"),
                     Raw('<span class="hl-green">stable</span>') if a["stable_at_rated"] else
                     Raw('<span class="hl-red">unstable</span>'), rng])
        for n in dct["notes"] + [f"not applied: {u}" for u in dct["unavailable"]]:
            rows.append(["", Raw(f"<span class='muted'>{_e(n)}</span>"), "", "", "", "", ""])
    rated = ctx.whatifs[0][0].rated_speed_rpm
    out.append(_table(["modification", "changes", f"h* at {rated:.0f} rpm", f"h at {rated:.0f} rpm",
                       "margin h*/h", f"at {rated:.0f} rpm", "unstable after (rpm)"], rows, num=(2, 3, 4)))
    for e in ctx.whatif_errors:
        out.append(f"<p class='hl-red'>What-if failed: {_e(e)}</p>")
    base = dict(base)
    out.append(_img(rp.whatif_chart(base, studies, rated, f"What-ifs for {ctx.lead.candidate.location} / "
                                                          f"{MECH_INPUT[ctx.lead.mechanism]}"),
                    "what-if chart", "Threshold h* (solid) and heat ratio h (dashed) as built (black) and after each "
                                     "modification (colours).", figs))
    return "".join(out)


def _sec_method(ctx) -> str:
    return ("<ul class='method'>"
            "<li>A 1x vector is the phasor z = (A/2)·e<sup>−iφ</sup> of amplitude A (µm pp) and phase lag φ. The "
            "polar plots draw A·e<sup>−iφ</sup> with y up, so the phase lag grows clockwise; a <b>forward</b> "
            "spiral (phase lag decreasing) turns counter-clockwise, a <b>backward</b> one clockwise.</li>"
            "<li>Each steady-speed piece (speed within max(5 rpm, 0.3 %) for at least 20 min, cut at heat-input "
            "events) is fitted with one spiral z<sub>j</sub>(t) = c<sub>j</sub> + b<sub>j</sub>e<sup>(α+iω)t</sup> "
            "shared by all probes; the online tracker sees the samples one by one as a live monitor would.</li>"
            "<li>The diagnosis matches the measured thermal eigenvalue α + i(Ω + ω) of every piece to each declared "
            "hot spot × heat-input mechanism (heat input proportional to the shaft displacement, velocity or "
            "acceleration at the hot spot) on the rotor model: direction, growth, plausible q and h, cross-speed "
            "consistency and the probe pattern (docs/diagnosis.md).</li>"
            "<li>Heat ratio h = pΩ<sup>k+1</sup>/q (k = 0, 1, 2 for the three mechanisms); spirals grow where h "
            "exceeds the threshold h* of the stability chart; margin = h*/h (&lt; 1: unstable).</li>"
            "<li>Times are UTC; “since start” counts from the recording's start time.</li>"
            f"<li>Generated by spiralwatch {_e(_version())} in {{SECONDS}} s.</li></ul>")


def _tiles(ctx) -> str:
    mo = _main_obs(ctx.obs)
    d = ctx.diag
    s = d.summary if d is not None else None
    tiles = []
    if mo is not None:
        tiles.append(("spiral", mo.direction, f"at {mo.speed_rpm:.0f} rpm"))
        per_txt = _period_text(mo)
        tiles.append(("period", per_txt.split(" (")[0], per_txt.split("(", 1)[1].rstrip(")")))
        gpt = math.exp(2 * math.pi * mo.alpha_per_s / abs(mo.omega_rad_s)) if mo.omega_rad_s else math.nan
        tiles.append(("growth", mo.growth_label.replace("_", " "), f"×{gpt:.2f} per turn" if _fin(gpt) else ""))
    else:
        tiles.append(("spiral", "none", "no rotating part"))
    if d is not None and d.identifiable and d.winner is not None:
        from monitor.diagnosis.diagnosis import describe_location

        kind = describe_location(d.winner_family.split("+"))
        tiles.append(("hot spot", d.winner_family, f"{kind + ', ' if kind else ''}heat ~ {d.winner.mechanism}, "
                                                   f"P = {d.winner_probability:.2f}"))
    elif d is not None:
        tiles.append(("hot spot", "not identified", "see diagnosis"))
    if s is not None and s.margin is not None:
        tiles.append(("margin h*/h", f"{s.margin:.2f}", f"at {s.operating_speed_rpm:.0f} rpm ("
                      + ("unstable" if s.margin < 1 else "stable") + ")"))
    return '<div class="tiles">' + "".join(
        f'<div class="tile"><div class="k">{_e(k)}</div><div class="v">{_e(v)}</div><div class="s">{_e(sub)}</div>'
        "</div>" for k, v, sub in tiles[:5]) + "</div>"


def render_page(ctx) -> Report:
    figs: list = []
    headline, status, findings = _findings(ctx)
    body = {}
    body["data"] = _sec_data(ctx)
    body["vibration"] = _sec_vibration(ctx, figs)
    body["estimates"] = _sec_estimates(ctx)
    body["detection"] = _sec_detection(ctx, figs)
    body["diagnosis"] = _sec_diagnosis(ctx)
    body["stability"] = _sec_stability(ctx, figs)
    body["campbell"] = _sec_campbell(ctx, figs)
    body["whatif"] = _sec_whatif(ctx, figs)
    body["method"] = _sec_method(ctx)
    title = f"Spiral vibration report — {ctx.path.stem}"
    sub = f"{ctx.path.name} · machine {ctx.machine or '–'} · generated {_utc(time.time())}"
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_e(title)}</title><style>{CSS}</style></head>",
             f'<body data-report-status="{status}">',
             f'<header class="top"><div class="inner"><h1>{_e(title)}</h1><div class="sub">{_e(sub)}</div></div>'
             "</header><main>", _tiles(ctx),
             f'<section id="findings" class="findings {status}"><div class="label">Findings</div>'
             f'<h2>{_e(headline)}</h2><ul>'
             + "".join(f"<li>{_e(x)}</li>" for x in findings) + "</ul></section>"]
    if ctx.warnings:
        parts.append('<p class="warnings">' + "<br>".join(f"Warning: {_e(w)}" for w in ctx.warnings) + "</p>")
    parts.append('<nav class="toc">' + "".join(f'<a href="#{i}">{n + 1}. {_e(t)}</a>'
                                                 for n, (i, t) in enumerate(SECTIONS[1:])) + "</nav>")
    for n, (sid, stitle) in enumerate(SECTIONS[1:]):
        parts.append(f'<section id="{sid}"><h2><span class="num">{n + 1}</span>{_e(stitle)}</h2>{body[sid]}</section>')
    parts.append(f"<footer>spiralwatch report · {_e(ctx.path.name)} · {_e(ctx.machine or 'no machine')}</footer>")
    parts.append(f"</main><script>{SCRIPT}</script></body></html>")
    doc = "\n".join(parts)
    d = ctx.diag
    answer = d.to_dict()["answer"] if d is not None and d.identifiable else None
    return Report(html=doc, recording=str(ctx.path), machine=ctx.machine, sections=[s for s, _ in SECTIONS],
                  figures=len(figs), findings=[html.unescape(_strip_tags(x)) for x in findings], status=status,
                  identifiable=bool(d is not None and d.identifiable), answer=answer,
                  whatifs=[wi.to_dict() | {"default": default} for wi, default in ctx.whatifs],
                  warnings=list(ctx.warnings))
