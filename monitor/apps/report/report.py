"""One self-contained HTML report of a recording: what was measured, found and why.

:func:`build_report` replays a recording through the tracker (:func:`monitor.apps.replay.replay`,
no output files), fits the spiral of every steady-speed piece
(:func:`monitor.diagnosis.observe.observations_from_recording`), diagnoses it on the machine model
(:func:`monitor.diagnosis.diagnosis.diagnose`), evaluates modification what-ifs
(:func:`monitor.diagnosis.whatif.what_if`) and renders everything into one HTML file that can be
mailed: CSS inline, figures as base64 PNG ``data:`` URIs, no external resource, no
network access. A small inline script sets ``data-figures-loaded`` / ``data-figures-total``
on ``<body>`` once the page has loaded (used by the headless-browser test).

Sections (ids in :data:`SECTIONS`): findings in plain language, machine and data summary,
polar plots and trends with the fitted spirals, estimate tables with intervals, detection
timeline and alarms, the diagnosis ranking with its evidence, the stability chart of the
identified mechanism with the operating points and the estimated heat ratio, the Campbell
diagram, modification what-ifs, method and conventions.

:func:`print_pdf` prints the HTML to PDF with headless Chromium (``--print-to-pdf``) when a
Chromium binary is found (:func:`find_chromium`).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monitor.apps.report.chromium import chromium_run, find_chromium, print_pdf  # noqa: F401 (the API)
from monitor.apps.report.markup import RPM, SCHEMA, SECTIONS, Report, ReportError  # noqa: F401 (the API)
from monitor.apps.report.sections import render_page
from spiralwatch_errors import SpiralwatchError

DEFAULT_WHATIF = {"name": "heat input halved", "heat": {"ratio_factor": 0.5}}


def _fit_curves(obs, t, Z, probes, n_points=240):
    """Model curve c + b g(tau) of every observation over its time span, g = exp(lambda tau)
    (times exp(eig_drift tau^2 / 2) for a spiral saturating within its piece), lambda fixed at
    the fitted value, c and b re-solved per probe by linear least squares."""
    out = []
    for o in obs:
        lam = complex(o.alpha_per_s, o.omega_rad_s)
        drift = 0.5 * (o.eig_drift or 0.0)

        def g(tau, lam=lam, drift=drift):
            return np.exp(lam * tau + drift * tau**2)

        sel = (t >= o.t_start - 1e-6) & (t <= o.t_end + 1e-6)
        if sel.sum() < 4:
            continue
        tt = np.linspace(o.t_start, o.t_end, n_points)
        cols, names, centres = [], [], {}
        for p in o.probes:
            if p not in probes:
                continue
            j = probes.index(p)
            z = Z[sel, j]
            ok = np.isfinite(z)
            if ok.sum() < 4:
                continue
            tau = t[sel][ok] - o.t_start
            A = np.column_stack([np.ones(ok.sum()), g(tau)])
            (c, b), *_ = np.linalg.lstsq(A, z[ok], rcond=None)
            cols.append(c + b * g(tt - o.t_start))
            names.append(p)
            centres[p] = complex(c)
        if cols:
            out.append({"t": tt, "Z": np.column_stack(cols), "probes": names, "label": o.label,
                        "heat_input": o.heat_input, "obs": o, "centre": centres})
    return out


@dataclass
class _Ctx:
    path: Path
    rec: object
    system: object
    machine: str | None
    res: object
    obs: list
    rows: list
    t_ref: float
    t: np.ndarray
    Z: np.ndarray
    probes: list
    speed: np.ndarray
    diag: object
    diag_error: str
    fits: list
    lead: object = None          # CandidateResult used for the chart (winner, else leading candidate)
    lead_obs: list = field(default_factory=list)
    chart: object = None
    chart_speeds: np.ndarray | None = None
    whatifs: list = field(default_factory=list)
    whatif_errors: list = field(default_factory=list)
    limit_circles: list = field(default_factory=list)  # predicted limit circles (figures.polar_plots)
    campbell: object = None
    campbell_error: str = ""
    warnings: list = field(default_factory=list)
    t_start: float = 0.0
    orientation: str = "bently"  # polar plots: monitor.sinks.polar


def _stage(progress, text):
    if progress is not None:
        progress(text)


def build_report(recording, machine=None, *, modifications=(), default_whatif=True, campbell_points=36,
                 orientation="bently", progress=None, whatif_workers=0, scheduler=None, _compute_only=False) -> Report:
    """Build the HTML report of ``recording`` (MCAP or CSV).

    Parameters
    ----------
    machine : str, optional
        Machine name or file; default: the recording's metadata. Without one the report
        has the data, estimates and detection sections only.
    modifications : sequence of paths or :class:`monitor.diagnosis.whatif.Modification`
        What-if studies; with none and ``default_whatif``, a "heat input halved" study.
    campbell_points : int
        Speeds of the Campbell diagram (0 to 1.5 x rated).
    orientation : {"bently", "fixed"}
        Polar plots (:mod:`monitor.sinks.polar`): Bently (0 deg lag at the probe's angle,
        lag drawn against rotation; default) or fixed (0 deg lag on +x, lag clockwise).
    progress : callable(str), optional
        Called with a stage name.
    whatif_workers, scheduler :
        Where the what-ifs run (:func:`monitor.apps.whatifs.run_whatifs`): 0 and None
        serially, else a LocalCluster of that many workers or the Dask scheduler.
    """
    import model
    from monitor.apps.replay import replay
    from monitor.diagnosis.diagnosis import diagnose
    from monitor.diagnosis.observe import (
        observations_from_recording,
        phasor_table,
    )
    from monitor.diagnosis.whatif import (
        Modification,
        load_modification,
        parse_modification,
    )
    from monitor.io.csvfile import read_any

    from monitor.sinks.polar import check_orientation

    t_start = time.perf_counter()
    check_orientation(orientation)
    path = Path(recording)
    if not path.exists():
        raise ReportError(f"recording {str(path)!r} does not exist")
    mods = []
    for m in modifications or ():
        mods.append(m if isinstance(m, Modification) else load_modification(m))
    user_mods = bool(mods)
    if not mods and default_whatif:
        mods.append(parse_modification(DEFAULT_WHATIF, "default study"))
    rec = read_any(path)
    meta = rec.metadata
    spec = machine or (meta.machine if meta is not None and meta.machine else None)
    warnings = []
    system = None
    if spec:
        _stage(progress, "machine")
        system = model.load_machine(spec)
        if meta is not None and meta.machine and meta.machine != system.name:
            warnings.append(f"the recording names machine {meta.machine!r}; the report uses {system.name!r}")
    else:
        warnings.append("no machine given and none in the recording's metadata: no diagnosis, stability chart, "
                        "Campbell diagram or what-ifs (give --machine)")
    _stage(progress, "replay")
    res = replay(path, machine=spec, out_dir=None, rrd=False, diagnose=False)
    _stage(progress, "spiral fits")
    obs, rows, t_ref = observations_from_recording(rec)
    t, Z, probes, speed = phasor_table(rec.samples)
    diag, diag_error = None, ""
    if system is not None:
        if not obs:
            diag_error = "no spiral found (no steady-speed piece with a significant rotating part)"
        else:
            _stage(progress, "diagnosis")
            try:
                diag = diagnose(system, obs)
            except SpiralwatchError as err:
                diag_error = str(err)
    ctx = _Ctx(path, rec, system, system.name if system is not None else None, res, obs, rows, t_ref, t, Z, probes,
               speed, diag, diag_error, _fit_curves(obs, t, Z, probes), warnings=warnings, orientation=orientation)
    if diag is not None and diag.saturation is not None and diag.saturation.status == "identified":
        ctx.limit_circles = _limit_circles(ctx)
    if system is not None and diag is not None:
        _stage(progress, "stability chart")
        _lead_chart(ctx)
        if ctx.lead is not None and system.rated_speed and mods:
            from monitor.apps.cluster import ClusterError
            from monitor.apps.whatifs import run_whatifs

            _stage(progress, f"what-ifs ({len(mods)})")
            try:  # the path of diagnose --whatif/--sweep (docs/fleet.md); an error stays with its modification
                study = run_whatifs(spec, system, ctx.lead.hotspots, ctx.lead.mechanism, ctx.lead.q, ctx.lead.p,
                                    mods, workers=whatif_workers, scheduler=scheduler, check=False)
                for mod, wi, err in zip(mods, study.results, study.errors):
                    if wi is not None:
                        ctx.whatifs.append((wi, not user_mods))
                    else:
                        ctx.whatif_errors.append(f"{mod.name or mod.source}: {err}")
            except ClusterError:
                raise  # an unreachable scheduler stops the command (one error line), not just the section
            except SpiralwatchError as err:
                ctx.whatif_errors.append(str(err))
    if system is not None and campbell_points:
        _stage(progress, "Campbell diagram")
        top = 1.5 * system.rated_speed if system.rated_speed else 1.3 * max(o.speed_rpm for o in obs) * RPM if obs \
            else 1.2 * float(np.nanmax(speed)) * RPM
        if ctx.chart_speeds is not None:
            top = max(top, float(ctx.chart_speeds[-1]) * RPM)
        try:
            ctx.campbell = model.campbell_diagram(system, np.linspace(0.0, top, int(campbell_points)), n_modes=8)
        except SpiralwatchError as err:
            ctx.campbell_error = str(err)
    ctx.t_start = t_start
    if _compute_only:
        return ctx
    return render(ctx, progress)


def render(ctx, progress=None) -> Report:
    """The Report of a computed context (figures drawn here)."""
    _stage(progress, "figures")
    doc = render_page(ctx)
    doc.seconds = time.perf_counter() - ctx.t_start
    doc.html = doc.html.replace("{SECONDS}", f"{doc.seconds:.0f}")
    return doc


def _limit_circles(ctx: _Ctx) -> list:
    """The limit circle the diagnosis predicts at every probe, centred on the fitted centre.

    For each limit-circle piece: ``model.limit.limit_cycle`` with the diagnosis's h0 (scaled
    to the piece's speed as W^(k+1)), s_sat and q (docs/limit.md); radius at each probe the
    model knows (um pp), centre the centre c of that piece's fit (the circle's centre is the
    unbalance response, which the model does not know). Returns dicts: label, speed_rpm,
    radius {probe: um pp}, centre {probe: phasor, um 0-peak}.
    """
    from model.limit import SaturationLaw, limit_cycle
    from model.thermal import mechanism_order

    sat = ctx.diag.saturation
    k = mechanism_order(sat.mechanism)
    known = {p.name for p in ctx.system.probes}
    out = []
    for f in ctx.fits:
        o = f["obs"]
        if not o.heat_input or o.growth_label != "limit_circle":
            continue
        h0 = sat.h0 * (o.speed_rpm / sat.reference_speed_rpm) ** (k + 1)
        try:
            lc = limit_cycle(ctx.system, o.speed_rpm * RPM, sat.mechanism, h0, SaturationLaw(sat.law_kind,
                             sat.s_sat_um_pp), q=sat.q_per_s, hotspots=list(sat.hotspots))
        except SpiralwatchError as err:
            ctx.warnings.append(f"predicted limit circle at {o.speed_rpm:g} rpm: {err}")
            continue
        if not lc.exists:
            continue
        radius = {p: float(lc.radius(p)) for p in f["probes"] if p in known}
        out.append({"label": o.label, "speed_rpm": o.speed_rpm, "radius": radius,
                    "centre": {p: f["centre"][p] for p in radius}})
    return out


def _lead_chart(ctx: _Ctx):
    """The candidate whose chart is shown and its stability chart (thermal modes)."""
    from monitor.diagnosis.diagnosis import chart_for, default_chart_speeds

    d = ctx.diag
    lead = d.winner if d.identifiable and d.winner is not None else next(
        (r for r in d.ranking if r.candidate is not None and r.q is not None and r.p is not None), None)
    if lead is None:
        return
    ctx.lead = lead
    ctx.lead_obs = [d.observations[i] for i in d.used]
    if d.summary is not None:
        speeds = np.asarray(d.summary.chart_speeds_rpm, float)
    else:
        sp = [o.speed_rpm for o in d.observations]
        extra = sp + ([ctx.system.rated_speed / RPM] if ctx.system.rated_speed else [])
        speeds = np.unique(np.concatenate([default_chart_speeds(ctx.system, sp), extra]))
    try:
        ch, _hs, _dirs = chart_for(ctx.system, lead.hotspots, lead.mechanism, lead.q, speeds)
    except SpiralwatchError as err:
        ctx.warnings.append(f"stability chart failed: {err}")
        return
    ctx.chart = ch
    ctx.chart_speeds = speeds


def write_report(report: Report, path) -> Path:
    """Write the HTML file (UTF-8)."""
    path = Path(path)
    if not path.resolve().parent.is_dir():
        raise ReportError(f"output {str(path)!r}: directory {str(path.parent)!r} does not exist")
    path.write_text(report.html, encoding="utf-8")
    return path


def _stderr_progress():
    if not getattr(sys.stderr, "isatty", lambda: False)():
        return None

    def p(text):
        sys.stderr.write(f"\rreport: {text}...\033[K")
        sys.stderr.flush()

    return p
