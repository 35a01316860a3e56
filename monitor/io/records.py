"""The data contract: 1x vibration samples, machine events and recording metadata.

One sample is a measured 1x vector of one probe (THEORY.md section 7):

    amplitude A in um peak-to-peak, phase *lag* phi in degrees (0 <= phi < 360) from the
    once-per-turn mark to the positive peak; complex phasor z = (A / 2) exp(-i phi), so
    that the probe signal is Re(z exp(i W t)).

Times are seconds since the Unix epoch (float64, UTC). These types are the in-memory
currency of the readers (MCAP, CSV), the simulator, the tracker and the daemon; the
table form is a pandas DataFrame with the columns of :data:`SAMPLE_COLUMNS`
(:func:`samples_frame`), or, where pandas is not needed, a :class:`SampleTable` of the same
columns as numpy arrays (the readers' ``frame=False``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spiralwatch_errors import SpiralwatchError

SCHEMA_VERSION = 1


#: MCAP topics of a spiralwatch recording (docs/data-contract.md)
TOPIC_VECTORS = "/vibration/1x"
TOPIC_STATE = "/machine/state"
TOPIC_EVENTS = "/machine/events"
TOPIC_METADATA = "/metadata"
TOPIC_TRUTH = "/truth"

#: DataFrame columns of a sample table, in order
SAMPLE_COLUMNS = ("t_s", "probe", "amplitude_um_pp", "phase_lag_deg", "speed_rpm", "quality")

#: quality flags a sample may carry; anything but "good" is kept but not tracked
QUALITY = ("good", "suspect", "bad")

#: event kinds of the machine-state/event topics
EVENT_KINDS = ("speed", "brushes_in", "brushes_out", "load", "field_current", "heat_ratio", "operator")


class DataError(SpiralwatchError, ValueError):
    """A recording or a sample stream is malformed (named file, row or message)."""


@dataclass(frozen=True)
class Sample:
    """One 1x vector of one probe.

    Attributes
    ----------
    t : float
        Time, s since the Unix epoch (UTC).
    probe : str
    amplitude_um_pp : float
        1x amplitude, um peak-to-peak (>= 0).
    phase_lag_deg : float
        Phase lag, degrees in [0, 360).
    speed_rpm : float
    quality : str
        "good", "suspect" or "bad".
    """

    t: float
    probe: str
    amplitude_um_pp: float
    phase_lag_deg: float
    speed_rpm: float
    quality: str = "good"

    @property
    def z(self) -> complex:
        """Complex phasor (A_pp / 2) exp(-i phi_lag), um."""
        return 0.5 * self.amplitude_um_pp * complex(np.exp(-1j * np.deg2rad(self.phase_lag_deg)))

    @classmethod
    def from_phasor(cls, t, probe, z, speed_rpm, quality="good") -> "Sample":
        """The sample whose phasor is ``z`` (um): A = 2 |z|, phi = -arg z mod 360."""
        return cls(float(t), str(probe), 2.0 * abs(z), float(np.rad2deg(-np.angle(z)) % 360.0), float(speed_rpm), quality)


@dataclass(frozen=True)
class Event:
    """A machine event or state change at time ``t`` (s since epoch).

    ``kind`` is one of :data:`EVENT_KINDS`; ``value`` carries the number where there is
    one (speed rpm, load MW, field current A, heat ratio), ``text`` free text.
    """

    t: float
    kind: str
    value: float | None = None
    text: str = ""


@dataclass(frozen=True)
class ProbeInfo:
    """A probe as the recording declares it (mirrors a machine file's [[probe]])."""

    name: str
    z_m: float | None = None
    angle_deg: float | None = None
    kind: str = "relative"  # "relative", "absolute" or "pedestal"
    bearing: str | None = None


@dataclass(frozen=True)
class Metadata:
    """Recording metadata: machine name, probe definitions, start time, provenance."""

    machine: str
    probes: tuple = ()
    start_time: float | None = None
    source: str = ""
    description: str = ""
    extra: dict = field(default_factory=dict)

    def probe_names(self) -> tuple:
        return tuple(p.name for p in self.probes)


@dataclass(frozen=True)
class ReadReport:
    """What a reader accepted, rejected (by reason, with examples) and lost.

    ``rejected`` maps a reason ("nan", "negative amplitude", "phase out of range",
    "time backwards", "unknown probe", "malformed row", "duplicate", ...) to a count;
    ``examples`` maps a reason to the first few locations ("row 17", "message 1204").
    ``truncated`` is True when a file ended mid-record; ``lost`` says what was lost.
    """

    source: str
    accepted: int = 0
    rejected: dict = field(default_factory=dict)
    examples: dict = field(default_factory=dict)
    truncated: bool = False
    lost: str = ""
    unit: str = "samples"  # what ``accepted`` counts ("messages" for a recovered file)

    @property
    def n_rejected(self) -> int:
        return int(sum(self.rejected.values()))

    def summary(self) -> str:
        parts = [f"{self.accepted} {self.unit} accepted"]
        for reason, n in sorted(self.rejected.items()):
            ex = ", ".join(self.examples.get(reason, [])[:3])
            parts.append(f"{n} rejected ({reason}{': ' + ex if ex else ''})")
        if self.truncated:
            parts.append(f"file truncated: {self.lost}")
        return f"{self.source}: " + "; ".join(parts)

    def to_dict(self) -> dict:
        return {"source": self.source, "accepted": self.accepted, "rejected": dict(self.rejected),
                "examples": {k: list(v) for k, v in self.examples.items()}, "truncated": self.truncated,
                "lost": self.lost, "unit": self.unit}


def samples_frame(rows):
    """pandas DataFrame with :data:`SAMPLE_COLUMNS` from tuples (t, probe, A, phi, speed,
    quality), sorted by time (stable: ties keep their order)."""
    return SampleTable.from_rows(rows).to_frame()


@dataclass(frozen=True, eq=False)
class SampleTable:
    """The sample table as columns, without pandas: what the readers return with ``frame=False``.

    The columns of :data:`SAMPLE_COLUMNS`, sorted by time (stable), ``t_s``,
    ``amplitude_um_pp``, ``phase_lag_deg`` and ``speed_rpm`` float arrays, ``probe`` and
    ``quality`` tuples of str. :meth:`to_frame` gives the DataFrame the readers return by
    default (equal to it). Importing pandas (with pyarrow) takes about a third of a second,
    more than the diagnosis of a recording spends on its samples.
    """

    t_s: np.ndarray
    probe: tuple
    amplitude_um_pp: np.ndarray
    phase_lag_deg: np.ndarray
    speed_rpm: np.ndarray
    quality: tuple

    @classmethod
    def from_rows(cls, rows) -> "SampleTable":
        """From tuples (t, probe, A, phi, speed, quality), sorted by time (stable: ties keep
        their order; NaN times last, as pandas sorts)."""
        rows = list(rows)
        cols = list(zip(*rows)) if rows else [()] * 6
        t = np.asarray(cols[0], dtype=float)
        out = [t, cols[1], np.asarray(cols[2], dtype=float), np.asarray(cols[3], dtype=float),
               np.asarray(cols[4], dtype=float), cols[5]]
        if t.size > 1 and not bool(np.all(t[1:] >= t[:-1])):
            order = np.argsort(t, kind="stable")
            out = [c[order] if isinstance(c, np.ndarray) else [c[i] for i in order] for c in out]
        t, probe, a, phi, speed, quality = out
        return cls(t, tuple(probe), a, phi, speed, tuple(quality))

    def __len__(self) -> int:
        return int(self.t_s.size)

    def to_frame(self):
        """The pandas DataFrame of :data:`SAMPLE_COLUMNS`."""
        import pandas as pd  # here: the readers' frame=False path (the diagnosis) does without pandas

        dtype = pd.Series(["x"]).dtype  # object (pandas 2) or str (pandas 3)
        return pd.DataFrame({"t_s": self.t_s, "probe": pd.Series(list(self.probe), dtype=dtype),
                             "amplitude_um_pp": self.amplitude_um_pp, "phase_lag_deg": self.phase_lag_deg,
                             "speed_rpm": self.speed_rpm, "quality": pd.Series(list(self.quality), dtype=dtype)},
                            columns=list(SAMPLE_COLUMNS))


@dataclass(frozen=True, eq=False)
class Recording:
    """A whole recording in memory: samples table, events, metadata, truth, read report.

    ``samples`` is a DataFrame with :data:`SAMPLE_COLUMNS`, sorted by time; ``truth`` an
    optional DataFrame (simulated runs only) with the simulator's ground truth. Read with
    ``frame=False``: ``samples`` a :class:`SampleTable`, ``truth`` a tuple of row dicts
    sorted by ``t_s`` (or None).
    """

    samples: object  # pandas.DataFrame (or SampleTable)
    events: tuple = ()
    metadata: Metadata | None = None
    truth: object = None  # pandas.DataFrame or None (a tuple of dicts with frame=False)
    report: ReadReport | None = None
