"""Read a TOML input file so that every way it can be bad is one clear error.

Machine files, ROSS rotor files, the daemon configuration and what-if files all go
through :func:`read_toml`. It refuses what is not a regular file (a directory, a FIFO,
``/dev/zero``), files over :data:`MAX_TOML_BYTES`, text that is not UTF-8 or not TOML,
nesting that exhausts the parser's recursion and documents nested deeper than
:data:`MAX_TOML_DEPTH` (which would exhaust the recursion of whoever walks them later).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import MachineFileError

MAX_TOML_BYTES = 32 * 1024 * 1024
"""Largest TOML input accepted (bytes); machine and ROSS files are a few hundred kB."""

MAX_TOML_DEPTH = 32
"""Deepest nesting of tables and arrays accepted (a machine file needs 4)."""


def _depth(doc) -> int:
    """Nesting depth of dicts and lists, computed without recursion."""
    deepest = 0
    stack = [(doc, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        if d > MAX_TOML_DEPTH:
            break
        children = node.values() if isinstance(node, dict) else node
        stack.extend((c, d + 1) for c in children if isinstance(c, (dict, list)))
    return deepest


def read_toml(path, what: str = "file", error: type[Exception] = MachineFileError) -> dict:
    """Parse the TOML file ``path``.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for messages (``"machine file"``, ``"ROSS rotor file"``).
    error : exception class
        Raised for every failure, with a message that names ``what`` and the path
        (default :class:`~model.errors.MachineFileError`).

    Returns
    -------
    dict
        The document (``tomllib.loads``).

    Raises
    ------
    error
        Missing, not a regular file, unreadable, too large, not UTF-8, not TOML,
        nested too deeply.

    Examples
    --------
    >>> read_toml("model/machines/demo_sr.toml", "machine file")["machine"]["name"]
    'demo_sr'
    """
    path = Path(path)
    try:
        if not path.exists():
            raise error(f"{what} {path} does not exist")
        if not path.is_file():
            raise error(f"{what} {path} is not a regular file")
        with path.open("rb") as f:
            raw = f.read(MAX_TOML_BYTES + 1)
    except OSError as err:
        raise error(f"cannot read {what} {path}: {err.strerror or err}") from err
    if len(raw) > MAX_TOML_BYTES:
        raise error(f"{what} {path} is larger than {MAX_TOML_BYTES // 2**20} MiB; is it the right file?")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{what} {path} is not UTF-8 text (byte {err.start}); is it a binary file?") from err
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{what} {path}: not valid TOML: {err}") from err
    except RecursionError as err:
        raise error(f"{what} {path}: not valid TOML: arrays or tables nested too deeply") from err
    if _depth(doc) > MAX_TOML_DEPTH:
        raise error(f"{what} {path}: tables and arrays nested deeper than {MAX_TOML_DEPTH} levels")
    return doc
