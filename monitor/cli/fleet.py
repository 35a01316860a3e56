"""``spiralwatch fleet ARCHIVE_DIR -o DIR``: replay and diagnose every recording of an archive on Dask."""

from __future__ import annotations

import sys
from pathlib import Path

from monitor.cli import CliError, _int_type, add_json_option, command, emit_json


def _args(p):
    p.add_argument("archive", metavar="ARCHIVE_DIR", type=Path,
                   help="folder tree of recordings (*.mcap, *.csv; *.replay.mcap outputs are skipped)")
    p.add_argument("-o", "--out", type=Path, default=Path("fleet"), metavar="DIR",
                   help="output folder: recordings/<path>.json, summary.json, summary.csv, index.html (default ./fleet)")
    p.add_argument("--machines", type=Path, metavar="MAP.toml",
                   help="machine map: [[map]] pattern = 'TG1/*', machine = 'tg450' (first match wins; "
                        "default: each recording's metadata)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="address of a running Dask scheduler (tcp://host:8786); default: a local cluster of "
                        "worker processes on 127.0.0.1")
    p.add_argument("--workers", type=_int_type("--workers", 0), default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core); 0 = serial, no Dask")
    add_json_option(p)


class _Bar:
    """``[#####.....] 12/40 name`` on stderr, only when stderr is a terminal."""

    def __init__(self, label: str = "fleet"):
        self.label = label
        self.on = bool(getattr(sys.stderr, "isatty", lambda: False)())
        self.width = 0

    def __call__(self, done, total, name):
        if not self.on:
            return
        k = int(20 * done / max(total, 1))
        line = f"\r{self.label} [{'#' * k}{'.' * (20 - k)}] {done}/{total} {name[-40:]}"
        self.width = max(self.width, len(line))
        sys.stderr.write(line.ljust(self.width))
        sys.stderr.flush()

    def close(self):
        if self.on and self.width:
            sys.stderr.write("\r" + " " * self.width + "\r")


@command("fleet", help="replay and diagnose every recording of a folder tree in parallel (Dask)", arguments=_args,
         description="Replay and diagnose every recording under ARCHIVE_DIR in parallel on a Dask cluster (a "
                     "local cluster of worker processes by default, or --scheduler ADDRESS), with a progress bar. "
                     "Writes one JSON result per recording and a fleet summary (index.html, summary.csv, "
                     "summary.json: machine, period, direction, growth, diagnosis, margin). A recording that "
                     "cannot be read or diagnosed is a row with its error; the run carries on. docs/fleet.md.")
def cmd_fleet(args) -> int:
    from monitor.apps.fleet import load_machine_map, run_fleet, write_fleet

    if not args.archive.is_dir():
        raise CliError(f"archive {str(args.archive)!r} is not a directory")
    mapping = load_machine_map(args.machines) if args.machines is not None else []
    bar = _Bar()
    try:
        res = run_fleet(args.archive, mapping=mapping, scheduler=args.scheduler, workers=args.workers, progress=bar)
    finally:
        bar.close()
    written = write_fleet(res, args.out)
    d = res.to_dict()
    if args.json:
        emit_json("spiralwatch.fleet/1", {k: v for k, v in d.items() if k != "schema"} | {"outputs": written})
        return 0
    print(f"{d['n_recordings']} recordings in {d['archive']} ({d['cluster']}, {d['seconds']:.1f} s): "
          f"{d['n_confirmed']} with a confirmed spiral, {d['n_errors']} errors")
    for r in res.rows:
        if r["error"]:
            print(f"  {r['recording']}: ERROR {r['error']}")
        elif r["state"] == "spiral confirmed":
            print(f"  {r['recording']}: {r['direction']} spiral, period {r['period_min']:.0f} min, {r['growth']}; "
                  f"{r['diagnosis']}")
    for k, v in written.items():
        print(f"  wrote {k}: {v}")
    return 0
