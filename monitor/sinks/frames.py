"""pandas tables of results: tracker estimates in long form, one row per estimate and probe.

The columns are those of the ``/spiralwatch/probe_estimate`` topic
(:func:`monitor.sinks.topics.probe_payloads`), so a table built in Python and one read
from a replay's MCAP agree: ``t`` (s since the epoch) and ``time`` (UTC timestamp),
``probe``, ``state`` and ``state_code``, the filtered 1x vector ``amplitude_um_pp`` and
``phase_lag_deg``, the centre and the rotating part (um pp, lag deg), ``period_min``
(only while a spiral is confirmed), ``omega_rad_s``, ``alpha_per_s`` and their standard
deviations, ``growth``, ``direction``, ``speed_rpm``, ``segment``.
"""

from __future__ import annotations

import pandas as pd

from monitor.sinks.topics import SCHEMAS, TOPIC_PROBE_ESTIMATE, probe_payloads

COLUMNS = tuple(k for k in SCHEMAS[TOPIC_PROBE_ESTIMATE][1]["properties"] if k not in ("version", "machine"))


def estimates_frame(estimates) -> pd.DataFrame:
    """Tracker estimates (SpiralEstimate values; None skipped) as a DataFrame.

    Examples
    --------
    >>> estimates_frame([]).columns[:3].tolist()
    ['t', 'time', 'probe']
    """
    rows = [row for e in estimates if e is not None for row in probe_payloads(e)]
    df = pd.DataFrame(rows, columns=list(COLUMNS)).astype({"t": float})
    df.insert(1, "time", pd.to_datetime(df["t"], unit="s", utc=True))
    return df
