"""A Foxglove layout for spiralwatch recordings (input topics plus the result topics).

Foxglove has no polar panel: the layout plots what an engineer reads beside one, against
time: 1x amplitude (um pp) and phase lag per probe, shaft speed, the rotating part per
probe, the spiral period (only while a spiral is confirmed), the growth rate, the
detection state as a number (0 steady, 1 rotation suspected, 2 spiral confirmed) and the
alarms in a Log panel (``foxglove.Log`` on ``/spiralwatch/log``). Per-probe series use
Foxglove message-path filters, ``/topic{probe=="DE X"}.field``, so they work for any
probe name. ``docs/foxglove-layout.json`` is :func:`layout` for the probes of the shipped
tg450 recordings; ``python -m monitor.sinks.foxglove "P1" "P2" > my-layout.json`` writes
one for other probes.
"""

from __future__ import annotations

import json
import sys

from monitor.io.records import TOPIC_STATE, TOPIC_VECTORS
from monitor.sinks.topics import TOPIC_ESTIMATE, TOPIC_LOG, TOPIC_PROBE_ESTIMATE

TG450_PROBES = ("DE X", "DE Y", "NDE X", "NDE Y", "END X", "END Y", "NDE H", "DE pedestal H")


def _path(topic: str, field: str, probe: str | None = None) -> dict:
    where = "" if probe is None else "{probe==" + json.dumps(probe) + "}"
    return {"value": f"{topic}{where}.{field}", "enabled": True, "timestampMethod": "receiveTime",
            **({"label": probe} if probe is not None else {})}


def _plot(title: str, paths: list) -> dict:
    return {"foxglovePanelTitle": title, "paths": paths, "showXAxisLabels": True, "showYAxisLabels": True,
            "showLegend": True, "legendDisplay": "floating", "isSynced": True, "xAxisVal": "timestamp",
            "sidebarDimension": 240}


def _stack(ids: list, direction: str = "column"):
    """A binary split tree of ``ids`` with equal shares."""
    if len(ids) == 1:
        return ids[0]
    return {"direction": direction, "first": ids[0], "second": _stack(ids[1:], direction),
            "splitPercentage": 100.0 / len(ids)}


def layout(probes=TG450_PROBES) -> dict:
    """The layout (a dict to dump as JSON and import in Foxglove: Layouts, Import from file)."""
    probes = list(probes)
    plots = {
        "Plot!amplitude": _plot("1x amplitude (um pp)", [_path(TOPIC_VECTORS, "amplitude_um_pp", p) for p in probes]),
        "Plot!phase": _plot("phase lag (deg)", [_path(TOPIC_VECTORS, "phase_lag_deg", p) for p in probes]),
        "Plot!speed": _plot("speed (rpm)", [_path(TOPIC_STATE, "speed_rpm")]),
        "Plot!rotating": _plot("rotating part (um pp)",
                               [_path(TOPIC_PROBE_ESTIMATE, "rotating_um_pp", p) for p in probes]),
        "Plot!period": _plot("spiral period (min), while confirmed", [_path(TOPIC_ESTIMATE, "period_min")]),
        "Plot!growth": _plot("growth alpha (1/s)", [_path(TOPIC_ESTIMATE, "alpha_per_s")]),
        "Plot!state": _plot("detection state (0 steady, 1 suspected, 2 confirmed)",
                            [_path(TOPIC_ESTIMATE, "state_code")]),
    }
    log = {"RosOut!alarms": {"foxglovePanelTitle": "alarms", "searchTerms": [], "minLogLevel": 1,
                             "topicToRender": TOPIC_LOG}}
    left = _stack(["Plot!amplitude", "Plot!phase", "Plot!speed"])
    middle = _stack(["Plot!rotating", "Plot!period", "Plot!growth", "Plot!state"])
    return {"configById": {**plots, **log}, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": {"direction": "row", "first": left, "second": {"direction": "row", "first": middle,
                                                                      "second": "RosOut!alarms",
                                                                      "splitPercentage": 70},
                       "splitPercentage": 40}}


if __name__ == "__main__":
    print(json.dumps(layout(sys.argv[1:] or TG450_PROBES), indent=2, ensure_ascii=False))
