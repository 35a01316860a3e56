"""Checkpoint files of the daemon: atomic JSON writes and the checked read of a checkpoint."""

from __future__ import annotations

import json
import os
from pathlib import Path

from monitor.apps.daemon.errors import DaemonError

CHECKPOINT_SCHEMA = "spiralwatch.daemon.checkpoint/1"


CHECKPOINT_NAME = "checkpoint.json"


RUNTIME_NAME = "daemon.json"


def write_json_atomic(path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` atomically: temporary file in the same directory,
    fsync, os.replace, fsync of the directory. A crash leaves the old or the new file."""
    write_bytes_atomic(path, json.dumps(obj, separators=(",", ":")).encode())


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`write_json_atomic`)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def read_checkpoint(checkpoint_dir) -> dict | None:
    """The daemon checkpoint in ``checkpoint_dir`` (None when there is none)."""
    path = Path(checkpoint_dir) / CHECKPOINT_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        d = json.loads(text)
    except ValueError as err:
        raise DaemonError(f"{path}: checkpoint is not valid JSON ({err}); move it away to start afresh") from err
    if not isinstance(d, dict) or d.get("schema") != CHECKPOINT_SCHEMA:
        raise DaemonError(f"{path}: not a daemon checkpoint (schema {d.get('schema') if isinstance(d, dict) else None!r},"
                          f" expected {CHECKPOINT_SCHEMA!r})")
    return d
