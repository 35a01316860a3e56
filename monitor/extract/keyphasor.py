"""Keyphasor (once-per-turn) edge detection and revolutions.

A keyphasor probe looks at a notch or a projection on the shaft: its signal is a flat level
with one short pulse per revolution (a notch gives a pulse toward a larger gap, i.e. a more
negative voltage for a proximity probe; a projection the other way). The **keyphasor
event** is the leading edge of the pulse (API 670, Bently); the 1x phase lag is measured
from it (THEORY.md section 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monitor.extract.errors import ExtractError


def _ro(a, dtype=float):
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class KeyphasorEdges:
    """Keyphasor events found in one channel.

    Attributes
    ----------
    index : ndarray of float
        Event positions in fractional samples (sample 0 at the recording start): the
        crossing of the mid level, linearly interpolated between the two samples around it.
    low, high : float
        Hysteresis thresholds (channel units): the state becomes "pulse" when the signal
        passes ``high`` (rising pulses) or ``low`` (falling pulses), and returns only after
        it passes the other one.
    mid : float
        Mid level (low + high) / 2 at which the event time is interpolated.
    polarity : str
        "rising" or "falling": the direction of the leading edge of the pulse.
    duty : float
        Fraction of samples in the pulse state (a keyphasor pulse is short, < 0.5).
    short_pulses : int
        Pulses shorter than ``min_pulse_samples`` that were ignored as glitches.
    """

    index: np.ndarray
    low: float
    high: float
    mid: float
    polarity: str
    duty: float
    short_pulses: int = 0

    def times(self, fs_hz: float, t0_s: float = 0.0) -> np.ndarray:
        """Event times, s: t0 + index / fs."""
        return t0_s + self.index / fs_hz


def detect_edges(x, *, polarity: str = "auto", hysteresis: float = 0.2, min_pulse_samples: int = 1,
                 channel: str = "keyphasor") -> KeyphasorEdges:
    """Find the keyphasor events of a once-per-turn pulse train.

    A Schmitt trigger with thresholds

        low  = m - h (p99 - p1),   high = m + h (p99 - p1),   m = (p1 + p99) / 2,

    where p1 and p99 are the 1st and 99th percentiles of the signal and h = ``hysteresis``,
    gives the pulse state; noise smaller than 2 h (p99 - p1) cannot toggle it. The event is
    the leading edge of each pulse, located at the crossing of the mid level m nearest
    before the trigger, interpolated linearly between the two samples around it (sub-sample
    resolution; jitter of the event in time goes straight into the 1x phase, W dt).

    Parameters
    ----------
    x : array_like of float
        Keyphasor channel, any unit.
    polarity : {"auto", "rising", "falling"}
        Leading edge of the pulse. "auto": the pulse is the shorter of the two states
        (duty < 0.5), so a notch (short low pulse) gives "falling".
    hysteresis : float
        h above, a fraction of the signal range, 0 < h < 0.5.
    min_pulse_samples : int
        Pulses shorter than this are glitches and ignored (counted in ``short_pulses``).
    channel : str
        Channel name for error messages.

    Returns
    -------
    KeyphasorEdges

    Raises
    ------
    ExtractError
        Flat or non-finite signal, or no pulse at all.

    Examples
    --------
    >>> t = np.arange(10000) / 10000.0
    >>> kp = -8.0 - 2.0 * ((t * 50.0 + 0.5) % 1.0 < 0.1)    # a notch, 50 rev/s
    >>> e = detect_edges(kp)
    >>> e.polarity, len(e.index), float(e.index[1] - e.index[0])
    ('falling', 50, 200.0)
    """
    x = np.asarray(x, dtype=float)
    if polarity not in ("auto", "rising", "falling"):
        raise ExtractError(f"keyphasor polarity {polarity!r} must be auto, rising or falling")
    if not 0.0 < hysteresis < 0.5:
        raise ExtractError(f"keyphasor hysteresis {hysteresis:g} must be in (0, 0.5)")
    if x.size < 4:
        raise ExtractError(f"no keyphasor edges in channel {channel!r}: only {x.size} samples")
    if not np.all(np.isfinite(x)):
        raise ExtractError(f"keyphasor channel {channel!r} has {int(np.sum(~np.isfinite(x)))} non-finite samples")
    p1, p99 = np.percentile(x, [1.0, 99.0])
    span = p99 - p1
    if not span > 1e-12 * max(1.0, abs(p99)):
        lo_, hi_ = float(np.min(x)), float(np.max(x))
        raise ExtractError(f"no keyphasor edges in channel {channel!r}: the signal is flat "
                           f"(range {lo_:g} .. {hi_:g}, 1..99 % percentile range {span:g})")
    m = 0.5 * (p1 + p99)
    low, high = m - hysteresis * span, m + hysteresis * span
    # Schmitt trigger: +1 above high, -1 below low, hold in between (forward fill)
    s = np.zeros(x.size, np.int8)
    s[x >= high] = 1
    s[x <= low] = -1
    nz = np.flatnonzero(s)
    if nz.size == 0:
        raise ExtractError(f"no keyphasor edges in channel {channel!r}")
    fill = np.maximum.accumulate(np.where(s != 0, np.arange(x.size), 0))
    state = s[fill]
    state[: nz[0]] = s[nz[0]]
    up = state > 0
    duty_up = float(np.mean(up))
    if polarity == "auto":
        polarity = "rising" if duty_up < 0.5 else "falling"
    pulse = up if polarity == "rising" else ~up
    d = np.diff(pulse.astype(np.int8))
    starts = np.flatnonzero(d == 1) + 1  # first sample in the pulse state
    ends = np.flatnonzero(d == -1) + 1  # first sample after it
    if starts.size == 0:
        raise ExtractError(f"no keyphasor edges in channel {channel!r}: the signal never crosses "
                           f"{'above' if polarity == 'rising' else 'below'} {high if polarity == 'rising' else low:g} "
                           f"(thresholds {low:g} / {high:g})")
    # width of each pulse (a pulse still open at the end is kept: its edge is real)
    e_after = np.searchsorted(ends, starts, side="right")
    width = np.where(e_after < ends.size, ends[np.minimum(e_after, ends.size - 1)] - starts, x.size - starts)
    ok = width >= min_pulse_samples
    short = int(np.sum(~ok))
    starts = starts[ok]
    if starts.size == 0:
        raise ExtractError(f"no keyphasor edges in channel {channel!r}: {short} pulses all shorter than "
                           f"{min_pulse_samples} samples")
    # leading edge: last crossing of the mid level at or before the trigger sample
    sign = (x >= m) if polarity == "rising" else (x <= m)
    cross = np.flatnonzero(sign[1:] & ~sign[:-1]) + 1  # first sample past the mid level
    k = np.searchsorted(cross, starts, side="right") - 1
    have = k >= 0
    j = np.where(have, cross[np.maximum(k, 0)], starts)
    j = np.maximum(j, 1)
    x0, x1 = x[j - 1], x[j]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(x1 != x0, (m - x0) / (x1 - x0), 1.0)
    idx = (j - 1) + np.clip(frac, 0.0, 1.0)
    # a pulse that started before the first sample has no leading edge in the file
    keep = ~((starts <= 1) & ~have)
    idx = idx[keep]
    if idx.size == 0:
        raise ExtractError(f"no keyphasor edges in channel {channel!r}")
    return KeyphasorEdges(index=_ro(idx), low=float(low), high=float(high), mid=float(m), polarity=polarity,
                          duty=float(np.mean(pulse)), short_pulses=short)


@dataclass(frozen=True, kw_only=True)
class Revolutions:
    """Revolutions between consecutive keyphasor events.

    Attributes
    ----------
    start, end : ndarray of float
        Fractional sample positions of the events that open and close each revolution.
    speed_rpm : ndarray
        60 fs / (end - start), rpm.
    valid : ndarray of bool
        False where the interval does not look like one revolution (a missed pulse or a
        keyphasor dropout: longer than ``max_ratio`` times the local median interval).
    extra_edges : int
        Events dropped because they came too soon after the previous one (a glitch or a
        double trigger: shorter than ``min_ratio`` times the local median interval).
    """

    start: np.ndarray
    end: np.ndarray
    speed_rpm: np.ndarray
    valid: np.ndarray
    extra_edges: int = 0

    @property
    def samples(self) -> np.ndarray:
        """Samples per revolution, end - start."""
        return self.end - self.start


def _local_median(v, half: int = 4):
    n = v.size
    if n <= 2 * half + 1:
        return np.full(n, np.median(v))
    pad = np.pad(v, half, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
    return np.median(win, axis=1)


def revolutions(edges: KeyphasorEdges, fs_hz: float, *, min_ratio: float = 0.6, max_ratio: float = 1.4) -> Revolutions:
    """Revolutions from keyphasor events, with missed and extra pulses found.

    Each interval is compared with the median of its neighbours (9 intervals): an interval
    shorter than ``min_ratio`` times it comes from an extra event (glitch, double trigger),
    which is dropped (the intervals are then recomputed); one longer than ``max_ratio``
    times it spans a missed pulse or a dropout and is marked invalid: no vector is computed
    over it (never a made-up one). Speed per revolution is n = 60 fs / (end - start) rpm.
    The local median follows run-ups and coast-downs: over 9 revolutions the speed rarely
    changes by the 40 % the default bounds allow.

    Parameters
    ----------
    edges : KeyphasorEdges
    fs_hz : float
        Sample rate, Hz.
    min_ratio, max_ratio : float
        Bounds of an interval relative to its local median.

    Returns
    -------
    Revolutions
    """
    idx = np.asarray(edges.index, float)
    extra = 0
    for _ in range(64):
        if idx.size < 3:
            break
        iv = np.diff(idx)
        med = _local_median(iv)
        short = iv < min_ratio * med
        if not np.any(short):
            break
        # drop the later event of the first short interval of each run of them (an extra
        # trigger splits one revolution into two short intervals: dropping it merges them)
        first = short & ~np.concatenate([[False], short[:-1]])
        drop = np.flatnonzero(first) + 1
        extra += drop.size
        idx = np.delete(idx, drop)
    if idx.size < 2:
        raise ExtractError(f"only {idx.size} keyphasor event(s): at least 2 are needed for one revolution")
    iv = np.diff(idx)
    med = _local_median(iv)
    valid = iv <= max_ratio * med
    return Revolutions(start=_ro(idx[:-1]), end=_ro(idx[1:]), speed_rpm=_ro(60.0 * fs_hz / iv), valid=_ro(valid, bool),
                       extra_edges=extra)
