"""``spiralwatch report RECORDING [--machine M] -o OUT.html [--whatif MOD.toml]... [--pdf] [--json]``.

One self-contained HTML file (figures embedded, no external resources) to mail: findings
in plain language, machine and data summary, polar and trend plots with the fitted
spirals, estimate tables, detection timeline and alarms, the diagnosis ranking with its
evidence, the stability chart of the identified mechanism, the Campbell diagram and
modification what-ifs (monitor.apps.report.report; docs/report.md). ``--pdf`` also prints it to
OUT.pdf with headless Chromium.
"""

from __future__ import annotations

from pathlib import Path

from monitor.cli import CliError, _int_type, add_json_option, command, emit_json
from monitor.cli.extract import add_slow_roll_options, slow_roll_from_args, slow_roll_recording


def _args(p):
    p.add_argument("recording", metavar="RECORDING", type=Path, help="MCAP (.mcap) or CSV recording")
    p.add_argument("--machine", metavar="MACHINE", default=None,
                   help="machine (shipped name or file) for the diagnosis, stability chart, Campbell diagram and "
                        "what-ifs; default: the recording's metadata")
    p.add_argument("-o", "--output", metavar="REPORT.html", type=Path, required=True,
                   help="the HTML file to write (self-contained: figures embedded)")
    p.add_argument("--whatif", metavar="MOD.toml", type=Path, action="append", default=[],
                   help="modification file (format in docs/report.md and monitor/diagnosis/whatif.py); repeat for several. "
                        "Default: one study with the heat input halved")
    p.add_argument("--sweep", metavar="KEY=START:STOP:N", action="append", default=[],
                   help="what-ifs of one modification field over a range, as diagnose --sweep (docs/fleet.md); "
                        "repeatable")
    p.add_argument("--no-whatif", action="store_true", help="no what-if study at all")
    p.add_argument("--workers", type=_int_type("--workers", 0, 64), default=0, metavar="N",
                   help="the what-ifs on a local Dask cluster of N worker processes (default 0: serial)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="the what-ifs on this Dask scheduler (tcp://host:8786)")
    p.add_argument("--campbell-points", type=int, default=36, metavar="N",
                   help="speeds of the Campbell diagram, 0 to 1.5 x rated (default 36; 0 skips it)")
    p.add_argument("--polar", choices=("bently", "fixed"), default="bently",
                   help="polar plot orientation: bently = 0 deg lag at each probe's angle, lag drawn against the "
                        "rotation (default, Bently Nevada / System 1); fixed = 0 deg lag on +x, lag clockwise")
    p.add_argument("--pdf", action="store_true",
                   help="also print the report to REPORT.pdf with headless Chromium (error if none is installed)")
    add_slow_roll_options(p)
    add_json_option(p)


@command("report", help="write a self-contained HTML report of a recording (findings, plots, diagnosis)",
         arguments=_args,
         description="Replay a recording through the spiral tracker, fit and diagnose its spirals on the machine "
                     "model, and write one self-contained HTML report (figures embedded, CSS inline, no external "
                     "resources) that can be mailed: findings in plain language, machine and data summary, polar "
                     "and trend plots with the fitted spirals, estimate table with intervals, detection timeline "
                     "and alarms, diagnosis ranking with evidence, stability chart with the operating points and "
                     "estimated heat ratios, Campbell diagram and modification what-ifs. --pdf prints it to PDF "
                     "with headless Chromium.")
def cmd_report(args) -> int:
    from monitor.apps.report.report import SCHEMA, _stderr_progress, build_report, find_chromium, print_pdf, write_report

    if not args.recording.exists():
        raise CliError(f"recording {str(args.recording)!r} does not exist")
    out = args.output
    if out.suffix.lower() not in (".html", ".htm"):
        raise CliError(f"-o {str(out)!r}: the report file name must end in .html")
    if not out.resolve().parent.is_dir():
        raise CliError(f"-o {str(out)!r}: directory {str(out.resolve().parent)!r} does not exist")
    for w in args.whatif:
        if not w.exists():
            raise CliError(f"--whatif {str(w)!r} does not exist")
    if args.campbell_points < 0 or args.campbell_points == 1 or args.campbell_points > 1000:
        raise CliError(f"--campbell-points {args.campbell_points}: use 0 (skip) or 2 to 1000")
    chromium = None
    if args.pdf:
        chromium = find_chromium()
        if chromium is None:
            raise CliError("--pdf needs headless Chromium, which was not found on PATH (Debian/Ubuntu: "
                           "apt-get install chromium; or set SPIRALWATCH_CHROMIUM to the browser binary)")
    if args.whatif or args.sweep:
        from monitor.diagnosis.whatif import load_modification, sweep_modifications

        mods = [load_modification(w) for w in args.whatif]  # errors before the long replay
        mods += [m for sw in args.sweep for m in sweep_modifications(sw)]
    else:
        mods = []
    with slow_roll_recording(args.recording, slow_roll_from_args(args)) as (recording, slow_roll):
        rep = build_report(recording, args.machine, modifications=mods, default_whatif=not args.no_whatif,
                           campbell_points=args.campbell_points, orientation=args.polar,
                           progress=_stderr_progress(), whatif_workers=args.workers, scheduler=args.scheduler)
    write_report(rep, out)
    pdf = print_pdf(out, out.with_suffix(".pdf"), chromium=chromium) if args.pdf else None
    if args.json:
        emit_json(SCHEMA, {"html": str(out), "pdf": str(pdf) if pdf else None, "bytes": out.stat().st_size,
                           **rep.to_dict(), "recording": str(args.recording), "slow_roll": slow_roll})
    else:
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, {rep.figures} figures, {rep.seconds:.0f} s)"
              + (f" and {pdf}" if pdf else ""))
        for line in rep.findings[:3]:
            print(f"  {line}")
    return 0
