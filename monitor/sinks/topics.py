"""The result topics and their JSON schemas: ONE definition for replay and daemon.

Input data (1x vectors, events, metadata, truth) has its own topics in
:mod:`monitor.io.records` and schemas in :mod:`monitor.io.schemas`. What spiralwatch
*finds* goes on these topics, the same in a replay's ``.replay.mcap`` and in the
daemon's rolling recordings, so a Foxglove layout or a script reads both:

========================== ============================ =====================================
topic                      schema name                  message
========================== ============================ =====================================
``/spiralwatch/estimate``  ``spiralwatch.SpiralEstimate`` tracker estimate (SpiralEstimate.to_dict())
``/spiralwatch/state``     ``spiralwatch.DetectionState`` a change of the detection state
``/spiralwatch/alarms``    ``spiralwatch.Alarm``          an alarm (Alarm.to_dict()), ``machine`` in the daemon
``/spiralwatch/diagnosis`` ``spiralwatch.Diagnosis``      the diagnosis of a recording (replay)
========================== ============================ =====================================

Every message carries ``version`` (:data:`RESULT_VERSION`); readers reject other versions.
"""

from __future__ import annotations

RESULT_VERSION = 1

TOPIC_ESTIMATE = "/spiralwatch/estimate"
TOPIC_STATE = "/spiralwatch/state"
TOPIC_ALARMS = "/spiralwatch/alarms"
TOPIC_DIAGNOSIS = "/spiralwatch/diagnosis"

_NUM = {"type": ["number", "null"]}
_CPLX = {"type": "array", "items": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}}
_VERSION = {"const": RESULT_VERSION}
_STRINGS = {"type": "array", "items": {"type": "string"}}

#: topic -> (schema name, JSON schema dict)
SCHEMAS = {
    TOPIC_ESTIMATE: ("spiralwatch.SpiralEstimate", {
        "title": "spiralwatch.SpiralEstimate", "type": "object",
        "description": "Tracker estimate; complex values as [re, im] in um; NaN as null.",
        "properties": {
            "version": _VERSION, "t": {"type": "number"}, "state": {"type": "string"},
            "direction": {"type": "string"}, "omega_rad_s": _NUM, "omega_std": _NUM, "period_s": _NUM,
            "alpha_per_s": _NUM, "alpha_std": _NUM, "growth": {"type": "string"},
            "probes": _STRINGS, "centre_um": _CPLX, "b_um": _CPLX,
            "rotating_um": _CPLX, "segment": {"type": "integer"}, "speed_rpm": {"type": "number"},
            "machine": {"type": "string", "description": "machine name (daemon)"},
        },
        "required": ["version", "t", "state", "direction", "omega_rad_s", "alpha_per_s", "probes"],
    }),
    TOPIC_STATE: ("spiralwatch.DetectionState", {
        "title": "spiralwatch.DetectionState", "type": "object",
        "properties": {"version": _VERSION, "t": {"type": "number"}, "state": {"type": "string"},
                       "previous": {"type": "string"}, "direction": {"type": "string"},
                       "growth": {"type": "string"}, "machine": {"type": "string"}},
        "required": ["version", "t", "state", "previous"],
    }),
    TOPIC_ALARMS: ("spiralwatch.Alarm", {
        "title": "spiralwatch.Alarm", "type": "object",
        "description": "A tracker alarm (state change, segment, step, gap, data quality, limit); "
        "docs/tracker.md lists the kinds.",
        "properties": {"version": _VERSION, "t": {"type": "number"}, "kind": {"type": "string"},
                       "state": {"type": ["string", "null"]}, "probes": _STRINGS,
                       "reason": {"type": ["string", "null"]}, "estimate": {"type": ["object", "null"]},
                       "machine": {"type": "string", "description": "machine name (daemon; replay: absent)"},
                       "raised_at": {"type": "number", "description": "wall-clock time the daemon raised it, s"}},
        "required": ["version", "t", "kind", "state", "probes", "reason"],
    }),
    TOPIC_DIAGNOSIS: ("spiralwatch.Diagnosis", {
        "title": "spiralwatch.Diagnosis", "type": "object",
        "description": "Diagnosis of the recording (monitor.diagnosis.diagnosis.Diagnosis.to_dict()).",
        "properties": {"version": _VERSION, "t": {"type": "number"}, "identifiable": {"type": "boolean"},
                       "reason": {"type": ["string", "null"]}, "ranking": {"type": "array"}},
        "required": ["version", "t"],
    }),
}


def result_message(topic: str, payload: dict, **extra) -> dict:
    """The message for ``topic``: ``version`` first, then ``payload``, then ``extra``
    (e.g. ``machine=``); required fields missing from an alarm are filled with null/[]."""
    msg = {"version": RESULT_VERSION, **payload, **extra}
    if topic == TOPIC_ALARMS:
        msg.setdefault("state", None)
        msg.setdefault("probes", [])
        msg.setdefault("reason", None)
    return msg
