"""``spiralwatch plot bode|polar RECORDING [--machine M] -o fig.png``: run-up / coast-down plots of 1x vectors."""

from __future__ import annotations

from pathlib import Path

from monitor.cli import CliError, add_json_option, command, emit_json, group

group("plot", help="plot a recording of 1x vectors (Bode, polar)")


def _args(p):
    p.add_argument("recording", metavar="RECORDING", type=Path, help="1x recording (.mcap or .csv)")
    p.add_argument("-o", "--output", metavar="FIG.png", type=Path, required=True, help="figure file (.png, .svg, .pdf)")
    p.add_argument("--machine", metavar="M", help="machine name or file: mark the model's 1x critical speeds")
    p.add_argument("--probes", metavar="A,B", help="probes to draw (default all)")
    p.add_argument("--speed-rpm", type=float, metavar="RPM", help="speed for a CSV without a speed column")
    add_json_option(p)


def _polar_args(p):
    _args(p)
    p.add_argument("--rotation", choices=("ccw", "cw"), default="ccw",
                   help="direction of rotation seen from the driver (default ccw); lag is drawn against it")


def _run(args, kind: str) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from monitor.apps.report.runup import bode_figure, critical_speeds_rpm, polar_figure

    if args.output.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise CliError(f"-o {str(args.output)!r}: the file name must end in .png, .svg or .pdf")
    suf = args.recording.suffix.lower()
    if suf == ".mcap":
        from monitor.io.mcapfile import read_mcap

        rec = read_mcap(args.recording)
    elif suf in (".csv", ".txt", ".tsv"):
        from monitor.io.csvfile import read_csv

        rec = read_csv(args.recording, speed_rpm=args.speed_rpm)
    else:
        raise CliError(f"{str(args.recording)!r}: expected a .mcap or .csv recording of 1x vectors")
    if rec.samples is None or len(rec.samples) == 0:
        raise CliError(f"{args.recording}: no 1x samples to plot")
    system = None
    if args.machine:
        import model

        system = model.load_machine(args.machine)
    probes = [s.strip() for s in args.probes.split(",") if s.strip()] if args.probes else None
    good = rec.samples[rec.samples["quality"] == "good"]
    crit = []
    if system is not None and len(good):
        crit = critical_speeds_rpm(system, (float(good["speed_rpm"].min()), float(good["speed_rpm"].max())))
    if kind == "bode":
        fig = bode_figure(rec, probes=probes, critical_speeds=crit)
    else:
        fig = polar_figure(rec, probes=probes, critical_speeds=crit, rotation=args.rotation)
    fig.savefig(args.output, dpi=120)
    crit = [c[0] for c in crit]
    if args.json:
        emit_json(f"spiralwatch.plot.{kind}/1", {"recording": str(args.recording), "output": str(args.output),
                                                  "samples": int(len(good)), "probes": sorted(set(good["probe"])),
                                                  "machine": None if system is None else system.name,
                                                  "critical_speeds_rpm": crit})
    else:
        print(f"wrote {args.output} ({kind}, {len(good)} good samples"
              + (f", model critical speeds {', '.join(f'{c:.0f}' for c in crit)} rpm" if crit else "") + ")")
    return 0


@command("bode", group="plot", help="Bode plot: 1x amplitude and phase lag against speed", arguments=_args)
def cmd_plot_bode(args) -> int:
    return _run(args, "bode")


@command("polar", group="plot", help="polar plot per probe (Bently convention)", arguments=_polar_args)
def cmd_plot_polar(args) -> int:
    return _run(args, "polar")
