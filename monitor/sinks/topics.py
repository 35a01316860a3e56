"""The result topics and their JSON schemas: ONE definition for replay and daemon.

Input data (1x vectors, events, metadata, truth) has its own topics in
:mod:`monitor.io.records` and schemas in :mod:`monitor.io.schemas`. What spiralwatch
*finds* goes on these topics, the same in a replay's ``.replay.mcap`` and in the
daemon's rolling recordings, so a Foxglove layout (docs/foxglove-layout.json) or a
script reads both:

=============================== ================================= ====================================
topic                           schema name (version)             message
=============================== ================================= ====================================
``/spiralwatch/estimate``       ``spiralwatch.SpiralEstimate`` 3  tracker estimate (SpiralEstimate.to_dict())
                                                                  plus ``state_code`` and ``period_min``
``/spiralwatch/probe_estimate`` ``spiralwatch.ProbeEstimate`` 1   the same estimate, one message per probe,
                                                                  flat numbers (Foxglove Plot paths)
``/spiralwatch/state``          ``spiralwatch.DetectionState`` 1  a change of the detection state
``/spiralwatch/alarms``         ``spiralwatch.Alarm`` 1           an alarm (Alarm.to_dict()), ``machine`` in the daemon
``/spiralwatch/log``            ``foxglove.Log`` (Foxglove's)     every alarm as a log line (Foxglove's Log panel)
``/spiralwatch/diagnosis``      ``spiralwatch.Diagnosis`` 1       the diagnosis of a recording (replay)
=============================== ================================= ====================================

Every spiralwatch message carries ``version`` (:data:`VERSIONS`; readers reject other
versions); ``foxglove.Log`` follows Foxglove's well-known schema and has none.
"""

from __future__ import annotations

import math

TOPIC_ESTIMATE = "/spiralwatch/estimate"
TOPIC_PROBE_ESTIMATE = "/spiralwatch/probe_estimate"
TOPIC_STATE = "/spiralwatch/state"
TOPIC_ALARMS = "/spiralwatch/alarms"
TOPIC_LOG = "/spiralwatch/log"
TOPIC_DIAGNOSIS = "/spiralwatch/diagnosis"

#: topic -> version of its messages (bumped when a message's layout changes)
VERSIONS = {TOPIC_ESTIMATE: 3, TOPIC_PROBE_ESTIMATE: 1, TOPIC_STATE: 1, TOPIC_ALARMS: 1, TOPIC_DIAGNOSIS: 1}

#: detection state -> number (a Foxglove Plot panel plots numbers, not strings)
STATE_CODES = {"steady": 0, "rotation suspected": 1, "spiral confirmed": 2}
#: alarm kind -> foxglove.Log level (1 debug, 2 info, 3 warning, 4 error, 5 fatal)
ALARM_LEVELS = {"segment": 2, "suspected": 2, "confirmed": 3, "cleared": 2, "ended": 2, "step": 3, "probe": 3,
                "limit": 4}

_NUM = {"type": ["number", "null"]}
_CPLX = {"type": "array", "items": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}}
_STRINGS = {"type": "array", "items": {"type": "string"}}
_MACHINE = {"type": "string", "description": "machine name (daemon; replay: absent)"}


def _version(topic):
    return {"const": VERSIONS[topic]}


#: topic -> (schema name, JSON schema dict)
SCHEMAS = {
    TOPIC_ESTIMATE: ("spiralwatch.SpiralEstimate", {
        "title": "spiralwatch.SpiralEstimate", "type": "object",
        "description": "Tracker estimate; complex values as [re, im] in um (0-peak phasor (A_pp/2) exp(-i lag)); "
                       "NaN as null. state_code: 0 steady, 1 rotation suspected, 2 spiral confirmed; period_min "
                       "only while a spiral is confirmed (null otherwise). growth: none, unknown, growing, "
                       "decaying or 'limit cycle' (version 3; 'limit circle' before); for a limit cycle "
                       "limit_cycle_um_pp is the radius of the circle at each probe (um pp, 2 |z - c|) and "
                       "limit_cycle_period_s its period (null otherwise).",
        "properties": {
            "version": _version(TOPIC_ESTIMATE), "t": {"type": "number"}, "state": {"type": "string"},
            "state_code": {"type": "integer"}, "period_min": _NUM,
            "direction": {"type": "string"}, "omega_rad_s": _NUM, "omega_std": _NUM, "period_s": _NUM,
            "alpha_per_s": _NUM, "alpha_std": _NUM,
            "growth": {"enum": ["none", "unknown", "growing", "decaying", "limit cycle"]},
            "limit_cycle_um_pp": {"type": "array", "items": _NUM}, "limit_cycle_period_s": _NUM,
            "probes": _STRINGS, "centre_um": _CPLX, "b_um": _CPLX,
            "rotating_um": _CPLX, "segment": {"type": "integer"}, "speed_rpm": {"type": "number"},
            "machine": _MACHINE,
        },
        "required": ["version", "t", "state", "state_code", "direction", "omega_rad_s", "alpha_per_s", "probes"],
    }),
    TOPIC_PROBE_ESTIMATE: ("spiralwatch.ProbeEstimate", {
        "title": "spiralwatch.ProbeEstimate", "type": "object",
        "description": "One probe's view of a tracker estimate, flat numbers for plots "
                       "(Foxglove: /spiralwatch/probe_estimate{probe==\"NAME\"}.amplitude_um_pp). Amplitudes in "
                       "um peak-to-peak, phases as lag in degrees 0..360; NaN as null.",
        "properties": {
            "version": _version(TOPIC_PROBE_ESTIMATE), "t": {"type": "number"}, "probe": {"type": "string"},
            "state": {"type": "string"}, "state_code": {"type": "integer"},
            "amplitude_um_pp": _NUM, "phase_lag_deg": _NUM,
            "centre_um_pp": _NUM, "centre_lag_deg": _NUM, "rotating_um_pp": _NUM, "rotating_lag_deg": _NUM,
            "period_min": _NUM, "omega_rad_s": _NUM, "omega_std": _NUM, "alpha_per_s": _NUM, "alpha_std": _NUM,
            "growth": {"type": "string"},
            "direction": {"type": "string"}, "speed_rpm": _NUM, "segment": {"type": "integer"},
            "machine": _MACHINE,
        },
        "required": ["version", "t", "probe", "state", "state_code", "amplitude_um_pp", "phase_lag_deg"],
    }),
    TOPIC_STATE: ("spiralwatch.DetectionState", {
        "title": "spiralwatch.DetectionState", "type": "object",
        "properties": {"version": _version(TOPIC_STATE), "t": {"type": "number"}, "state": {"type": "string"},
                       "previous": {"type": "string"}, "direction": {"type": "string"},
                       "growth": {"type": "string"}, "machine": {"type": "string"}},
        "required": ["version", "t", "state", "previous"],
    }),
    TOPIC_ALARMS: ("spiralwatch.Alarm", {
        "title": "spiralwatch.Alarm", "type": "object",
        "description": "A tracker alarm (state change, segment, step, gap, data quality, limit); "
        "docs/tracker.md lists the kinds.",
        "properties": {"version": _version(TOPIC_ALARMS), "t": {"type": "number"}, "kind": {"type": "string"},
                       "state": {"type": ["string", "null"]}, "probes": _STRINGS,
                       "reason": {"type": ["string", "null"]}, "estimate": {"type": ["object", "null"]},
                       "machine": _MACHINE,
                       "raised_at": {"type": "number", "description": "wall-clock time the daemon raised it, s"}},
        "required": ["version", "t", "kind", "state", "probes", "reason"],
    }),
    TOPIC_LOG: ("foxglove.Log", {  # Foxglove's well-known schema (github.com/foxglove/schemas, Log.json)
        "title": "foxglove.Log", "description": "A log message", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "title": "time", "description": "Timestamp of log message",
                          "properties": {"sec": {"type": "integer", "minimum": 0},
                                         "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
            "level": {"title": "foxglove.LogLevel", "description": "Log level",
                      "oneOf": [{"title": name, "const": i} for i, name in
                                enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    }),
    TOPIC_DIAGNOSIS: ("spiralwatch.Diagnosis", {
        "title": "spiralwatch.Diagnosis", "type": "object",
        "description": "Diagnosis of the recording (monitor.diagnosis.diagnosis.Diagnosis.to_dict()).",
        "properties": {"version": _version(TOPIC_DIAGNOSIS), "t": {"type": "number"},
                       "identifiable": {"type": "boolean"}, "reason": {"type": ["string", "null"]},
                       "ranking": {"type": "array"}},
        "required": ["version", "t"],
    }),
}


def result_message(topic: str, payload: dict, **extra) -> dict:
    """The message for ``topic``: ``version`` first, then ``payload``, then ``extra``
    (e.g. ``machine=``); required fields missing from an alarm are filled with null/[]."""
    msg = {"version": VERSIONS[topic], **payload, **extra}
    if topic == TOPIC_ALARMS:
        msg.setdefault("state", None)
        msg.setdefault("probes", [])
        msg.setdefault("reason", None)
    return msg


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _pp_lag(z) -> tuple:
    """(A_pp, lag deg 0..360) of a 0-peak phasor z; (None, None) if not finite."""
    z = complex(z)
    if not (math.isfinite(z.real) and math.isfinite(z.imag)):
        return None, None
    return 2.0 * abs(z), math.degrees(-math.atan2(z.imag, z.real)) % 360.0


def period_min(est) -> float | None:
    """The spiral period in minutes while a spiral is confirmed, else None: an
    unconfirmed rate has a period of days that would flatten every plot."""
    if est.state != "spiral confirmed":
        return None
    p = _finite(est.period_s)
    return None if p is None else p / 60.0


def estimate_payload(est) -> dict:
    """The ``/spiralwatch/estimate`` payload of a SpiralEstimate."""
    return {**est.to_dict(), "state_code": STATE_CODES.get(est.state, -1), "period_min": period_min(est)}


def probe_payloads(est) -> list[dict]:
    """The ``/spiralwatch/probe_estimate`` payloads of a SpiralEstimate, one per probe."""
    out = []
    common = {"t": est.t, "state": est.state, "state_code": STATE_CODES.get(est.state, -1),
              "period_min": period_min(est), "omega_rad_s": _finite(est.omega_rad_s),
              "omega_std": _finite(est.omega_std), "alpha_per_s": _finite(est.alpha_per_s),
              "alpha_std": _finite(est.alpha_std), "growth": est.growth, "direction": est.direction,
              "speed_rpm": _finite(est.speed_rpm), "segment": int(est.segment)}
    for j, probe in enumerate(est.probes):
        a, lag = _pp_lag(est.position_um[j])
        ca, clag = _pp_lag(est.centre_um[j])
        ra, rlag = _pp_lag(est.rotating_um[j])
        out.append({"t": est.t, "probe": str(probe), **common, "amplitude_um_pp": a, "phase_lag_deg": lag,
                    "centre_um_pp": ca, "centre_lag_deg": clag, "rotating_um_pp": ra, "rotating_lag_deg": rlag})
    return out


def alarm_text(alarm: dict) -> str:
    """One line for an alarm dict (Alarm.to_dict()): ``kind (probes): reason``."""
    probes = alarm.get("probes") or []
    return f"{alarm.get('kind') or 'alarm'}{' (' + ', '.join(probes) + ')' if probes else ''}: {alarm.get('reason') or ''}".rstrip()


def log_message(alarm: dict, name: str = "spiralwatch") -> dict:
    """The ``foxglove.Log`` message of an alarm dict; ``name`` is the node (the machine in the daemon)."""
    t = float(alarm["t"])
    sec = math.floor(t)
    nsec = min(int(round((t - sec) * 1e9)), 999_999_999)
    return {"timestamp": {"sec": int(sec), "nsec": nsec}, "level": ALARM_LEVELS.get(alarm.get("kind"), 2),
            "message": alarm_text(alarm), "name": name, "file": "", "line": 0}
