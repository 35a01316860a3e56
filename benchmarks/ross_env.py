"""An isolated virtual environment holding ROSS, for the benchmarks only.

ROSS (``ross-rotordynamics``) is a peer we compare against, never a dependency
of spiralwatch: with its dependencies it weighs about 1.4 GB, and ``import ross``
fails with plotly 6+ (we pin ``plotly<6`` in its venv). Benchmarks therefore run
ROSS in a separate interpreter, through worker scripts that print one JSON object.

Stdlib only, so it can be imported from the project's own environment::

    from benchmarks.ross_env import ross_python, run_ross_worker
    py = ross_python()                       # creates benchmarks/.ross-venv once
    res = run_ross_worker("benchmarks/ross_campbell_worker.py",
                          ["rotor.ross.toml", "--n", 21])

The default venv directory, ``benchmarks/.ross-venv``, must stay out of git.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = [
    "DEFAULT_VENV_DIR",
    "ROSS_REQUIREMENTS",
    "ROSS_VERSION",
    "ross_python",
    "run_ross_worker",
]

ROSS_VERSION = "2.3.0"
ROSS_REQUIREMENTS = (f"ross-rotordynamics=={ROSS_VERSION}", "plotly<6")
DEFAULT_VENV_DIR = Path(__file__).resolve().parent / ".ross-venv"

# What "a working ROSS venv" means: the pinned ROSS imports, next to a plotly < 6.
# (import ross prints a CoolProp/REFPROP banner on stdout; only the exit code counts.)
_CHECK_CODE = (
    "import ross, plotly\n"
    f"assert ross.__version__ == {ROSS_VERSION!r}, ross.__version__\n"
    "assert int(plotly.__version__.split('.')[0]) < 6, plotly.__version__\n"
)
_PIP_LINE_PREFIXES = ("Collecting", "Installing", "Successfully", "ERROR")
_TAIL_LINES = 30


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[ross-env] {msg}", file=sys.stderr, flush=True)


def _venv_python(venv_dir: Path) -> Path:
    if os.name == "nt":
        return venv_dir / "Scripts" / "python.exe"
    return venv_dir / "bin" / "python"


def _imports_ross(python: Path) -> bool:
    if not python.exists():
        return False
    try:
        proc = subprocess.run(
            [str(python), "-c", _CHECK_CODE],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=300,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


@contextlib.contextmanager
def _lock(venv_dir: Path):
    """Serialise concurrent installs into the same venv (POSIX; no-op elsewhere)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    # The lock lives in the temp dir, so nothing but the venv appears in the work tree.
    key = hashlib.sha256(str(venv_dir).encode()).hexdigest()[:16]
    lock_path = Path(tempfile.gettempdir()) / f"spiralwatch-ross-venv-{key}.lock"
    with open(lock_path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _pip_install(python: Path, venv_dir: Path, quiet: bool) -> None:
    cmd = [str(python), "-m", "pip", "install", "--progress-bar", "off",
           *ROSS_REQUIREMENTS]
    log_path = venv_dir / "pip-install.log"
    _log(f"pip install {' '.join(ROSS_REQUIREMENTS)} (several minutes, ~1.4 GB; "
         f"full log: {log_path})", quiet)
    tail: collections.deque[str] = collections.deque(maxlen=_TAIL_LINES)
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1", PYTHONUNBUFFERED="1")
    try:
        with open(log_path, "w", encoding="utf-8") as log:
            proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, errors="replace", env=env,
            )
            assert proc.stdout is not None
            for line in proc.stdout:
                log.write(line)
                line = line.rstrip()
                if line:
                    tail.append(line)
                if line.startswith(_PIP_LINE_PREFIXES):
                    _log(line if len(line) <= 200 else line[:197] + "...", quiet)
            rc = proc.wait()
    except OSError as exc:
        raise RuntimeError(f"could not run pip in the ROSS venv {venv_dir}: {exc}") from exc
    if rc != 0:
        raise RuntimeError(
            f"installing {' '.join(ROSS_REQUIREMENTS)} into {venv_dir} failed "
            f"(pip exit code {rc}); last pip output:\n" + "\n".join(tail)
        )


def ross_python(venv_dir: str | os.PathLike | None = None, quiet: bool = False) -> Path:
    """Path of a python interpreter that can ``import ross`` (ROSS 2.3.0, plotly<6).

    The venv at ``venv_dir`` (default ``benchmarks/.ross-venv`` next to this file)
    is created and filled on first use; later calls only check that ROSS imports.
    Raises RuntimeError if the venv cannot be created or ROSS cannot be installed.
    """
    venv_dir = Path(venv_dir).expanduser().resolve() if venv_dir else DEFAULT_VENV_DIR
    python = _venv_python(venv_dir)
    if _imports_ross(python):
        return python
    with _lock(venv_dir):
        if _imports_ross(python):  # another process finished it while we waited
            return python
        if not python.exists():
            _log(f"creating virtual environment {venv_dir}", quiet)
            cmd = [sys.executable, "-m", "venv"]
            if venv_dir.exists():
                cmd.append("--clear")  # a broken leftover without an interpreter
            proc = subprocess.run(
                [*cmd, str(venv_dir)], stdin=subprocess.DEVNULL,
                capture_output=True, text=True, errors="replace",
            )
            if proc.returncode != 0 or not python.exists():
                out = (proc.stdout + proc.stderr).strip().splitlines()[-_TAIL_LINES:]
                raise RuntimeError(
                    f"could not create the ROSS venv {venv_dir} with "
                    f"{sys.executable} -m venv:\n" + "\n".join(out)
                )
        else:
            _log(f"ROSS {ROSS_VERSION} does not import in {venv_dir}; (re)installing", quiet)
        _pip_install(python, venv_dir, quiet)
        if not _imports_ross(python):
            proc = subprocess.run(
                [str(python), "-c", _CHECK_CODE], stdin=subprocess.DEVNULL,
                capture_output=True, text=True, errors="replace",
            )
            err = proc.stderr.strip().splitlines()[-_TAIL_LINES:]
            raise RuntimeError(
                f"pip installed {' '.join(ROSS_REQUIREMENTS)} into {venv_dir}, "
                "but `import ross` still fails:\n" + "\n".join(err)
            )
        _log(f"ROSS {ROSS_VERSION} ready: {python}", quiet)
    return python


def _tail(text: str, n: int = _TAIL_LINES) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


def _parse_json_object(stdout: str) -> dict:
    text = stdout.strip()
    try:
        obj = json.loads(text)
    except json.JSONDecodeError:
        obj = None
        # Tolerate stray lines printed before the result: take the last JSON line.
        for line in reversed(text.splitlines()):
            line = line.strip()
            if line.startswith("{"):
                try:
                    obj = json.loads(line)
                    break
                except json.JSONDecodeError:
                    continue
    if not isinstance(obj, dict):
        raise ValueError("no JSON object on stdout")
    return obj


def run_ross_worker(script, args, timeout: float = 1800, *,
                    venv_dir=None, quiet: bool = False) -> dict:
    """Run ``script`` with the ROSS interpreter and return the JSON object it prints.

    ``args`` are passed as command-line arguments (converted with ``str``).
    Raises RuntimeError (with the tail of the worker's stderr) if the worker
    fails, times out, or prints no JSON object on stdout.
    """
    python = ross_python(venv_dir=venv_dir, quiet=quiet)
    cmd = [str(python), str(script), *(str(a) for a in args)]
    try:
        proc = subprocess.run(
            cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True,
            errors="replace", timeout=timeout,
        )
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) \
            else (exc.stderr or "")
        raise RuntimeError(
            f"ROSS worker {script} timed out after {timeout} s; stderr tail:\n{_tail(err)}"
        ) from exc
    if proc.returncode != 0:
        raise RuntimeError(
            f"ROSS worker {script} exited with code {proc.returncode}; "
            f"stderr tail:\n{_tail(proc.stderr)}"
        )
    try:
        return _parse_json_object(proc.stdout)
    except ValueError as exc:
        raise RuntimeError(
            f"ROSS worker {script} printed no JSON object on stdout "
            f"(stdout tail:\n{_tail(proc.stdout, 5)}\n); stderr tail:\n{_tail(proc.stderr)}"
        ) from exc
