"""JSON schemas of the input-data topics of a spiralwatch recording (docs/data-contract.md)."""

from __future__ import annotations

from monitor.io.records import (
    EVENT_KINDS,
    QUALITY,
    SCHEMA_VERSION,
    TOPIC_EVENTS,
    TOPIC_METADATA,
    TOPIC_STATE,
    TOPIC_TRUTH,
    TOPIC_VECTORS,
)

SCHEMA_ENCODING = "jsonschema"


MESSAGE_ENCODING = "json"


PROFILE = ""  # no ROS profile: plain JSON messages


_VERSION_PROP = {
    "type": "integer",
    "const": SCHEMA_VERSION,
    "description": "layout version of this message (1); readers reject other versions",
}


_T_PROP = {
    "type": "number",
    "description": "time, s since the Unix epoch (UTC), float64; exact (log_time = int(t_s * 1e9) ns)",
}


_NUM_OR_NULL = ["number", "null"]


VECTOR_SCHEMA = {
    "title": "spiralwatch.Vector1x",
    "description": "One measured 1x vibration vector of one probe (THEORY.md section 7): amplitude "
    "um peak-to-peak, phase LAG in degrees from the once-per-turn mark to the positive peak; "
    "phasor z = (A/2) exp(-i phi). null stands for a non-finite value; readers reject such samples.",
    "type": "object",
    "properties": {
        "version": _VERSION_PROP,
        "t_s": _T_PROP,
        "probe": {"type": "string", "minLength": 1, "description": "probe name (metadata probes[].name)"},
        "amplitude_um_pp": {"type": _NUM_OR_NULL, "minimum": 0, "description": "1x amplitude, um peak-to-peak"},
        "phase_lag_deg": {"type": _NUM_OR_NULL, "minimum": 0, "exclusiveMaximum": 360,
                          "description": "1x phase lag, degrees in [0, 360)"},
        "speed_rpm": {"type": _NUM_OR_NULL, "minimum": 0, "description": "shaft speed, rpm"},
        "quality": {"type": "string", "enum": list(QUALITY),
                    "description": "good; suspect or bad samples are kept but not tracked"},
    },
    "required": ["version", "t_s", "probe", "amplitude_um_pp", "phase_lag_deg", "speed_rpm", "quality"],
    "additionalProperties": True,
}


STATE_SCHEMA = {
    "title": "spiralwatch.MachineState",
    "description": "Machine operating state, written whenever it changes (speed from the samples; "
    "load, field current, heat ratio from events). Informational: readers rebuild nothing from it.",
    "type": "object",
    "properties": {
        "version": _VERSION_PROP,
        "t_s": _T_PROP,
        "speed_rpm": {"type": _NUM_OR_NULL, "description": "shaft speed, rpm"},
        "load_mw": {"type": _NUM_OR_NULL, "description": "load, MW (null: unknown)"},
        "field_current_a": {"type": _NUM_OR_NULL, "description": "generator field current, A (null: unknown)"},
        "heat_ratio": {"type": _NUM_OR_NULL, "description": "hot-spot heat ratio h (simulations; null: unknown)"},
    },
    "required": ["version", "t_s", "speed_rpm"],
    "additionalProperties": True,
}


EVENT_SCHEMA = {
    "title": "spiralwatch.Event",
    "description": "A machine event or state change (records.Event).",
    "type": "object",
    "properties": {
        "version": _VERSION_PROP,
        "t_s": _T_PROP,
        "kind": {"type": "string", "enum": list(EVENT_KINDS)},
        "value": {"type": _NUM_OR_NULL,
                  "description": "speed rpm, load MW, field current A or heat ratio; null when none"},
        "text": {"type": "string", "description": "free text (operator notes), may be empty"},
    },
    "required": ["version", "t_s", "kind", "value", "text"],
    "additionalProperties": True,
}


METADATA_SCHEMA = {
    "title": "spiralwatch.Metadata",
    "description": "Recording metadata, written once as the first message: machine name and probes.",
    "type": "object",
    "properties": {
        "version": _VERSION_PROP,
        "machine": {"type": "string", "description": "machine name (may be empty)"},
        "probes": {
            "type": "array",
            "description": "probe definitions (a machine file's [[probe]]); empty: not declared",
            "items": {
                "type": "object",
                "properties": {
                    "name": {"type": "string", "minLength": 1},
                    "z_m": {"type": _NUM_OR_NULL, "description": "axial position, m"},
                    "angle_deg": {"type": _NUM_OR_NULL, "description": "direction from +x toward +y, deg"},
                    "kind": {"type": "string", "enum": ["relative", "absolute", "pedestal"]},
                    "bearing": {"type": ["string", "null"]},
                },
                "required": ["name", "z_m", "angle_deg", "kind", "bearing"],
            },
        },
        "start_time_s": {"type": _NUM_OR_NULL, "description": "recording start, s since the Unix epoch"},
        "source": {"type": "string", "description": "provenance (simulator, historian export, file)"},
        "description": {"type": "string"},
        "extra": {"type": "object", "description": "free-form JSON (e.g. simulator settings)"},
    },
    "required": ["version", "machine", "probes", "start_time_s", "source", "description", "extra"],
    "additionalProperties": True,
}


TRUTH_SCHEMA = {
    "title": "spiralwatch.Truth",
    "description": "Simulator ground truth, one message per row of the truth table: t_s plus any "
    "numeric, string or boolean columns (null: NaN or missing).",
    "type": "object",
    "properties": {"version": _VERSION_PROP, "t_s": _T_PROP},
    "required": ["version", "t_s"],
    "additionalProperties": {"type": ["number", "string", "boolean", "null"]},
}


#: topic -> (schema name, JSON schema dict) of the topics this module writes
BUILTIN_SCHEMAS = {
    TOPIC_VECTORS: ("spiralwatch.Vector1x", VECTOR_SCHEMA),
    TOPIC_STATE: ("spiralwatch.MachineState", STATE_SCHEMA),
    TOPIC_EVENTS: ("spiralwatch.Event", EVENT_SCHEMA),
    TOPIC_METADATA: ("spiralwatch.Metadata", METADATA_SCHEMA),
    TOPIC_TRUTH: ("spiralwatch.Truth", TRUTH_SCHEMA),
}


#: event kinds that change the machine state (-> a /machine/state message), field name
_STATE_FIELDS = {"speed": "speed_rpm", "load": "load_mw", "field_current": "field_current_a",
                 "heat_ratio": "heat_ratio"}
