"""Several what-ifs at once (modification files and ``--sweep`` points), serially or on Dask.

Every modification is evaluated for the same explanation (hot spots, mechanism, q, p: the
diagnosis's winner), as a single ``--whatif`` is (:func:`monitor.diagnosis.whatif.what_if`).
The unmodified machine's chart (the "before") is computed once per chart-speed grid here;
each modification is one task (:func:`evaluate`) that rebuilds the modified machine from its
name or file and charts it, on the same path as ``diagnose --uncertainty`` and ``fleet``
(:func:`monitor.apps.cluster.map_tasks`: serial, a LocalCluster of ``workers`` processes, or
a running scheduler). A task never raises: a modification that cannot be applied is a row
with its error. Results are in the order given, so a cluster run equals a serial one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from monitor.apps.cluster import map_tasks
from model.thermal import mechanism_name
from monitor.diagnosis.whatif import (
    WhatIfError,
    WhatIfResult,
    baseline_study,
    check_targets,
    modified_study,
    study_grid,
)
from spiralwatch_errors import SpiralwatchError

SCHEMA = "spiralwatch.whatif.study/1"
#: the columns of :meth:`WhatIfStudy.rows` (docs/cli.md)
COLUMNS = ("name", "h_star_rated", "h_rated", "margin_rated", "h_star_change", "stable_at_rated",
           "first_unstable_rpm", "direction_rated", "error")


def evaluate(spec, hotspots, mechanism, q, p, mod, rated_rpm, speeds_rpm, before) -> dict:
    """One modification (a Dask task): ``{"result": WhatIfResult}`` or ``{"error": str}``."""
    try:
        return {"result": modified_study(spec, hotspots, mechanism, q, p, mod, rated_rpm, speeds_rpm, before)}
    except SpiralwatchError as err:
        return {"error": str(err)}


def summary_row(name: str, result: WhatIfResult | None, error: str | None = None) -> dict:
    """The table row of one what-if: the modified machine at rated speed.

    ``h_star_change`` is h*_after / h*_before - 1; ``first_unstable_rpm`` the lowest speed of
    the chart where spirals would grow after the modification (None: none on the chart)."""
    if result is None:
        return dict.fromkeys(COLUMNS) | {"name": name, "error": error}
    a, b = result.after, result.before
    ranges = a["unstable_ranges"]
    hs_a, hs_b = a["h_star_rated"], b["h_star_rated"]
    return {"name": name, "h_star_rated": hs_a, "h_rated": a["h_rated"], "margin_rated": a["margin_rated"],
            "h_star_change": (hs_a / hs_b - 1.0) if hs_a is not None and hs_b else None,
            "stable_at_rated": a["stable_at_rated"],
            "first_unstable_rpm": min(r["from_rpm"] for r in ranges) if ranges else None,
            "direction_rated": a["direction_rated"], "error": None}


@dataclass(frozen=True)
class WhatIfStudy:
    """What-ifs of one explanation: the modifications, their results (None where an error)."""

    hotspots: tuple
    mechanism: str
    q: float
    p: float
    rated_speed_rpm: float
    modifications: tuple
    results: tuple      # WhatIfResult or None, per modification
    errors: tuple       # str or None, per modification
    before: dict        # the unmodified machine on the first modification's chart speeds
    cluster: str
    seconds: float

    def names(self) -> list[str]:
        return [m.name or m.source or f"modification {i + 1}" for i, m in enumerate(self.modifications)]

    def rows(self) -> list[dict]:
        return [summary_row(n, r, e) for n, r, e in zip(self.names(), self.results, self.errors)]

    def to_dict(self) -> dict:
        """Schema ``spiralwatch.whatif.study/1`` (docs/cli.md). ``seconds`` and ``cluster``
        describe the run; everything else is identical serial or on a cluster."""
        base = summary_row("as built", None) | {k: self.before[k] for k in ("h_star_rated", "h_rated", "margin_rated",
                                                                           "stable_at_rated", "direction_rated")}
        ranges = self.before["unstable_ranges"]
        base["first_unstable_rpm"] = min(r["from_rpm"] for r in ranges) if ranges else None
        return {"schema": SCHEMA, "explanation": {"hotspots": list(self.hotspots), "mechanism": self.mechanism,
                                                  "q_per_s": self.q, "p": self.p},
                "rated_speed_rpm": self.rated_speed_rpm, "n": len(self.modifications),
                "n_errors": sum(e is not None for e in self.errors), "cluster": self.cluster,
                "seconds": self.seconds, "columns": list(COLUMNS), "as_built": base, "rows": self.rows(),
                "results": [r.to_dict() if r is not None else None for r in self.results]}


def run_whatifs(spec, system, hotspots, mechanism, q, p, modifications, *, scheduler: str | None = None,
                workers: int = 0, progress=None, check: bool = True) -> WhatIfStudy:
    """Evaluate every modification for the explanation (hotspots, mechanism, q, p).

    Parameters
    ----------
    spec : machine name or file (rebuilt in each task with the modification applied)
    system : RotorSystem of the unmodified machine (rated speed, the "before" chart)
    modifications : sequence of :class:`monitor.diagnosis.whatif.Modification`
    scheduler, workers : as :func:`monitor.apps.cluster.map_tasks` (workers 0: serial)
    progress : callable(done, total, name), optional
    check : bool
        Check every bearing and pedestal named against the machine first (one error for
        all); False leaves an unknown name to its own row's error.
    """
    mods = tuple(modifications)
    if not mods:
        raise WhatIfError("no modification to evaluate (give --whatif MOD.toml or --sweep KEY=START:STOP:N)")
    t0 = time.perf_counter()
    mechanism = mechanism_name(mechanism)
    for nm in hotspots:
        system.hotspot(nm)
    if check:
        check_targets(spec, mods)  # an unknown bearing is one error now, not one per task
    befores, args = {}, []
    for m in mods:
        rated, speeds = study_grid(system, m)
        key = tuple(speeds.tolist())
        if key not in befores:
            befores[key] = baseline_study(system, hotspots, mechanism, q, p, rated, speeds)
        args.append((spec, tuple(hotspots), mechanism, q, p, m, rated, speeds, befores[key]))
    out, cluster = map_tasks(evaluate, args, scheduler=scheduler, workers=workers, progress=progress,
                             name=lambda r: r["result"].modification.name if "result" in r else "error")
    return WhatIfStudy(tuple(hotspots), mechanism, float(q), float(p), rated, mods,
                       tuple(o.get("result") for o in out), tuple(o.get("error") for o in out),
                       next(iter(befores.values())), cluster, time.perf_counter() - t0)
