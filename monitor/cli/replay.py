"""``spiralwatch replay``: a recording through tracker and diagnosis, to MCAP, rerun and text."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from monitor.cli import CliError, Progress, add_json_option, command, emit_json
from monitor.cli.extract import add_slow_roll_options, slow_roll_from_args

ROOT = Path(__file__).resolve().parents[2]  # the repository (monitor/cli/replay.py -> .)
DEFAULT_RECORDING = ROOT / "recordings" / "paper_test_3600rpm.mcap"
DEFAULT_VIEWER = "rerun+http://127.0.0.1:9876/proxy"
ORIENTATIONS = ("bently", "fixed")  # monitor.sinks.polar.ORIENTATIONS (not imported: rerun loads lazily)


def _pace(text: str):
    t = text.strip().lower()
    if t == "max":
        return None
    try:
        v = float(t[1:] if t.startswith("x") else t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed {text!r}: use xN (N times real time, e.g. x60) or max") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"--speed {text!r}: the factor must be > 0")
    return v


def _args(p):
    p.add_argument("recording", nargs="?", default=None,
                   help=f"MCAP or CSV recording (default: the shipped paper test, {DEFAULT_RECORDING.name})")
    p.add_argument("--machine", default=None,
                   help="machine (shipped name or file) for the diagnosis; default: the recording's metadata "
                        "(tg450 for the shipped paper test)")
    p.add_argument("--out", default="out", help="output directory for the MCAP and .rrd files (default: ./out)")
    p.add_argument("--speed", type=_pace, default=None, metavar="xN|max",
                   help="replay pace: xN = N times real time (x3600: one hour per second), max = as fast as possible "
                        "(default)")
    p.add_argument("--estimate-every", type=float, default=60.0, metavar="S",
                   help="log an estimate every S seconds of recording time and at every state change (default 60)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording file")
    p.add_argument("--connect", nargs="?", const=DEFAULT_VIEWER, default=None, metavar="URL",
                   help=f"stream to a running rerun viewer as the replay runs, paced by --speed (default URL "
                        f"{DEFAULT_VIEWER}); alarms are printed when they happen")
    p.add_argument("--spawn", action="store_true",
                   help="start a local rerun viewer and stream to it as the replay runs (needs a display)")
    p.add_argument("--polar", choices=ORIENTATIONS, default="bently",
                   help="polar orientation in rerun: bently = 0 deg lag at the probe, lag against rotation "
                        "(default); fixed = 0 deg on +x, lag clockwise")
    p.add_argument("--no-diagnosis", action="store_true", help="skip the diagnosis")
    add_slow_roll_options(p)
    add_json_option(p)


@command("replay", help="replay a recording through the spiral tracker and the diagnosis", arguments=_args,
         description="Replay a recorded test-stand log (MCAP or CSV) through the spiral tracker and the hot-spot "
                     "diagnosis as if live. Writes OUT/<name>.replay.mcap (input, estimates, detection states, "
                     "alarms, diagnosis; JSON-schema topics that open in Foxglove) and OUT/<name>.rrd (rerun, with "
                     "polar plots, trends and alarms), and prints a short summary.")
def cmd_replay(args) -> int:
    from monitor.apps.replay import alarm_line, replay, summary_text

    rec = Path(args.recording) if args.recording else DEFAULT_RECORDING
    if not rec.exists():
        raise CliError(f"recording {str(rec)!r} does not exist"
                       + (" (the shipped recordings are in recordings/ of the repository)" if not args.recording else ""))
    if args.estimate_every <= 0:
        raise CliError(f"--estimate-every {args.estimate_every}: must be > 0 seconds")
    if args.connect is not None and args.spawn:
        raise CliError("--connect and --spawn: choose one viewer")
    if args.connect is not None and not args.connect.startswith(("rerun+http://", "rerun+https://", "rerun://")):
        raise CliError(f"--connect {args.connect!r}: use rerun+http://HOST:PORT/proxy")
    live = args.connect is not None or args.spawn or args.speed is not None
    out = sys.stderr if args.json else sys.stdout  # --json keeps stdout for the JSON document

    def on_alarm(a):  # printed when it happens in a live (paced or streamed) replay
        print(alarm_line(a), file=out, flush=True)

    with Progress(f"replay {rec.name}") as prog:
        res = replay(rec, machine=args.machine, out_dir=args.out, pace=args.speed, rrd=not args.no_rrd,
                     diagnose=not args.no_diagnosis, estimate_every_s=args.estimate_every,
                     progress=None if live else prog, viewer_url=args.connect, spawn=args.spawn,
                     on_alarm=on_alarm if live else None, orientation=args.polar,
                     slow_roll=slow_roll_from_args(args))
    if args.json:
        emit_json("spiralwatch.replay/1", res.to_dict())
    else:
        print(summary_text(res))
    return 0
