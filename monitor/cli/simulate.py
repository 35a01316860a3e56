"""``spiralwatch simulate SCENARIO.toml -o OUT.mcap [--csv OUT.csv] [--json]``.

Runs a scenario (docs/scenario.md) through the slow-time hot-spot simulator
(monitor.apps.simulate) and writes the recording as MCAP (samples, events, metadata, ground
truth), optionally also as a long-layout CSV of the samples.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

from monitor.apps.rawsim import add_raw_options, check_raw_args, raw_from_args
from monitor.cli import CliError, Progress, add_json_option, command, emit_json, warn


def _args(p):
    p.add_argument("scenario", metavar="SCENARIO.toml", type=Path, help="scenario file (format: docs/scenario.md)")
    p.add_argument("-o", "--output", metavar="OUT.mcap", type=Path, required=True,
                   help="MCAP recording to write (samples, events, metadata, ground truth)")
    p.add_argument("--csv", metavar="OUT.csv", type=Path, help="also write the samples as CSV (long layout)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                   help="MCAP chunk compression (default zstd)")
    p.add_argument("--seed", type=int, metavar="N", help="override the scenario's seed (noise, jitter, dropouts)")
    p.add_argument("--no-truth", action="store_true", help="leave the ground-truth table out of the MCAP file")
    add_json_option(p)
    add_raw_options(p)


def _check_out(path: Path, what: str, suffixes) -> None:
    if path.suffix.lower() not in suffixes:
        raise CliError(f"{what} {str(path)!r}: the file name must end in {' or '.join(suffixes)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"{what} {str(path)!r}: directory {str(parent)!r} does not exist")
    if path.is_dir():
        raise CliError(f"{what} {str(path)!r} is a directory")


class _SegmentProgress(Progress):
    """cli.Progress counts speeds; the simulator reports constant-speed segments."""

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or (done % 50 and done != total):
            return
        line = f"\r{self.label}: {done}/{total} segments ({100 * done // max(total, 1)}%)"
        self._width = max(self._width, len(line))
        sys.stderr.write(line)
        sys.stderr.flush()


def _fmt_t(t: float) -> str:
    h, r = divmod(t, 3600.0)
    m, s = divmod(r, 60.0)
    return f"{int(h):d}:{int(m):02d}:{s:04.1f}"


@command(
    "simulate",
    help="simulate a hot-spot scenario and write it as an MCAP recording (with ground truth)",
    description="Simulate spiral vibration (slow-time thermal bow model coupled to the rotor model) "
    "for a scenario file (docs/scenario.md): speed schedule, brushes in/out and other events, "
    "probe noise, runout, dropouts and historian storage by exception. Writes the 1x samples, "
    "events, metadata and the ground truth (noiseless phasors, bow state, thermal eigenvalue) "
    "to an MCAP file, optionally the samples also to CSV.",
    arguments=_args,
)
def cmd_simulate(args) -> int:
    from monitor.apps.simulate import load_scenario, simulate

    _check_out(args.output, "-o", (".mcap",))
    if args.csv is not None:
        _check_out(args.csv, "--csv", (".csv",))
    check_raw_args(args)
    sc = load_scenario(args.scenario)
    if args.seed is not None:
        if args.seed < 0:
            raise CliError(f"--seed {args.seed} must be >= 0")
        sc = dataclasses.replace(sc, seed=args.seed)
    with _SegmentProgress(f"spiralwatch simulate {sc.name}") as prog:
        sim = simulate(sc, progress=prog)
    for w in sim.warnings:
        warn(w)
    rec = sim.recording
    from monitor.io.mcapfile import write_mcap

    n = write_mcap(args.output, rec.samples, events=rec.events, metadata=rec.metadata,
                   truth=None if args.no_truth else rec.truth, compression=args.compression)
    csv_path = None
    if args.csv is not None:
        from monitor.io.csvfile import write_csv

        write_csv(args.csv, rec, layout="long")
        csv_path = str(args.csv)
    raw = raw_from_args(args, rec, seed=sc.seed)
    size = args.output.stat().st_size
    s = sim.summary
    if args.json:
        emit_json("spiralwatch.simulate/1", {
            **s,
            "output": str(args.output),
            "output_bytes": size,
            "messages": n,
            "csv": csv_path,
            "truth": not args.no_truth,
            **(raw or {}),
        })
        return 0
    out = [
        f"{s['scenario']}: machine {s['machine']}, start {s['start']}, {s['duration_s'] / 3600:.3g} h, seed {s['seed']}",
        f"  {s['samples']} samples of {len(s['probes'])} probes from {s['scans']} scans "
        f"(stored {100 * s['stored_fraction']:.0f} %), {len(s['events'])} events",
        "  segments (thermal eigenvalue of the model; period > 0 forward, < 0 backward):",
    ]
    for g in s["segments"]:
        per = g["period_s"]
        per_txt = "-" if per is None or not math.isfinite(per) else f"{per / 60:.1f} min {g['direction']}"
        alpha = g["alpha_per_s"]
        a_txt = "-" if alpha is None or not math.isfinite(alpha) else f"{alpha:+.3e} 1/s"
        spd = f"{g['speed_rpm']:.0f}" + (f"->{g['speed_rpm_end']:.0f}" if "speed_rpm_end" in g else "") + " rpm"
        out.append(f"    {_fmt_t(g['t0_s'])}-{_fmt_t(g['t1_s'])}  {spd:>14}  heat: {','.join(g['active']) or 'off':10}"
                   f"  alpha {a_txt:>14}  period {per_txt}")
    out.append(f"  wrote {args.output} ({size / 1e6:.2f} MB, {n} messages)" + (f" and {csv_path}" if csv_path else ""))
    if raw:
        out.append(f"  wrote raw waveforms {raw['raw']} ({len(raw['raw_channels'])} channels x {raw['raw_samples']} "
                   f"samples)" + (f" and its channel map {raw['raw_channel_map']}" if raw["raw_channel_map"] else ""))
    print("\n".join(out))
    return 0
