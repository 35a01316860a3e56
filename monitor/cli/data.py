"""``spiralwatch convert`` and ``spiralwatch recover``: recordings between CSV and MCAP.

Registered with :func:`monitor.cli.command`; the formats are documented in
docs/data-contract.md.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from monitor.cli import CliError, _float_type, _name_list, add_json_option, command, emit_json, warn
from monitor.io.records import TOPIC_VECTORS, Metadata, ProbeInfo
from monitor.io.atomic import atomic_path

CSV_SUFFIXES = (".csv", ".txt", ".tsv")


def _format(path: Path, what: str) -> str:
    suf = path.suffix.lower()
    if suf == ".mcap":
        return "mcap"
    if suf in CSV_SUFFIXES:
        return "csv"
    raise CliError(f"{what} {str(path)!r}: unknown file type {suf or '(none)'!r}; use .mcap or .csv")


def _check_output(inp: Path, out: Path) -> None:
    if out.exists() and inp.exists() and out.resolve() == inp.resolve():
        raise CliError(f"output {str(out)!r} is the input file; choose another name")
    if out.is_dir():
        raise CliError(f"output {str(out)!r} is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"output {str(out)!r}: directory {str(parent)!r} does not exist")


def _machine_metadata(name: str, md: Metadata | None) -> tuple[Metadata, list[str]]:
    """Metadata named ``name``; probe definitions from the machine when it loads."""
    notes = []
    base = md if md is not None else Metadata(machine="")
    try:
        import model

        system = model.load_machine(name)
    except Exception as err:  # noqa: BLE001 - any failure: the name is just a label
        looks_like_file = any(sep in name for sep in "/\\") or name.lower().endswith((".toml", ".npz"))
        if looks_like_file:
            raise CliError(f"--machine {name!r}: {err}") from None
        notes.append(f"--machine {name!r} is not a shipped machine or machine file: recorded as the machine "
                     "name, without probe definitions")
        return dataclasses.replace(base, machine=name), notes
    probes = tuple(ProbeInfo(p.name, z_m=float(p.z), angle_deg=float(p.angle_deg), kind=str(p.kind))
                   for p in system.probes)
    return dataclasses.replace(base, machine=system.name, probes=probes or base.probes), notes


def _convert_args(p):
    p.add_argument("input", metavar="IN", type=Path, help="input recording: .csv (long or wide layout) or .mcap")
    p.add_argument("output", metavar="OUT", type=Path, help="output recording: .mcap or .csv (by extension)")
    p.add_argument("--layout", choices=("long", "wide"), default="long",
                   help="layout of a CSV output (default long: one row per sample)")
    p.add_argument("--input-layout", choices=("auto", "long", "wide"), default="auto",
                   help="layout of a CSV input (default auto: detected from the header)")
    p.add_argument("--machine", metavar="NAME",
                   help="machine name for the metadata; a shipped machine or machine file also supplies the "
                   "probe definitions (and only its probes are accepted)")
    p.add_argument("--speed-rpm", type=_float_type("speed", ge=0), metavar="RPM",
                   help="shaft speed in rpm for a CSV input without a speed column")
    p.add_argument("--probes", type=_name_list("probe"), metavar="NAMES",
                   help="comma list of the valid probe names; samples of other probes are rejected")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                   help="chunk compression of an MCAP output (default zstd)")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 1 when any sample was rejected or the input was truncated "
                   "(the output is still written)")
    add_json_option(p)


@command("convert", help="convert a recording between CSV (long/wide) and MCAP, validating it",
         description="Read a recording (CSV long or wide layout, or MCAP), validate every sample "
         "(docs/data-contract.md: non-finite values, negative amplitude, phase lag outside [0, 360), "
         "unknown probe, time going backwards, duplicates are rejected and counted) and write it as "
         "MCAP or CSV, chosen by the file extension. The read report goes to stderr.",
         arguments=_convert_args)
def cmd_convert(args) -> int:
    from monitor.io.csvfile import read_csv, write_csv
    from monitor.io.mcapfile import read_mcap, write_mcap

    inp, out = args.input, args.output
    fin, fout = _format(inp, "input"), _format(out, "output")
    _check_output(inp, out)
    if not inp.is_file():
        raise CliError(f"input {str(inp)!r} does not exist" if not inp.exists() else f"input {str(inp)!r} is not a file")
    notes = []
    probes = args.probes
    md_override = None
    if args.machine:
        md_override, notes = _machine_metadata(args.machine, None)
        if probes is None and md_override.probes:
            probes = list(md_override.probe_names())
    if fin == "mcap":
        rec = read_mcap(inp, probes=probes)
    else:
        rec = read_csv(inp, layout=args.input_layout, probes=probes, speed_rpm=args.speed_rpm)
    md = rec.metadata if rec.metadata is not None else Metadata(machine="")
    if md_override is not None:
        md = dataclasses.replace(md, machine=md_override.machine, probes=md_override.probes or md.probes)
    if not md.source:
        md = dataclasses.replace(md, source=str(inp))
    report = rec.report
    for n in notes:
        warn(n)
    sys.stderr.write(report.summary() + "\n")
    n_samples = len(rec.samples)
    if n_samples == 0:
        warn(f"{inp}: no valid samples on {TOPIC_VECTORS}" if fin == "mcap" else f"{inp}: no valid samples")
    messages = None
    with atomic_path(out) as tmp:
        if fout == "mcap":
            messages = write_mcap(tmp, rec.samples, events=rec.events, metadata=md, truth=rec.truth,
                                  compression=args.compression)
            rows = None
        else:
            rows = write_csv(tmp, dataclasses.replace(rec, metadata=md), layout=args.layout)
    if fout == "csv" and (rec.events or rec.truth is not None):
        warn(f"{out}: CSV holds samples only; {len(rec.events)} events"
             + (" and the truth table" if rec.truth is not None else "") + " were not written")
    status = 1 if args.strict and (report.n_rejected or report.truncated) else 0
    if args.json:
        emit_json("spiralwatch.convert/1", {
            "input": str(inp), "output": str(out), "input_format": fin, "output_format": fout,
            "layout": args.layout if fout == "csv" else None, "machine": md.machine,
            "samples": n_samples, "events": len(rec.events),
            "truth_rows": None if rec.truth is None else len(rec.truth),
            "messages": messages, "rows": rows, "report": report.to_dict(), "warnings": notes,
            "exit_status": status,
        })
    else:
        what = f"{messages} messages" if fout == "mcap" else f"{rows} rows ({args.layout} layout)"
        events = f", {len(rec.events)} events" if fout == "mcap" else ""  # CSV: none written (warned above)
        print(f"wrote {out}: {n_samples} samples{events}, {what}")
    return status


def _recover_args(p):
    p.add_argument("file", metavar="FILE.mcap", type=Path, help="MCAP file cut by a crash (or any MCAP file)")
    p.add_argument("-o", "--output", metavar="OUT.mcap", type=Path,
                   help="recovered file (default: FILE.recovered.mcap next to FILE)")
    add_json_option(p)


@command("recover", help="rewrite a truncated MCAP recording into a valid file",
         description="Read every complete message of an MCAP file that a crash left without its summary "
         "and footer (or cut in the middle of a chunk) and write them, with all schemas and channels, "
         "into a valid MCAP file with a summary. Reports what was recovered and what was lost.",
         arguments=_recover_args)
def cmd_recover(args) -> int:
    from monitor.io.recover import _recover

    src = args.file
    if not src.is_file():
        raise CliError(f"{str(src)!r} does not exist" if not src.exists() else f"{str(src)!r} is not a file")
    out = args.output
    if out is None:
        name = src.name[:-5] if src.name.lower().endswith(".mcap") else src.name
        out = src.with_name(name + ".recovered.mcap")
    _check_output(src, out)
    report, topics = _recover(src, out)
    if args.json:
        emit_json("spiralwatch.recover/1", {
            "input": str(src), "output": str(out), "messages": report.accepted, "topics": topics,
            "truncated": report.truncated, "lost": report.lost or None, "report": report.to_dict(),
        })
        return 0
    per = ", ".join(f"{n} on {t}" for t, n in sorted(topics.items())) or "none"
    print(f"recovered {report.accepted} messages from {src} into {out} ({per})")
    if report.truncated:
        print(f"lost: {report.lost}")
    else:
        print("the input was complete: nothing lost (the output is a rewritten copy)")
    if report.n_rejected:
        print(f"skipped: {report.n_rejected} messages of undeclared channels")
    return 0
