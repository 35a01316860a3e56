"""The error raised by the extraction core (bad raw input it cannot turn into vectors)."""

from __future__ import annotations

from monitor.io.records import DataError


class ExtractError(DataError):
    """Raw waveforms that give no 1x vectors (no keyphasor edges, flat keyphasor, bad settings)."""
