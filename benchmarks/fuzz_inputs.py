"""Fuzz every command with generated bad inputs (issue 14).

Generates machine files, ROSS files, matrix files, CSV and MCAP recordings, what-if
files, scenario files, daemon configurations and command-line options that are broken
in many ways (wrong types, huge, negative, non-finite values, deep nesting, cut or
flipped bytes, binary garbage, missing columns, unterminated quotes, 200 KiB fields),
then runs each through the real entry point ``monitor.cli.main`` in a forked worker
with an address-space limit (``resource.setrlimit(RLIMIT_AS)``), a CPU-time limit and
a wall-clock timeout. It counts:

- traceback: a Python traceback on stderr, or an exception escaping ``main``;
- hang: the wall-clock timeout expired (the worker is killed);
- crash: a signal (segfault, the memory or CPU limit), MemoryError, or an exit code
  other than 0, 1, 2 (and 130);
- unclear: exit 2 without the one-line ``spiralwatch: error: ...`` message.

All must be 0. Run: ``python benchmarks/fuzz_inputs.py [--cases 1000] [--jobs 2]
[--seed 0] [--mem-mb 3000] [--timeout 60]``. Prints the counts and, for every failure,
the command and the last lines of stderr. Exit status 1 when any count is not 0.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import resource
import select
import shutil
import signal
import sys
import tempfile
import time
import traceback
from multiprocessing import Pool
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402

from machinegen import machine_toml, random_params  # noqa: E402

BAD_VALUES = ["-1", "0", "1e300", "-1e300", "nan", "inf", "-inf", '"x"', "[]", "[[1, 2], [3]]", "{a = 1}",
              "true", "1e-300", "99999999999999999999999999", "100000000", "1e-7", "-0.0", '""',
              '"' + "a" * 2000 + '"', "[" * 60 + "]" * 60, "1e15"]
BAD_CELLS = ["", "-1", "nan", "inf", "-inf", "1e300", "-1e300", "1e-300", "abc", "9999-12-31T23:59:59",
             "0001-01-01T00:00:00", "2021-13-45", "1e20", "-5", "360", "720", "-0.0", "\x00", "\u00e9\u00e9",
             "1,5", '"unterminated', "x" * 200_000, "99999999999999999999999999999999"]


# --------------------------------------------------------------------------- mutations


def mutate_text(rng: random.Random, text: str, values=BAD_VALUES) -> str:
    lines = text.splitlines()
    if not lines:
        return text
    op = rng.randrange(10)
    i = rng.randrange(len(lines))
    if op <= 2:  # a value replaced
        cand = [k for k, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
        if cand:
            i = rng.choice(cand)
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {rng.choice(values)}"
    elif op == 3:
        del lines[i]
    elif op == 4:
        lines.insert(i, lines[rng.randrange(len(lines))])
    elif op == 5:
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 6:
        return text[: rng.randrange(len(text) + 1)]
    elif op == 7:
        raw = bytearray(text.encode())
        for _ in range(rng.randint(1, 20)):
            raw[rng.randrange(len(raw))] = rng.randrange(256)
        return raw.decode("latin-1")
    elif op == 8:
        lines.insert(i, "deep = " + "[" * rng.choice([40, 1000, 100000]) + "]" * 3)
    else:
        lines[i] = lines[i].replace("=", "_x =", 1)
    return "\n".join(lines) + "\n"


def mutate_csv(rng: random.Random, text: str) -> str:
    lines = text.splitlines()
    op = rng.randrange(9)
    i = rng.randrange(1, len(lines)) if len(lines) > 1 else 0
    if op <= 3:
        for _ in range(rng.randint(1, 5)):
            k = rng.randrange(1, len(lines)) if len(lines) > 1 else 0
            cells = lines[k].split(",")
            cells[rng.randrange(len(cells))] = rng.choice(BAD_CELLS)
            lines[k] = ",".join(cells)
    elif op == 4:  # header
        cells = lines[0].split(",")
        j = rng.randrange(len(cells))
        cells[j] = rng.choice(["", "x", cells[rng.randrange(len(cells))], "amplitude", "phase", "time", "probe"])
        lines[0] = ",".join(cells)
    elif op == 5:
        return text[: rng.randrange(len(text) + 1)]
    elif op == 6:
        lines.insert(i, rng.choice(['"', "a,b,c,d,e,f,g,h,i,j,k,l", "\x00\x01\x02", "#comment", ",,,,,,"]))
    elif op == 7:
        lines = [ln.replace(",", rng.choice([";", "\t", "|"])) for ln in lines]
    else:
        lines[i] = lines[i] + ',"' + "y" * rng.choice([10, 140_000])
    return "\n".join(lines) + rng.choice(["\n", "\r\n", ""])


def mutate_bytes(rng: random.Random, raw: bytes) -> bytes:
    b = bytearray(raw)
    op = rng.randrange(4)
    if op == 0:
        return bytes(b[: rng.randrange(len(b) + 1)])
    if op == 1:
        for _ in range(rng.randint(1, 50)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b)
    if op == 2:
        return bytes(b) + os.urandom(rng.randint(1, 5000))
    start = rng.randrange(len(b))
    return bytes(b[:start]) + os.urandom(rng.randint(1, 200)) + bytes(b[start + 200:])


def crafted_mcap(rng: random.Random, path: Path, base_samples) -> None:
    """A valid MCAP container whose /vibration/1x messages carry bad JSON values."""
    from mcap.writer import Writer

    from monitor.io.records import TOPIC_VECTORS
    from monitor.io.schemas import BUILTIN_SCHEMAS, MESSAGE_ENCODING, SCHEMA_ENCODING

    bad = [1e300, -1e300, float("inf"), float("nan"), 10 ** 400, -(10 ** 30), "x", None, [], {}, True, -1, 1e20]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        name, schema = BUILTIN_SCHEMAS[TOPIC_VECTORS]
        sid = w.register_schema(name=name, encoding=SCHEMA_ENCODING, data=json.dumps(schema).encode())
        cid = w.register_channel(topic=TOPIC_VECTORS, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        for k, s in enumerate(base_samples):
            d = {"version": 1, "t_s": s[0], "probe": s[1], "amplitude_um_pp": s[2], "phase_lag_deg": s[3],
                 "speed_rpm": s[4], "quality": s[5]}
            if rng.random() < 0.2:
                d[rng.choice(list(d))] = rng.choice(bad)
            data = json.dumps(d).encode()
            if rng.random() < 0.03:
                data = b'{"a": ' + b"[" * rng.choice([1000, 100000]) + b"]" * 3 + b"}"
            w.add_message(channel_id=cid, log_time=int(1.6e18) + k, publish_time=int(1.6e18) + k, data=data)
        w.finish()


# --------------------------------------------------------------------------- cases


def build_cases(n: int, seed: int, work: Path) -> list[tuple[str, list[str]]]:
    """(kind, argv) pairs; the files they name are written under ``work``."""
    from monitor.io.csvfile import read_csv, write_csv
    from monitor.io.mcapfile import _sample_tuples, write_mcap

    rng = random.Random(seed)
    machines = [(ROOT / "model" / "machines" / f"{m}.toml").read_text() for m in ("tg450", "tg1180", "demo_sr")]
    machines += [machine_toml(random_params(np.random.default_rng(seed + k))) for k in range(3)]
    ross = [(ROOT / "tests" / "data" / f"{m}.ross.toml").read_text() for m in ("two_disk", "overhung_sr")]
    small_csv = "\n".join((ROOT / "recordings" / "paper_test_3600rpm.csv").read_text().splitlines()[:121]) + "\n"
    (work / "small.csv").write_text(small_csv)
    rec = read_csv(work / "small.csv")
    write_mcap(work / "small.mcap", rec.samples, metadata=rec.metadata)
    write_csv(work / "wide.csv", rec, layout="wide")
    wide_csv = (work / "wide.csv").read_text()
    mcap_raw = (work / "small.mcap").read_bytes()
    samples = _sample_tuples(rec.samples)
    with np.load(ROOT / "tests" / "data" / "two_disk.matrices.npz") as d:
        npz = {k: d[k] for k in d.files}
    docs = {"daemon": (ROOT / "docs" / "daemon.md").read_text(), "whatif": (ROOT / "docs" / "diagnosis.md").read_text()}

    def block(text, first):
        i = text.index(first)
        return text[i: text.index("```", i)]

    daemon_cfg = block(docs["daemon"], "[daemon]").replace('"state"', f'"{work / "state"}"')
    whatif = block(docs["whatif"], 'name = "tilting-pad')
    scenario = (ROOT / "recordings" / "paper_test_3600rpm.toml").read_text().replace('"330 min"', '"20 min"')

    cases = []
    k = 0

    def new(name, content):
        nonlocal k
        k += 1
        p = work / f"{k:05d}_{name}"
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content, encoding="utf-8", errors="surrogateescape")
        return str(p)

    def quota(frac):
        return max(1, int(n * frac))

    for j in range(quota(0.28)):  # machine files
        f = new("m.toml", mutate_text(rng, rng.choice(machines)))
        cmd = rng.choice([["model", "info", f]] * 3 + [["model", "eig", f, "--speeds", "3000"],
                                                       ["model", "campbell", f, "--speeds", "0:3000:3", "--modes", "4"],
                                                       ["model", "chart", f, "--speeds", "1000:3000:2"]])
        cases.append(("machine toml", cmd))
    for j in range(quota(0.08)):  # ROSS files
        f = new("r.ross.toml", mutate_text(rng, rng.choice(ross)))
        cases.append(("ross toml", rng.choice([["model", "info", f], ["model", "eig", f, "--speeds", "3000"]])))
    for j in range(quota(0.08)):  # matrix files
        arrays = dict(npz)
        key = rng.choice(list(arrays))
        op = rng.randrange(8)
        if op == 0:
            arrays.pop(key)
        elif op == 1:
            arrays[key] = np.array([object(), 1], dtype=object)
        elif op == 2:
            arrays[key] = np.asarray(arrays[key]).astype(str)
        elif op == 3:
            arrays[key] = np.zeros((0,))
        elif op == 4:
            arrays[key] = np.full(np.shape(arrays[key]), rng.choice([np.nan, np.inf, 1e300, -1.0]))
        elif op == 5:
            arrays[key] = np.ones((3, 5))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        raw = buf.getvalue()
        if op == 6:
            raw = mutate_bytes(rng, raw)
        elif op == 7:
            b2 = io.BytesIO()
            np.save(b2, np.eye(4))
            raw = rng.choice([b"", b2.getvalue(), b"PK\x03\x04" + os.urandom(100)])
        f = new("x.npz", raw)
        cases.append(("npz", rng.choice([["model", "info", f], ["model", "eig", f, "--speeds", "3000"]])))
    for j in range(quota(0.25)):  # CSV recordings
        f = new("r.csv", mutate_csv(rng, rng.choice([small_csv, wide_csv])))
        out = str(work / f"{k:05d}_out")
        cmd = rng.choice([["convert", f, out + ".mcap"]] * 4 + [["convert", f, out + ".csv", "--layout", "wide"]] * 2
                         + [["replay", f, "--machine", "tg450", "--no-rrd", "--no-diagnosis", "--out", out],
                            ["diagnose", f, "--machine", "tg450"]])
        cases.append(("csv", cmd))
    for j in range(quota(0.12)):  # MCAP recordings
        if rng.random() < 0.5:
            f = new("r.mcap", mutate_bytes(rng, mcap_raw))
        else:
            k += 1
            f = str(work / f"{k:05d}_crafted.mcap")
            crafted_mcap(rng, Path(f), samples)
        out = str(work / f"{k:05d}_out")
        cmd = rng.choice([["convert", f, out + ".csv"]] * 3 + [["recover", f, "-o", out + ".mcap"]] * 2
                         + [["replay", f, "--machine", "tg450", "--no-rrd", "--no-diagnosis", "--out", out],
                            ["diagnose", f, "--machine", "tg450"]])
        cases.append(("mcap", cmd))
    for j in range(quota(0.04)):  # what-if files
        f = new("w.toml", mutate_text(rng, whatif) if rng.random() < 0.8 else os.urandom(500))
        cases.append(("whatif", ["diagnose", str(work / "small.mcap"), "--machine", "tg450", "--whatif", f]))
    for j in range(quota(0.05)):  # scenario files (the paper test cut to 20 min)
        f = new("s.toml", mutate_text(rng, scenario))
        cases.append(("scenario", ["simulate", f, "-o", str(work / f"{k:05d}_sim.mcap")]))
    for j in range(quota(0.05)):  # daemon configurations
        f = new("d.toml", mutate_text(rng, daemon_cfg))
        cases.append(("daemon config", ["daemon", "--config", f, "--check"]))
    options = [
        ["model", "campbell", "tg450", "--modes", "1000000"], ["model", "campbell", "tg450", "--modes", "-3"],
        ["model", "campbell", "tg450", "--speeds", "0:1e300:3"], ["model", "campbell", "tg450", "--speeds", "nan:1:2"],
        ["model", "eig", "tg450", "--speeds", "1e300"], ["model", "eig", "tg450", "--speeds", "-5"],
        ["model", "eig", "tg450", "--h", "1e300"], ["model", "eig", "tg450", "--h", "nan"],
        ["model", "chart", "tg450", "--workers", "100000"], ["model", "chart", "tg450", "--h-max", "inf"],
        ["model", "chart", "tg450", "--speeds", "0:3000:100000000"], ["model", "info", "/dev/zero"],
        ["model", "info", "/"], ["model", "info", ""], ["model", "info", "x" * 5000],
        ["diagnose", str(work / "small.mcap"), "--machine", "tg450", "--whatif", "/bin/ls"],
        ["diagnose", str(work / "small.mcap"), "--machine", "tg450", "--min-segment", "-1"],
        ["diagnose", str(work / "small.mcap"), "--machine", "tg450", "--max-period", "1e300"],
        ["diagnose", str(work / "small.mcap"), "--machine", "/bin/ls"],
        ["replay", str(work / "small.mcap"), "--no-rrd", "--speed", "x1e300", "--out", str(work / "o1")],
        ["replay", str(work / "small.mcap"), "--no-rrd", "--estimate-every", "1e-300", "--out", str(work / "o2")],
        ["replay", str(work / "small.mcap"), "--no-rrd", "--estimate-every", "nan", "--out", str(work / "o3")],
        ["convert", str(work / "small.csv"), "/nonexistent/dir/x.mcap"], ["convert", "/", str(work / "o.mcap")],
        ["convert", str(work / "small.csv"), str(work / "small.csv")], ["recover", "/dev/null", "-o", str(work / "r.mcap")],
        ["report", str(work / "small.mcap"), "--machine", "tg450", "-o", str(work / "r.html"), "--campbell-points", "1000000"],
        ["simulate", "/dev/zero", "-o", str(work / "s.mcap")], ["daemon", "--config", "/dev/zero", "--check"],
    ]
    while len(cases) < n:
        cases.append(("options", rng.choice(options)))
    return cases


# --------------------------------------------------------------------------- running


def run_case(argv, mem_mb, timeout_s):
    """Fork, limit, run ``main(argv)``; (verdict, exit code, stderr tail)."""
    from monitor.cli import main

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(r)
            resource.setrlimit(resource.RLIMIT_AS, (mem_mb << 20, mem_mb << 20))
            resource.setrlimit(resource.RLIMIT_CPU, (int(timeout_s) + 5, int(timeout_s) + 10))
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 0), os.dup2(devnull, 1), os.dup2(w, 2)
            sys.stdout = open(1, "w", closefd=False)
            sys.stderr = open(2, "w", closefd=False)
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
            except MemoryError:
                sys.stderr.write("MemoryError\n")
                code = 98
            except BaseException:
                traceback.print_exc()
                code = 99
            sys.stdout.flush(), sys.stderr.flush()
            os._exit(int(code or 0) & 0xFF)
        except BaseException:
            os._exit(97)
    os.close(w)
    buf = bytearray()
    deadline = time.monotonic() + timeout_s
    status = None
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            os.close(r)
            return "hang", None, buf[-600:].decode(errors="replace")
        ready, _, _ = select.select([r], [], [], min(left, 0.5))
        if ready:
            chunk = os.read(r, 65536)
            if chunk:
                buf += chunk
                del buf[:-20000]
                continue
        done, status = os.waitpid(pid, os.WNOHANG)
        if done and not ready:
            break
        if done:
            break
    while True:  # drain what is left
        chunk = os.read(r, 65536)
        if not chunk:
            break
        buf += chunk
        del buf[:-20000]
    os.close(r)
    err = buf.decode(errors="replace")
    if os.WIFSIGNALED(status):
        return "crash", -os.WTERMSIG(status), err[-600:]
    code = os.WEXITSTATUS(status)
    if "Traceback (most recent call last)" in err or code == 99:
        return ("crash" if "MemoryError" in err else "traceback"), code, err[-1500:]
    if code not in (0, 1, 2, 130):
        return "crash", code, err[-600:]
    if code == 2:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if not lines or not any(ln.startswith("spiralwatch") and "error:" in ln for ln in lines):
            return "unclear", code, err[-600:]
    return "ok", code, ""


def _work(job):
    i, kind, argv, mem_mb, timeout_s = job
    t0 = time.monotonic()
    verdict, code, tail = run_case(argv, mem_mb, timeout_s)
    return i, kind, argv, verdict, code, tail, time.monotonic() - t0


def _init():
    import monitor.cli  # noqa: F401  (imported once per worker, before the forks)
    import monitor.cli.model_cmd  # noqa: F401


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mem-mb", type=int, default=3000)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--keep", action="store_true", help="keep the generated inputs (printed directory)")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="spiralwatch-fuzz-"))
    t0 = time.monotonic()
    cases = build_cases(args.cases, args.seed, work)
    jobs = [(i, kind, a, args.mem_mb, args.timeout) for i, (kind, a) in enumerate(cases)]
    counts = {"ok": 0, "traceback": 0, "hang": 0, "crash": 0, "unclear": 0}
    by_kind: dict[str, dict[str, int]] = {}
    exit_codes: dict[int, int] = {}
    failures = []
    with Pool(args.jobs, initializer=_init) as pool:
        for done, (i, kind, a, verdict, code, tail, dt) in enumerate(pool.imap_unordered(_work, jobs), 1):
            counts[verdict] += 1
            by_kind.setdefault(kind, {}).setdefault(verdict, 0)
            by_kind[kind][verdict] += 1
            if code is not None:
                exit_codes[code] = exit_codes.get(code, 0) + 1
            if verdict != "ok":
                failures.append((kind, a, verdict, code, tail))
                print(f"[{verdict}] {kind}: spiralwatch {' '.join(x[:80] for x in a)} (exit {code})\n    "
                      + "\n    ".join(tail.strip().splitlines()[-6:]), flush=True)
            if done % 100 == 0:
                print(f"... {done}/{len(jobs)} cases, {time.monotonic() - t0:.0f} s", flush=True)
    print(f"\n{len(jobs)} bad inputs in {time.monotonic() - t0:.0f} s (jobs={args.jobs}, seed={args.seed}, "
          f"limits {args.mem_mb} MB, {args.timeout:g} s)")
    for kind, c in sorted(by_kind.items()):
        print(f"  {kind:14s} " + ", ".join(f"{v} {k}" for k, v in sorted(c.items())))
    print("  exit codes: " + ", ".join(f"{c}: {v}" for c, v in sorted(exit_codes.items())))
    print(f"tracebacks: {counts['traceback']}  hangs: {counts['hang']}  crashes: {counts['crash']}  "
          f"unclear errors: {counts['unclear']}")
    if args.keep:
        print(f"inputs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
