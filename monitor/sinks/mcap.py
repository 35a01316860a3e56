"""Result logging to MCAP: the topics of :mod:`monitor.sinks.topics` on an open
:class:`~monitor.io.mcapfile.McapSink` (replay's output file, the daemon's rolling files)."""

from __future__ import annotations

from monitor.sinks.topics import (
    SCHEMAS,
    TOPIC_ALARMS,
    TOPIC_DIAGNOSIS,
    TOPIC_ESTIMATE,
    TOPIC_STATE,
    result_message,
)


class ResultLog:
    """Writes estimates, state changes, alarms and a diagnosis onto ``sink`` (an McapSink).

    ``machine`` (the daemon) is added to every message when given."""

    def __init__(self, sink, machine: str | None = None):
        self.sink = sink
        self.extra = {} if machine is None else {"machine": machine}
        for topic, (name, schema) in SCHEMAS.items():
            sink.register(topic, name, schema)

    def _write(self, topic: str, payload: dict, t: float) -> None:
        self.sink.write(topic, SCHEMAS[topic][0], result_message(topic, payload, **self.extra), t)

    def estimate(self, est) -> None:
        self._write(TOPIC_ESTIMATE, est.to_dict(), est.t)

    def state(self, change: dict) -> None:
        self._write(TOPIC_STATE, {k: v for k, v in change.items() if k != "version"}, change["t"])

    def alarm(self, alarm: dict) -> None:
        """``alarm``: Alarm.to_dict() (plus daemon fields such as raised_at)."""
        self._write(TOPIC_ALARMS, {k: v for k, v in alarm.items() if k not in ("version", "machine")}, alarm["t"])

    def diagnosis(self, diag, t: float) -> None:
        self._write(TOPIC_DIAGNOSIS, {"t": t, **diag.to_dict()}, t)
