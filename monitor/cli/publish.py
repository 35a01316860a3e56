"""``spiralwatch publish RECORDING --nats URL``: a recording onto NATS JetStream (tests and demos)."""

from __future__ import annotations

from pathlib import Path

from monitor.cli import CliError, add_json_option, command, emit_json
from monitor.cli.replay import _pace


def _args(p):
    p.add_argument("recording", type=Path, metavar="RECORDING", help="MCAP or CSV recording")
    p.add_argument("--nats", default="nats://127.0.0.1:4222", metavar="URL",
                   help="NATS server with JetStream (default nats://127.0.0.1:4222)")
    p.add_argument("--site", default="site", help="site token of the subjects spiralwatch.<site>.<machine>.* "
                                                  "(default 'site')")
    p.add_argument("--machine", help="machine token (default: the recording's metadata, else the file name)")
    p.add_argument("--stream", default="SPIRALWATCH", help="JetStream stream, created on spiralwatch.> when missing "
                                                           "(default SPIRALWATCH)")
    p.add_argument("--speed", type=_pace, default=None, metavar="xN|max",
                   help="pace: xN = N times real time, max = as fast as the broker acks (default)")
    add_json_option(p)


@command("publish", help="publish a recording onto NATS JetStream as a plant gateway would", arguments=_args,
         description="Publish the samples and events of a recording (MCAP or CSV) onto NATS JetStream subjects "
                     "spiralwatch.<site>.<machine>.samples and .events, one JSON object per message in the "
                     "daemon's line format (docs/daemon.md), each with a Nats-Msg-Id header so that a resend is "
                     "dropped by JetStream as a duplicate. docs/fleet.md.")
def cmd_publish(args) -> int:
    from monitor.apps.publish import publish

    if not args.recording.exists():
        raise CliError(f"recording {str(args.recording)!r} does not exist")
    res = publish(args.recording, url=args.nats, site=args.site, machine=args.machine, stream=args.stream,
                  pace=args.speed)
    if args.json:
        emit_json("spiralwatch.publish/1", res.to_dict())
        return 0
    print(f"published {res.samples} samples and {res.events} events to {res.url} (stream {res.stream}: "
          f"{', '.join(res.subjects)}) in {res.seconds:.1f} s"
          + (f"; {res.duplicates} already in the stream (duplicates, dropped)" if res.duplicates else ""))
    return 0
