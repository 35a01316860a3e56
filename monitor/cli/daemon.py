"""``spiralwatch daemon``: the long-running monitor (docs/daemon.md).

Registered with :func:`monitor.cli.command`. ``--check`` reads and checks the
configuration (machine files, tracker options, paths) and prints what the daemon would
run, without starting it.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from monitor.cli import add_json_option, command, emit_json


def _daemon_args(p):
    p.add_argument("--config", metavar="DAEMON.toml", type=Path, required=True,
                   help="daemon configuration: machines, sources, sinks, checkpoint dir, limits (docs/daemon.md)")
    p.add_argument("--check", action="store_true",
                   help="check the configuration and print what would run, then exit (0: valid, 2: invalid)")
    p.add_argument("--partition", metavar="I/N",
                   help="own the machines whose partition (a stable hash of the name) is I of N; overrides "
                        "[daemon] partition; '{partition}' in the config's paths becomes I (docs/fleet.md)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"),
                   help="log level on stderr (default: [daemon] log_level, else info)")
    add_json_option(p)


def _summary(cfg) -> dict:
    return {
        "config": cfg.source,
        "machines": [{"name": m.name, "machine_file": m.machine_file, "probes": list(m.probes),
                      "tracker_class": m.tracker_class, "tracker": m.tracker} for m in cfg.machines],
        "sources": {"tcp": None if cfg.tcp is None else f"{cfg.tcp.host}:{cfg.tcp.port}",
                    "opcua": [o.url for o in cfg.opcua],
                    "tail": [{"path": str(t.path), "machine": t.machine, "format": t.format} for t in cfg.tail],
                    "nats": None if cfg.nats is None else {"url": cfg.nats.url, "stream": cfg.nats.stream,
                                                           "site": cfg.nats.site,
                                                           "publish_results": cfg.nats.publish_results}},
        "partition": None if cfg.partition is None else list(cfg.partition),
        "fleet_machines": cfg.fleet_machines,
        "sinks": {"mcap": None if cfg.mcap is None else str(cfg.mcap.dir),
                  "rerun": None if cfg.rerun is None else cfg.rerun.url,
                  "alarms": None if cfg.alarms_path is None else str(cfg.alarms_path),
                  "http": None if cfg.http is None else f"{cfg.http.host}:{cfg.http.port}"},
        "checkpoint_dir": str(cfg.checkpoint_dir),
        "checkpoint_interval_s": cfg.checkpoint_interval_s,
        "flush_interval_s": cfg.flush_interval_s,
    }


def _setup_logging(level: str) -> None:
    root = logging.getLogger("spiralwatch")
    root.setLevel(getattr(logging, level.upper()))
    if not any(getattr(h, "_spiralwatch", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s spiralwatch daemon %(levelname)s %(message)s"))
        h._spiralwatch = True
        root.addHandler(h)
    root.propagate = False
    # asyncua is chatty at INFO/WARNING about negotiated parameters; keep its errors
    logging.getLogger("asyncua").setLevel(logging.DEBUG if level == "debug" else logging.ERROR)


@command(
    "daemon",
    help="run the live monitor: ingest samples (TCP, OPC UA, file tail), track, record MCAP, alarm",
    description="Run the live spiral monitor until SIGTERM or SIGINT. Samples arrive as JSON lines over TCP, "
    "from an OPC UA server or from growing CSV/MCAP files; each machine's tracker follows its probes, "
    "samples go to rolling MCAP files, alarms to a JSON-lines file and the log, /healthz and /metrics "
    "are served on localhost. Tracker state is checkpointed so a restart resumes without re-learning "
    "(docs/daemon.md).",
    arguments=_daemon_args,
)
def cmd_daemon(args) -> int:
    from monitor.apps.daemon.core import load_config, run_daemon

    cfg = load_config(args.config, partition=args.partition)
    if args.check:
        s = _summary(cfg)
        if args.json:
            emit_json("spiralwatch.daemon.check/1", s)
        else:
            share = "" if len(cfg.machines) == cfg.fleet_machines else (
                f" of {cfg.fleet_machines}" + (f" (partition {cfg.partition[0]} of {cfg.partition[1]})"
                                               if cfg.partition else " (owns)"))
            lines = [f"{cfg.source}: valid; {len(cfg.machines)} machine(s){share}"]
            for m in s["machines"]:
                lines.append(f"  machine {m['name']}: probes {', '.join(m['probes'])}"
                             + (f" (machine file {m['machine_file']})" if m["machine_file"] else ""))
            src = s["sources"]
            lines.append(f"  sources: tcp {src['tcp'] or 'off'}; opcua {', '.join(src['opcua']) or 'off'}; "
                         f"tail {', '.join(t['path'] for t in src['tail']) or 'off'}; "
                         f"nats {src['nats']['url'] + ' stream ' + src['nats']['stream'] if src['nats'] else 'off'}")
            sk = s["sinks"]
            lines.append(f"  sinks: mcap {sk['mcap'] or 'off'}; rerun {sk['rerun'] or 'off'}; "
                         f"alarms {sk['alarms'] or 'log only'}; http {sk['http'] or 'off'}")
            lines.append(f"  checkpoint {s['checkpoint_dir']} every {cfg.checkpoint_interval_s:g} s; "
                         f"flush every {cfg.flush_interval_s:g} s")
            print("\n".join(lines))
        return 0
    _setup_logging(args.log_level or cfg.log_level)
    return run_daemon(cfg)
