"""The tracker's checkpoint layout: schema names, and reading the older layouts.

Schema ``spiralwatch.tracker/4`` (this one) holds the tracker's own fields (probes,
segment, counters, alarms, segment estimates) and, under ``stages``, each stage's
``to_dict``: noise, quality, gate, bin, window, filter, detector, regime, states,
limit_cycle and assess (forecast, held estimate, the counts of the last state change);
``regime`` is the regime stages' dicts in one (:class:`~monitor.tracking.regime.Regime`:
``reg`` of the regimes, ``speed_term`` of the refit scheduler, ``flags`` of the change
test).
Schema ``spiralwatch.tracker/2`` (versions 2 and 3) kept the same values in one flat
dict; :func:`upgrade` maps it onto the stages (version 2 has no speed term and no
limit-cycle stage: they start empty).
"""

from __future__ import annotations

from .config import TrackerError

SCHEMA = "spiralwatch.tracker/4"
LEGACY_SCHEMA = "spiralwatch.tracker/2"  # versions 2 and 3: one flat dict


def copy_json(x):
    """A deep copy of plain JSON values (dict, list, scalars): copy.deepcopy without its
    memo and dispatch, which cost most of a checkpoint's encoding."""
    if isinstance(x, dict):
        return {k: copy_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [copy_json(v) for v in x]
    return x


def upgrade(d: dict) -> dict:
    """A checkpoint in the current layout (``d`` itself when it already is)."""
    schema = d.get("schema") if isinstance(d, dict) else None
    if schema == SCHEMA:
        return d
    if schema != LEGACY_SCHEMA:
        raise TrackerError(f"not a tracker state (schema {schema!r}, expected {SCHEMA!r} or {LEGACY_SCHEMA!r})")
    if d.get("version") not in (2, 3):
        raise TrackerError(f"tracker state version {d.get('version')!r} of {LEGACY_SCHEMA!r} is not 2 or 3")
    out = {k: d[k] for k in ("config", "probes", "counts", "outliers", "t_last", "seg", "seg_counts", "alarms",
                             "segments")}
    out["schema"] = SCHEMA
    out["stages"] = {
        "noise": d["noise"], "quality": d["quality"], "bin": d["bin"], "window": d["window"], "detector": d["det"],
        "states": d["sm"], "limit_cycle": d.get("limit_cycle"),
        "gate": {"pending": d["pending"], "pending_step": d["pending_step"], "last_good": d["last_good"],
                 "forced_departure": d["forced_departure"]},
        "filter": {k: d[k] for k in ("ekf", "in_ekf", "t_x", "frozen", "last_seen", "lost", "dt_typ", "nbins",
                                     "gap")},
        "regime": {"reg": d["reg"], "speed_term": d.get("speed_term"), "flags": d["flags"]},
        "assess": {k: d[k] for k in ("forecast", "held", "snap", "snap_noise")},
    }
    return out
