"""Replay and diagnose a whole archive of recordings, in parallel on a Dask cluster.

``spiralwatch fleet ARCHIVE_DIR -o fleet/`` walks a folder tree for recordings
(``*.mcap``, ``*.csv``; replay outputs ``*.replay.mcap`` are skipped), runs
:func:`monitor.apps.replay.replay` (tracker and diagnosis, no files) on each one on a
Dask cluster, and writes one JSON file per recording plus a fleet summary (HTML table,
CSV, JSON). The cluster is a :class:`distributed.LocalCluster` of worker *processes* on
127.0.0.1 by default (one per core), or an existing scheduler given by its address.

Each recording is one task; a task never raises: a recording that cannot be read or
diagnosed becomes a row with its error, so one bad file does not stop the archive.
Results are sorted by path, so a cluster run and a serial run (``workers=0``) give
identical summaries (``tests/test_fleet.py``).

The machine of a recording is, in this order: the first matching pattern of the machine
map (``--machines map.toml``), the recording's own metadata, none (no diagnosis).
"""

from __future__ import annotations

import csv
import fnmatch
import html
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

from monitor.apps.cluster import map_tasks
from monitor.io.atomic import atomic_path
from spiralwatch_errors import SpiralwatchError

SCHEMA = "spiralwatch.fleet/1"
RECORDING_SCHEMA = "spiralwatch.fleet.recording/1"
SUFFIXES = (".mcap", ".csv")
#: summary columns, in order (docs/fleet.md)
COLUMNS = ("recording", "machine", "n_samples", "rejected", "state", "confirmed", "direction", "period_min",
           "growth", "alpha_per_s", "diagnosis", "mechanism", "probability", "margin", "error")


class FleetError(SpiralwatchError, ValueError):
    """The archive, the machine map or the cluster cannot be used (named path or address)."""


# --------------------------------------------------------------------------- inputs


def find_recordings(archive_dir) -> list[Path]:
    """Recordings under ``archive_dir`` (recursive, sorted, replay outputs skipped)."""
    root = Path(archive_dir)
    if not root.is_dir():
        raise FleetError(f"archive {str(root)!r} is not a directory")
    found = [p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in SUFFIXES
             and not p.name.endswith(".replay.mcap") and not any(x.startswith(".") for x in p.relative_to(root).parts)]
    return sorted(found)


def load_machine_map(path) -> list[tuple[str, str]]:
    """``[(pattern, machine), ...]`` from a TOML file.

    Format (docs/fleet.md)::

        [[map]]
        pattern = "TG1/*"      # fnmatch pattern on the path relative to the archive
        machine = "tg450"      # shipped machine name or a machine file path

    Patterns are tried in file order; the first match wins. A machine file path is taken
    relative to the map file.
    """
    from model.tomlio import read_toml

    path = Path(path)
    data = read_toml(path, "machine map", FleetError)  # missing, huge, binary, nested: one error naming it
    unknown = sorted(set(data) - {"map"})
    if unknown:
        raise FleetError(f"machine map {str(path)!r}: unknown key(s) {', '.join(unknown)} (expected [[map]] tables)")
    rows = data.get("map", [])
    if not isinstance(rows, list):
        raise FleetError(f"machine map {str(path)!r}: 'map' must be an array of tables ([[map]])")
    out = []
    for i, row in enumerate(rows, 1):
        where = f"machine map {str(path)!r}, [[map]] #{i}"
        if not isinstance(row, dict) or set(row) != {"pattern", "machine"}:
            raise FleetError(f"{where}: needs exactly the keys 'pattern' and 'machine'")
        pat, mach = row["pattern"], row["machine"]
        if not isinstance(pat, str) or not pat or not isinstance(mach, str) or not mach:
            raise FleetError(f"{where}: pattern and machine must be non-empty strings")
        if mach.endswith(".toml") or "/" in mach:
            mach = str((path.parent / mach).resolve())
        out.append((pat, mach))
    return out


def machine_for(rel: str, mapping) -> str | None:
    """The machine of the recording at ``rel`` (posix path relative to the archive)."""
    for pat, mach in mapping:
        if fnmatch.fnmatchcase(rel, pat):
            return mach
    return None


# --------------------------------------------------------------------------- one task


def _f(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def summary_row(rel: str, res: dict) -> dict:
    """The fleet-table row of one replay result (``ReplayResult.to_dict()``)."""
    final = res.get("final") or {}
    diag = res.get("diagnosis") or {}
    answer = diag.get("answer") or {}
    winner = diag.get("winner") or {}
    confirmed = any(a.get("kind") == "confirmed" for a in res.get("alarms", []))
    period = final.get("period_s")
    if diag:
        text = (f"{answer.get('kind') or answer.get('family')} / {answer.get('mechanism')}" if diag.get("identifiable")
                else f"not identifiable: {diag.get('reason')}")
    else:
        text = res.get("diagnosis_error") or ""
    spiral = final.get("state") == "spiral confirmed"
    return {
        "recording": rel, "machine": res.get("machine") or "", "n_samples": res.get("n_samples", 0),
        "rejected": sum((res.get("rejected") or {}).values()), "state": final.get("state", ""),
        "confirmed": confirmed, "direction": final.get("direction") if spiral else None,
        "period_min": _f(period / 60.0) if spiral and period else None,
        "growth": final.get("growth") if spiral else None,
        "alpha_per_s": _f(final.get("alpha_per_s")) if spiral else None,
        "diagnosis": text, "mechanism": answer.get("mechanism"), "probability": _f(answer.get("probability")),
        "margin": _f(winner.get("margin_operating")), "error": res.get("error"),
    }


def analyse(path: str, rel: str, machine: str | None) -> dict:
    """Replay and diagnose one recording; never raises (errors become the ``error`` field).

    Runs in a Dask worker process; returns plain JSON-ready data."""
    from monitor.apps.replay import replay

    t0 = time.perf_counter()
    try:
        res = replay(path, machine=machine, out_dir=None, rrd=False, diagnose=True).to_dict()
    except SpiralwatchError as err:
        res = {"recording": path, "machine": machine or "", "error": str(err)}
    except (OSError, ValueError, MemoryError) as err:  # a file the readers could not classify
        res = {"recording": path, "machine": machine or "", "error": f"{type(err).__name__}: {err}"}
    res.pop("seconds", None)  # wall time differs run to run: kept apart from the result
    return {"schema": RECORDING_SCHEMA, "relative_path": rel, "result": res, "row": summary_row(rel, res),
            "seconds": time.perf_counter() - t0}


# --------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class FleetResult:
    """Per-recording results, sorted by relative path, and how the run went."""

    archive: str
    items: tuple          # analyse() dicts
    cluster: str          # "serial", "LocalCluster(n)" or the scheduler address
    seconds: float

    @property
    def rows(self) -> list[dict]:
        return [it["row"] for it in self.items]

    def to_dict(self) -> dict:
        rows = self.rows
        return {"schema": SCHEMA, "archive": self.archive, "cluster": self.cluster, "seconds": self.seconds,
                "n_recordings": len(rows), "n_errors": sum(1 for r in rows if r["error"]),
                "n_confirmed": sum(1 for r in rows if r["confirmed"]), "columns": list(COLUMNS), "rows": rows}

    def to_frame(self):
        import pandas as pd

        return pd.DataFrame(self.rows, columns=list(COLUMNS))


def run_fleet(archive_dir, *, mapping=(), scheduler: str | None = None, workers: int | None = None,
              progress=None) -> FleetResult:
    """Analyse every recording of ``archive_dir``.

    Parameters
    ----------
    mapping : list of (pattern, machine)
        From :func:`load_machine_map`; unmatched recordings use their metadata.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``); default a LocalCluster.
    workers : int, optional
        Worker processes of the LocalCluster (default: the CPU count); 0 runs serially in
        this process (no Dask).
    progress : callable(done, total, name), optional
    """
    root = Path(archive_dir)
    paths = find_recordings(root)
    rels = [p.relative_to(root).as_posix() for p in paths]
    machines = [machine_for(r, mapping) for r in rels]
    t0 = time.perf_counter()
    if workers is None:
        workers = os.cpu_count() or 1
    if workers < 0:
        raise FleetError(f"workers={workers} must be >= 0")
    items, cluster = map_tasks(analyse, [(str(p), r, m) for p, r, m in zip(paths, rels, machines)],
                               scheduler=scheduler, workers=workers, progress=progress,
                               name=lambda it: it["relative_path"])
    if not paths and cluster != "serial":
        cluster = "none (no recordings)"
    items.sort(key=lambda it: it["relative_path"])
    return FleetResult(archive=str(root), items=tuple(items), cluster=cluster, seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------- outputs


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_fleet(result: FleetResult, out_dir) -> dict:
    """Per-recording JSON (``recordings/<path>.json``), ``summary.json``, ``summary.csv``
    and ``index.html`` under ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for it in result.items:
        dst = out / "recordings" / (it["relative_path"] + ".json")
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            Path(tmp).write_text(json.dumps(it, indent=1, allow_nan=False, default=str))
    written["recordings"] = str(out / "recordings")
    with atomic_path(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(result.to_dict(), indent=1, allow_nan=False, default=str))
    written["json"] = str(out / "summary.json")
    with atomic_path(out / "summary.csv") as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=list(COLUMNS))
            w.writeheader()
            for r in result.rows:
                w.writerow({k: _cell(r[k]) for k in COLUMNS})
    written["csv"] = str(out / "summary.csv")
    with atomic_path(out / "index.html") as tmp:
        Path(tmp).write_text(fleet_html(result), encoding="utf-8")
    written["html"] = str(out / "index.html")
    return written


def fleet_html(result: FleetResult) -> str:
    """A self-contained HTML table: one row per recording, spirals and errors marked."""
    d = result.to_dict()
    heads = ["recording", "machine", "state", "direction", "period (min)", "growth", "diagnosis", "P",
             "margin h*/h", "samples", "rejected", "error"]
    keys = ["recording", "machine", "state", "direction", "period_min", "growth", "diagnosis", "probability",
            "margin", "n_samples", "rejected", "error"]
    body = []
    for r in result.rows:
        cls = "err" if r["error"] else ("spiral" if r["state"] == "spiral confirmed" else "")
        link = html.escape("recordings/" + r["recording"] + ".json", quote=True)
        cells = [f'<td><a href="{link}">{html.escape(r["recording"])}</a></td>']
        cells += [f"<td>{html.escape(_cell(r[k]))}</td>" for k in keys[1:]]
        body.append(f'<tr class="{cls}">' + "".join(cells) + "</tr>")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>spiralwatch fleet: {html.escape(d['archive'])}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
th, td {{ border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: left; vertical-align: top; }}
th {{ background: #eee; position: sticky; top: 0; }}
tr.spiral td {{ background: #fff3cd; }}
tr.err td {{ background: #f8d7da; }}
</style></head><body>
<h1>spiralwatch fleet summary</h1>
<p>{d['n_recordings']} recordings in <code>{html.escape(d['archive'])}</code>: {d['n_confirmed']} with a confirmed
spiral, {d['n_errors']} with errors. Cluster: {html.escape(d['cluster'])}, {d['seconds']:.1f} s.
Yellow: a spiral is confirmed at the end of the recording; red: the recording could not be analysed.</p>
<table><thead><tr>{''.join(f'<th>{h}</th>' for h in heads)}</tr></thead>
<tbody>
{chr(10).join(body)}
</tbody></table></body></html>
"""
