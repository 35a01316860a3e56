"""Errors of the daemon (one hierarchy with the rest of spiralwatch)."""

from spiralwatch_errors import SpiralwatchError


class DaemonConfigError(SpiralwatchError, ValueError):
    """The daemon configuration (DAEMON.toml) is invalid; the message names file, table and key."""


class DaemonError(SpiralwatchError, RuntimeError):
    """The daemon cannot run (checkpoint dir locked by another daemon, unreadable checkpoint)."""

