"""``spiralwatch diagnose RECORDING [--machine MACHINE] [--whatif MOD.toml]... [--sweep KEY=VALUES]... [--json]``.

From a recording (MCAP or CSV) to "which hot spot, which heat-input mechanism":

1. read the samples (good quality only) and the events;
2. cut the record into steady-speed segments (speed within max(5 rpm, 0.3 %) for at least
   ``--min-segment`` minutes) and those at heat-input events (brushes_in / brushes_out,
   heat_ratio, load, field_current): a piece after brushes_out (or heat_ratio 0) has the
   heat input off;
3. fit z_j(t) = c_j + b_j exp((alpha + i omega) t) to all probes of each piece at once
   (monitor.tracking.batch.fit_spiral; onset profiled where no event marks the start). A spiral
   needs a significant rotating part and a quarter turn; a long piece whose late part no
   longer grows gives a growing (early) and a limit-circle (late) observation; a heat-off
   piece with a significant straight decay measures q;
4. monitor.diagnosis.diagnosis.diagnose on those observations; optionally monitor.diagnosis.whatif.
"""

from __future__ import annotations

import math
from pathlib import Path

import model
from monitor.cli import RPM, CliError, _int_type, _table, add_json_option, command, emit_json, warn



# --------------------------------------------------------------------------- command


def _args(p):
    p.add_argument("recording", metavar="RECORDING", type=Path, help="MCAP (.mcap) or CSV recording")
    p.add_argument("--machine", default=None, metavar="MACHINE",
                   help=f"shipped machine name ({', '.join(model.available_machines())}) or a machine file path; "
                        "default: the machine named in the recording's metadata")
    p.add_argument("--whatif", metavar="MOD.toml", type=Path, action="append", default=[],
                   help="modification file (docs/diagnosis.md): new threshold at rated speed and new chart for the "
                        "identified explanation; repeat for several (a table)")
    p.add_argument("--sweep", metavar="KEY=START:STOP:N", action="append", default=[],
                   help="what-ifs of one modification field over a range, e.g. bearing.DE.kxx_factor+kyy_factor="
                        "0.5:2:7:log, pedestal.END.mass_factor=0.5:2:4, heat.ratio_factor=0.2,0.5; START:STOP:N "
                        "(evenly), START:STOP:N:log (geometric) or V1,V2,...; repeatable (docs/fleet.md)")
    p.add_argument("--min-segment", type=float, default=20.0, metavar="MIN",
                   help="shortest steady-speed piece analysed, minutes (default 20)")
    p.add_argument("--max-period", type=float, default=12.0, metavar="H",
                   help="longest spiral period accepted, hours (default 12; slower motion is drift)")
    p.add_argument("--hotspots", metavar="LIST", help="comma list: restrict the candidate hot spots")
    p.add_argument("--mechanisms", metavar="LIST", help="comma list: restrict the mechanisms")
    p.add_argument("--uncertainty", type=_int_type("--uncertainty", 1, 1000), metavar="N",
                   help="also diagnose on N machines with bearing and pedestal values drawn within "
                        "--uncertainty-sd (log-normal); prints how often the answer holds and the spread of the "
                        "margin, h* and q (monitor/apps/uncertainty.py)")
    p.add_argument("--uncertainty-sd", type=_sd_pair, default=(0.1, 0.1), metavar="B,P",
                   help="log-normal standard deviations of every bearing/seal coefficient and of every pedestal "
                        "value (default 0.1,0.1: about +-10 %%)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="--uncertainty and the what-ifs on this Dask scheduler (tcp://host:8786)")
    p.add_argument("--workers", type=_int_type("--workers", 0, 64), default=0, metavar="N",
                   help="--uncertainty and the what-ifs on a local Dask cluster of N worker processes "
                        "(default 0: serial)")
    add_json_option(p)


def _sd_pair(text: str):
    import argparse

    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 2 or not all(0 <= v <= 2 for v in vals):
        raise argparse.ArgumentTypeError(f"--uncertainty-sd {text!r}: two numbers B,P in [0, 2] (bearing, pedestal)")
    return vals


def _read(path):
    """The recording with its samples as columns (``frame=False``: no pandas, a third of a
    second of imports); an MCAP file without importing the CSV reader (read_any's rule)."""
    if str(path).lower().endswith(".mcap"):
        from monitor.io.mcapfile import read_mcap

        return read_mcap(path, frame=False)
    from monitor.io.csvfile import read_any

    return read_any(path, frame=False)


def _fmt(x, spec=".3g", none="-"):
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


@command(
    "diagnose",
    help="identify the hot spot and the heat-input mechanism of a recorded spiral",
    description="Diagnose a recording: cut it into steady-speed pieces, fit the spiral of each "
    "(growth alpha, spiral rate omega, rotating part per probe), and match them to the thermal "
    "eigenvalues of every hot spot x mechanism the machine declares (direction, growth, q and h "
    "plausibility, cross-speed consistency of p and q, probe pattern). Prints the ranking with "
    "probabilities and evidence, 'not identifiable' with the reason when the data do not "
    "discriminate, and for the winner the margin to the threshold, the speed ranges where "
    "spirals grow and the governing rotor mode; --whatif evaluates a modification.",
    arguments=_args,
)
def cmd_diagnose(args) -> int:
    from monitor.diagnosis.diagnosis import diagnose  # here, not at import: the parser stays light
    from monitor.diagnosis.observe import observations_from_recording

    if not args.recording.exists():
        raise CliError(f"recording {str(args.recording)!r} does not exist")
    mods = []
    if args.whatif or args.sweep:  # every file and sweep checked before the long part
        from monitor.diagnosis.whatif import load_modification, sweep_modifications

        mods = [load_modification(w) for w in args.whatif] + [m for sw in args.sweep for m in sweep_modifications(sw)]
    if args.scheduler and (mods or args.uncertainty):  # unreachable: one error now, not after the diagnosis
        from monitor.apps.cluster import check_scheduler

        check_scheduler(args.scheduler)
    rec = _read(args.recording)
    if args.machine is None:  # as replay and report: the machine the recording names
        args.machine = rec.metadata.machine if rec.metadata is not None and rec.metadata.machine else None
        if args.machine is None:
            raise CliError(f"recording {str(args.recording)!r} names no machine in its metadata: give --machine "
                           "NAME|FILE")
    system = model.load_machine(args.machine)
    warnings = []
    if rec.metadata is not None and rec.metadata.machine and rec.metadata.machine != system.name:
        warnings.append(f"the recording names machine {rec.metadata.machine!r}; diagnosing with {system.name!r}")
    obs, rows, t_ref = observations_from_recording(rec, min_segment_s=60.0 * args.min_segment,
                                                   max_period_s=3600.0 * args.max_period)
    known = {p.name for p in system.probes}
    unknown = sorted({p for r in rows for p in r["probes"] if p not in known})
    if unknown:
        warnings.append(f"probes not in the machine model (no pattern test for them): {', '.join(unknown)}")
    for w in warnings:
        warn(w)
    hot = [s.strip() for s in args.hotspots.split(",")] if args.hotspots else None
    mechs = [s.strip() for s in args.mechanisms.split(",")] if args.mechanisms else None
    if not obs:
        diag = None
        verdict = ("not identifiable from these data: no spiral found (no steady-speed piece with a significant "
                   "rotating part)")
    else:
        diag = diagnose(system, obs, hotspots=hot, mechanisms=mechs)
        verdict = diag.reason
    study = None
    if mods:
        if diag is None or diag.summary is None:
            warnings.append("--whatif/--sweep: no identified explanation to evaluate the modifications for")
            warn(warnings[-1])
        else:
            from monitor.apps.whatifs import run_whatifs
            from monitor.cli.fleet import _Bar

            s = diag.summary
            bar = _Bar("what-ifs")
            try:
                study = run_whatifs(args.machine, system, s.hotspots, s.mechanism, s.q, s.p, mods,
                                    scheduler=args.scheduler, workers=args.workers, progress=bar)
            finally:
                bar.close()
    wi = study.results[0] if study is not None else None  # the first: as /2 had for its one --whatif
    if study is not None and len(mods) == 1 and wi is None:
        raise CliError(f"--whatif: {study.errors[0]}")
    unc = None
    if args.uncertainty and obs:
        from monitor.apps.uncertainty import UncertaintyRanges, run_draws

        from monitor.cli.fleet import _Bar

        b, pd_ = args.uncertainty_sd
        bar = _Bar("uncertainty")
        try:
            unc = run_draws(args.machine, obs, args.uncertainty, hotspots=hot, mechanisms=mechs,
                            ranges=UncertaintyRanges(bearing_sd=b, pedestal_sd=pd_),
                            scheduler=args.scheduler, workers=args.workers, progress=bar)
        finally:
            bar.close()
    elif args.uncertainty:
        warnings.append("--uncertainty: no spiral observation to diagnose")
        warn(warnings[-1])
    if args.json:
        emit_json("spiralwatch.diagnose/2", {
            "recording": str(args.recording),
            "machine": system.name,
            "source": str(system.source),
            "rated_speed_rpm": system.rated_speed / RPM if system.rated_speed else None,
            "pieces": rows,
            "identifiable": bool(diag.identifiable) if diag is not None else False,
            "reason": verdict,
            "diagnosis": diag.to_dict() if diag is not None else None,
            "whatif": wi.to_dict() if wi is not None else None,
            "whatif_study": study.to_dict() if study is not None else None,
            "uncertainty": unc.to_dict() if unc is not None else None,
            "warnings": warnings,
        })
        return 0
    print(_text_report(args, system, rows, diag, verdict, wi if len(mods) == 1 else None, t_ref))
    if study is not None and len(mods) > 1:
        print(_whatif_table(study.to_dict()))
    if unc is not None:
        print(_uncertainty_text(unc))
    return 0


def _uncertainty_text(unc) -> str:
    d = unc.to_dict()
    r = d["ranges"]
    out = ["", f"uncertainty: {d['n']} machines with bearing coefficients x exp({r['bearing_sd']:g} N(0,1)), "
           f"pedestal values x exp({r['pedestal_sd']:g} N(0,1))",
           f"  the nominal answer ({d['nominal']['answer']}) holds in {100 * d['agreement']:.0f} % of them; answers: "
           + ", ".join(f"{k} {v}" for k, v in d["answers"].items())]
    for key, label in (("margin", "margin h*/h at the operating speed"), ("h_star_rated", "threshold h* at rated"),
                       ("q_per_s", "q (1/s)")):
        qd = d[key]
        if qd:
            out.append(f"  {label}: {qd['p50']:.3g} (90 %: {qd['p05']:.3g} - {qd['p95']:.3g}, {qd['n']} draws)")
    return "\n".join(out)


def _whatif_table(d: dict) -> str:
    """The what-if table of a ``spiralwatch.whatif.study/1`` dict."""
    ex = d["explanation"]
    out = ["", f"what-ifs for {'+'.join(ex['hotspots'])} / {ex['mechanism']} (q = {ex['q_per_s']:.3g} 1/s, "
           f"p = {ex['p']:.3g}) at rated {d['rated_speed_rpm']:.0f} rpm; {d['n']} modifications, {d['cluster']}, "
           f"{d['seconds']:.1f} s"]
    tab = []
    for r in [d["as_built"], *d["rows"]]:
        if r["error"]:
            tab.append([r["name"], "-", "-", "-", "-", "-", "-", f"error: {r['error']}"])
            continue
        stable = {True: "yes", False: "NO", None: "-"}[r["stable_at_rated"]]
        tab.append([r["name"], _fmt(r["h_star_rated"]), _fmt(r["h_rated"]), _fmt(r["margin_rated"], ".2f"),
                    _fmt(100 * r["h_star_change"] if r["h_star_change"] is not None else None, "+.1f"), stable,
                    _fmt(r["first_unstable_rpm"], ".0f", "none"), r["direction_rated"] or "-"])
    out.append(_table(["modification", "h* rated", "h rated", "margin", "h* change %", "stable", "grows from rpm",
                       "direction"], tab, "lrrrrlrl"))
    for r in d["results"]:
        for n in (r or {}).get("unavailable", []):
            out.append(f"  {r['name']}: unavailable: {n}")
    return "\n".join(out)


def _text_report(args, system, rows, diag, verdict, wi, t_ref) -> str:
    from monitor.diagnosis.diagnosis import family_label

    out = [f"{args.recording}: diagnosis with machine {system.name}", "", "steady-speed pieces (time since start h:mm)"]
    tab = []
    for r in rows:
        spiral = r["used"] and r["heat"] is not False
        per = (2 * math.pi / abs(r["omega_rad_s"]) / 60) if (spiral and r.get("omega_rad_s")) else None
        heat = {True: "on", False: "off", None: "-"}[r["heat"]]
        tab.append([r["label"], f"{r['speed_rpm']:.0f}", heat, _fmt(r.get("alpha_per_s") if r["used"] else None, "+.2e"),
                    _fmt(per, ".1f"), _fmt(r.get("turns") if spiral else None, ".2f"), r["status"] or "-"])
    out.append(_table(["time", "rpm", "heat", "alpha (1/s)", "period (min)", "turns", "status"], tab, "lrlrrrl")
               if tab else "  none (no steady speed for the minimum piece length)")
    out.append("")
    if diag is None:
        out.append(verdict)
        return "\n".join(out)
    out.append("ranking (probability; q and p of the candidate; tests passed / failed)")
    tab = []
    for r in diag.ranking[:10]:
        tab.append([r.label, f"{r.probability:.3f}", _fmt(r.q), _fmt(r.p), f"{r.passed}/{r.failed}"])
    out.append(_table(["candidate", "P", "q (1/s)", "p", "tests"], tab, "lrrrr"))
    fam = ", ".join(f"{family_label(f, m) if m else f} {p:.3f}" for f, m, p in diag.families[:4])
    out.append(f"  by location family and mechanism (members added): {fam}")
    out.append("")
    out.append(("IDENTIFIED: " if diag.identifiable else "") + verdict)
    top = diag.winner or diag.ranking[0]
    if top.candidate is not None:
        out.append("")
        out.append(f"evidence for {top.label}:")
        for e in top.evidence:
            mark = {True: "pass", False: "FAIL", None: "void"}[e.passed]
            out.append(f"  [{mark}] {e.test}: {e.detail}")
    for n in diag.notes:
        out.append(f"  note: {n}")
    s = diag.summary
    if s is not None:
        out.append("")
        out.append(f"=> {s.sentence}")
        out.append(f"  q = {s.q:.3g} 1/s (thermal time constant {1 / s.q / 60:.0f} min), p = {s.p:.3g}")
        out.append(f"  at {s.operating_speed_rpm:.0f} rpm: h = {s.h_operating:.3g}, threshold h* = "
                   f"{_fmt(s.h_star_operating)}, margin h*/h = {_fmt(s.margin, '.2f')}"
                   + (" (unstable: spirals grow)" if s.margin is not None and s.margin < 1 else ""))
        if s.rated_speed_rpm and abs(s.rated_speed_rpm - s.operating_speed_rpm) > 1:
            out.append(f"  at rated {s.rated_speed_rpm:.0f} rpm: h = {_fmt(s.h_rated)}, h* = {_fmt(s.h_star_rated)}, "
                       f"margin {_fmt(s.margin_rated, '.2f')}")
        for sg in s.segments:
            mg = sg.get("model_growth")
            out.append(f"  {sg['speed_rpm']:.0f} rpm: observed {sg['observed']}"
                       + (f", h = {sg['h']:.3g} vs h* = {_fmt(sg['h_star'])}" if sg.get("h") else "")
                       + (f" (the model: {mg})" if mg else "")
                       + (f", q measured {sg['q_measured']:.3g} 1/s" if sg.get("q_measured") else ""))
        gm = s.governing_mode
        if gm:
            out.append(f"  governing rotor mode at {s.operating_speed_rpm:.0f} rpm: {gm['frequency_hz']:.2f} Hz "
                       f"({gm['frequency_cpm']:.0f} cpm), {gm['orientation']}, damping {100 * gm['damping_ratio']:.1f} %, "
                       f"{gm['whirl']} whirl ({100 * gm['share']:.0f} % of the loop)")
    sat = diag.saturation
    if sat is not None:
        out.append("")
        out.append(f"limit circle ({sat.law_kind} saturation law assumed, h = h0 f(s / s_sat)): {sat.status}")
        if sat.status == "identified":
            k = model.MECHANISMS[sat.mechanism]
            op = s.operating_speed_rpm if s is not None else sat.reference_speed_rpm
            at_op = (f" ({sat.h0 * (op / sat.reference_speed_rpm) ** (k + 1):.3g} at {op:.0f} rpm, h ~ W^{k + 1})"
                     if abs(op - sat.reference_speed_rpm) > 1 else "")
            out.append(f"  h0 = {sat.h0:.3g} (x/{sat.h0_factor:.3g}, 1 sigma) at {sat.reference_speed_rpm:.0f} rpm{at_op}, "
                       f"s_sat = {sat.s_sat_um_pp:.3g} um pp (x/{sat.s_sat_factor:.3g}) at the hot spots, "
                       f"q = {sat.q_per_s:.3g} 1/s")
            for pr, rpm, r_pred, orb in zip(sat.probes, sat.speeds_rpm, sat.predicted_radius_um_pp, sat.orbit_um_pp):
                out.append(f"  {rpm:.0f} rpm: predicted circle radius at {pr} {r_pred:.3g} um pp "
                           f"(hot-spot orbit {orb:.3g} um pp)")
        else:
            out.append(f"  {sat.message}")
    if wi is not None:
        d = wi.to_dict()
        out.append("")
        out.append(f"what-if: {d['name'] or d['source']} ({'; '.join(d['changes']) or 'no change'})")
        for n in d["notes"] + [f"unavailable: {u}" for u in d["unavailable"]]:
            out.append(f"  {n}")
        for key in ("before", "after"):
            b = d[key]
            rng = ", ".join(f"{x['from_rpm']:.0f}-{x['to_rpm']:.0f} rpm" for x in b["unstable_ranges"]) or "none"
            out.append(f"  {key:6s}: at rated {d['rated_speed_rpm']:.0f} rpm h* = {_fmt(b['h_star_rated'])}, "
                       f"h = {_fmt(b['h_rated'])}, margin {_fmt(b['margin_rated'], '.2f')}; spirals grow at {rng}")
    return "\n".join(out)
