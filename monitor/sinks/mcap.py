"""Result logging to MCAP: the topics of :mod:`monitor.sinks.topics` on an open
:class:`~monitor.io.mcapfile.McapSink` (replay's output file, the daemon's rolling files)."""

from __future__ import annotations

from monitor.sinks.topics import (
    SCHEMAS,
    TOPIC_ALARMS,
    TOPIC_DIAGNOSIS,
    TOPIC_ESTIMATE,
    TOPIC_LOG,
    TOPIC_PROBE_ESTIMATE,
    TOPIC_STATE,
    estimate_payload,
    log_message,
    probe_payloads,
    result_message,
)


class ResultLog:
    """Writes estimates (whole and per probe), state changes, alarms (also as
    ``foxglove.Log`` lines) and a diagnosis onto ``sink`` (an McapSink).

    ``machine`` (the daemon) is added to every spiralwatch message when given and names
    the node of the log lines."""

    def __init__(self, sink, machine: str | None = None):
        self.sink = sink
        self.extra = {} if machine is None else {"machine": machine}
        self.log_name = "spiralwatch" if machine is None else f"spiralwatch/{machine}"
        for topic, (name, schema) in SCHEMAS.items():
            sink.register(topic, name, schema)

    def _write(self, topic: str, payload: dict, t: float) -> None:
        self.sink.write(topic, SCHEMAS[topic][0], result_message(topic, payload, **self.extra), t)

    def estimate(self, est) -> None:
        self._write(TOPIC_ESTIMATE, estimate_payload(est), est.t)
        for msg in probe_payloads(est):
            self._write(TOPIC_PROBE_ESTIMATE, msg, est.t)

    def state(self, change: dict) -> None:
        self._write(TOPIC_STATE, {k: v for k, v in change.items() if k != "version"}, change["t"])

    def alarm(self, alarm: dict) -> None:
        """``alarm``: Alarm.to_dict() (plus daemon fields such as raised_at)."""
        self._write(TOPIC_ALARMS, {k: v for k, v in alarm.items() if k not in ("version", "machine")}, alarm["t"])
        self.sink.write(TOPIC_LOG, SCHEMAS[TOPIC_LOG][0], log_message(alarm, self.log_name), alarm["t"])

    def diagnosis(self, diag, t: float) -> None:
        self._write(TOPIC_DIAGNOSIS, {"t": t, **diag.to_dict()}, t)
