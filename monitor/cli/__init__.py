"""The ``spiralwatch`` command line.

Commands are registered in :data:`COMMANDS` with the :func:`command` decorator; a
command is one function ``run(args) -> int`` plus one function that adds its options to
an :class:`argparse.ArgumentParser`. Commands live either at the top level
(``spiralwatch simulate ...``) or in a group (``spiralwatch model chart ...``); groups
are declared with :func:`group`. Adding a command is therefore::

    def _replay_args(p):
        p.add_argument("recording", help="...")
        add_json_option(p)

    @command("replay", help="replay a recording through the tracker", arguments=_replay_args)
    def cmd_replay(args) -> int:
        ...
        return 0

Conventions every command follows (docs/cli.md):

* user errors raise :class:`model.errors.SpiralwatchError` (or :class:`CliError`);
  :func:`main` prints ``spiralwatch: error: <message>`` on stderr and returns 2;
* ``--json`` prints exactly one JSON object ``{"schema": "spiralwatch.<group>.<cmd>/1",
  ...}`` on stdout, never NaN (null instead); warnings go to stderr;
* progress lines go to stderr, only when stderr is a terminal.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings

# One BLAS thread unless the user says otherwise: spiralwatch's dense solves are small
# and OpenBLAS threads on a busy 2-core machine slow them down by an order of magnitude.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import model
from spiralwatch_errors import SpiralwatchError

PROG = "spiralwatch"
RPM = math.pi / 30.0  # rad/s per rpm
MECHANISM_LABELS = {"displacement": "pW/q", "velocity": "pW^2/q", "acceleration": "pW^3/q"}


class CliError(SpiralwatchError, ValueError):
    """A command-line value the model never sees is invalid (bad speeds, output path)."""


# --------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class Group:
    name: str
    help: str
    description: str


@dataclass(frozen=True)
class Command:
    name: str
    group: str | None
    run: Callable[[argparse.Namespace], int]
    arguments: Callable[[argparse.ArgumentParser], None] | None
    help: str
    description: str


GROUPS: dict[str, Group] = {}
COMMANDS: list[Command] = []


def group(name: str, *, help: str, description: str | None = None) -> Group:
    """Declare a command group (``spiralwatch NAME <command> ...``)."""
    g = Group(name, help, description or help)
    GROUPS[name] = g
    return g


def command(name: str, *, help: str, group: str | None = None, description: str | None = None, arguments=None):
    """Register ``run(args) -> int`` as ``spiralwatch [group] name``."""

    def deco(run):
        if group is not None and group not in GROUPS:
            raise KeyError(f"command {name!r}: group {group!r} is not declared")
        COMMANDS.append(Command(name, group, run, arguments, help, description or help))
        return run

    return deco


# --------------------------------------------------------------------------- option types


def _number(text: str, what: str, whole: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{whole!r}: {what} {text.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{whole!r}: {what} {text.strip()!r} must be finite")
    return v


def parse_speeds(text: str) -> np.ndarray:
    """rpm values from ``START:STOP:COUNT`` (evenly spaced, ends included) or ``a,b,c``."""
    text = text.strip()
    if not text:
        raise argparse.ArgumentTypeError("empty speed list; use START:STOP:COUNT or a comma list in rpm")
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(
                f"{text!r}: a range needs exactly START:STOP:COUNT (rpm), e.g. 300:5400:151"
            )
        start = _number(parts[0], "START", text)
        stop = _number(parts[1], "STOP", text)
        try:
            count = int(parts[2])
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: COUNT {parts[2].strip()!r} is not a whole number") from None
        if count < 2:
            raise argparse.ArgumentTypeError(
                f"{text!r}: COUNT={count} must be >= 2 (give a single speed as one number)"
            )
        if count > 100_000:
            raise argparse.ArgumentTypeError(f"{text!r}: COUNT={count} is more than 100000 speeds")
        if stop <= start:
            raise argparse.ArgumentTypeError(f"{text!r}: STOP={parts[1].strip()} rpm must be > START={parts[0].strip()} rpm")
        values = np.linspace(start, stop, count)
    else:
        items = text.split(",")
        if any(not s.strip() for s in items):
            raise argparse.ArgumentTypeError(f"{text!r}: empty entry in the speed list")
        values = np.array([_number(s, "speed", text) for s in items])
    bad = values[values < 0]
    if bad.size:
        raise argparse.ArgumentTypeError(f"{text!r}: speed {bad[0]:g} rpm must be >= 0")
    from monitor.io.validate import MAX_SPEED_RPM  # the bound every reader applies to measured speeds

    bad = values[values > MAX_SPEED_RPM]
    if bad.size:
        raise argparse.ArgumentTypeError(f"{text!r}: speed {bad[0]:g} rpm must be <= {MAX_SPEED_RPM:g} rpm")
    return values


def _float_type(what: str, *, gt: float | None = None, ge: float | None = None, le: float | None = None):
    """argparse type: a finite float with optional bounds; ``what`` names it in messages."""
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} {text!r} is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{what} {text!r} must be finite")
        if gt is not None and not v > gt:
            raise argparse.ArgumentTypeError(f"{what} {text} must be > {gt:g}")
        if ge is not None and not v >= ge:
            raise argparse.ArgumentTypeError(f"{what} {text} must be >= {ge:g}")
        if le is not None and not v <= le:
            raise argparse.ArgumentTypeError(f"{what} {text} must be <= {le:g}")
        return v

    return conv


def _int_type(what: str, lo: int, hi: int | None = None):
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} {text[:40]!r} is not a whole number") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{what} {v} must be >= {lo}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{what} {v} must be <= {hi}")
        return v

    return conv


def _name_list(what: str):
    def conv(text: str) -> list[str]:
        names = [s.strip() for s in text.split(",")]
        if not text.strip() or any(not s for s in names):
            raise argparse.ArgumentTypeError(f"{text!r}: empty {what} name in the list")
        dup = sorted({s for s in names if names.count(s) > 1})
        if dup:
            raise argparse.ArgumentTypeError(f"{text!r}: {what} {dup[0]!r} listed twice")
        return names

    return conv


def _mechanism_list(text: str) -> list[str]:
    out = []
    for s in _name_list("mechanism")(text):
        full = {"a": "displacement", "b": "velocity", "c": "acceleration"}.get(s, s)
        if full not in model.MECHANISMS:
            raise argparse.ArgumentTypeError(
                f"unknown mechanism {s!r}; use displacement, velocity, acceleration (or a, b, c)"
            )
        if full in out:
            raise argparse.ArgumentTypeError(f"{text!r}: mechanism {full!r} listed twice")
        out.append(full)
    return out


# --------------------------------------------------------------------------- shared options


def add_machine_argument(p: argparse.ArgumentParser) -> None:
    shipped = ", ".join(model.available_machines()) or "none"
    p.add_argument(
        "machine",
        metavar="MACHINE",
        help=f"shipped machine name (shipped: {shipped}) or a path to a machine TOML, "
        "a ROSS rotor TOML or exported matrices (.npz)",
    )


def add_json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object on stdout instead of the text report (schema in docs/cli.md); "
        "warnings still go to stderr",
    )


def add_plot_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--plot", metavar="FILE.png", type=Path, help=f"also write {what} as a PNG image to FILE.png")


def add_compare_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--compare", metavar="MACHINE2",
                   help=f"a second machine (name or path, e.g. the machine after a modification), computed at "
                   f"the same speeds and settings: {what}")


def add_speeds_option(p: argparse.ArgumentParser, default_text: str) -> None:
    p.add_argument(
        "--speeds",
        type=parse_speeds,
        metavar="RPM",
        help="spin speeds in rpm: START:STOP:COUNT (COUNT evenly spaced speeds, ends included) "
        f"or a comma list like 3200,3500,3600 (default: {default_text})",
    )


def add_hotspots_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--hotspots",
        type=_name_list("hot spot"),
        metavar="NAMES",
        help="comma list of active hot spots, e.g. SR1,SR2 (default: all the machine declares); "
        "they share one heat ratio h and one q",
    )


def add_q_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--q",
        type=_float_type("q", gt=0),
        default=1e-3,
        metavar="Q",
        help="thermal dissipation rate q in 1/s, shared by the hot spots (inverse thermal time "
        "constant; typically 1e-4 to 1e-2; default 1e-3)",
    )


# --------------------------------------------------------------------------- output helpers


def _jsonable(obj):
    """Plain JSON types; non-finite floats become None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (complex, np.complexfloating)):
        return [_jsonable(obj.real), _jsonable(obj.imag)]
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def emit_json(schema: str, payload: dict) -> None:
    """Print ``{"schema": schema, **payload}`` as one JSON line on stdout."""
    doc = {"schema": schema}
    doc.update(payload)
    sys.stdout.write(json.dumps(_jsonable(doc), allow_nan=False, separators=(",", ":")) + "\n")


def warn(message: str) -> None:
    sys.stderr.write(f"{PROG}: warning: {message}\n")


def _table(headers, rows, align=None, indent="  ") -> str:
    """Fixed-width text table; ``align`` is a string of 'l'/'r' per column."""
    cols = len(headers)
    align = align or "l" + "r" * (cols - 1)
    cells = [[str(c) for c in headers]] + [[str(c) for c in r] for r in rows]
    width = [max(len(r[i]) for r in cells) for i in range(cols)]

    def fmt(r):
        out = [r[i].ljust(width[i]) if align[i] == "l" else r[i].rjust(width[i]) for i in range(cols)]
        return (indent + "  ".join(out)).rstrip()

    return "\n".join(fmt(r) for r in cells)


def _g(v, digits=4, none="-") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return f"{v:.{digits}g}"


class Progress:
    """``\\r`` progress line on stderr, only when stderr is a terminal."""

    def __init__(self, label: str):
        self.label = label
        stream = sys.stderr
        self.enabled = bool(getattr(stream, "isatty", lambda: False)())
        self._width = 0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        line = f"\r{self.label}: {done}/{total} speeds ({100 * done // max(total, 1)}%)"
        self._width = max(self._width, len(line))
        sys.stderr.write(line)
        sys.stderr.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.enabled and self._width:
            sys.stderr.write("\r" + " " * self._width + "\r")
            sys.stderr.flush()
        return False


# --------------------------------------------------------------------------- parser and main

DESCRIPTION = (
    "spiralwatch: detect spiral vibration (Newkirk effect, hot spots) in rotating machines and\n"
    "explain it with a rotordynamic model of the rotor, its bearings and its hot spots."
)
EPILOG = "Run 'spiralwatch COMMAND --help' for the options of a command. Speeds are in rpm throughout."


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("spiralwatch")
    except Exception:  # noqa: BLE001 - not installed: still usable from a checkout
        return "unknown"


class _VersionAction(argparse.Action):
    """``--version``: the installed version, looked up only when asked (importlib.metadata
    costs tens of milliseconds at every start otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        parser._print_message(f"{parser.prog} {_version()}\n", sys.stdout)
        parser.exit()


def _add_command(sub, cmd: Command) -> None:
    p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.description)
    if cmd.arguments is not None:
        cmd.arguments(p)
    p.set_defaults(_run=cmd.run, _command=cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_VersionAction)
    top = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    top.required = True
    group_subs = {}
    for g in GROUPS.values():
        gp = top.add_parser(g.name, help=g.help, description=g.description)
        gs = gp.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", title=f"{g.name} commands")
        gs.required = True
        group_subs[g.name] = gs
    for cmd in COMMANDS:
        _add_command(group_subs[cmd.group] if cmd.group else top, cmd)
    return parser


def _error(message: str) -> None:
    sys.stderr.write(f"{PROG}: error: {message}\n")


# Command modules outside this file register themselves with @command on import; one
# module per command family keeps one author per file.
PLUGINS = ("monitor.cli.model_cmd", "monitor.cli.data", "monitor.cli.simulate", "monitor.cli.diagnose", "monitor.cli.replay", "monitor.cli.daemon", "monitor.cli.report",
           "monitor.cli.fleet", "monitor.cli.publish")
PLUGINS += ("monitor.cli.limit",)  # model limit (issue 19); it imports model_cmd for the "model" group
PLUGINS += ("monitor.cli.extract", "monitor.cli.plot")  # extract, plot bode|polar (issue 17)


def _load_plugins(only: str | None = None):
    """Import the command modules: all, or with ``only`` (a command name) just the module of
    that name when it is a plugin (``spiralwatch diagnose ...`` compiles and imports one
    command module, not all of them: the start-up of every run)."""
    import importlib

    names = (f"monitor.cli.{only}",) if only and f"monitor.cli.{only}" in PLUGINS else PLUGINS
    for name in names:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:  # a missing dependency inside the plugin is a real error
                raise


def main(argv=None) -> int:
    """Entry point of the ``spiralwatch`` console script; returns the exit code."""
    words = sys.argv[1:] if argv is None else list(argv)
    first = words[0] if words else None
    _load_plugins(first)
    if not any(c.name == first and c.group is None for c in COMMANDS):  # a group, an option, a typo: all
        _load_plugins()
    warnings.showwarning = lambda message, *a, **k: warn(str(message))  # one line each, no source echo
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) and usage errors (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return int(args._run(args) or 0)
    except SpiralwatchError as err:
        _error(str(err))
        return 2
    except BrokenPipeError:  # e.g. piped into head
        try:
            sys.stdout = open(__import__("os").devnull, "w")
        except OSError:
            pass
        return 1
    except OSError as err:
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        _error(f"{where}{err.strerror or err}")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("\n")
        _error("interrupted")
        return 130

