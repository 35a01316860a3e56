"""The daemon's configuration (TOML): dataclasses, validation with messages naming the key and the file, and loading (docs/daemon.md)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from monitor.apps.daemon.adapter import DEFAULT_TRACKER, TrackerAdapter
from model.tomlio import read_toml
from monitor.apps.daemon.errors import DaemonConfigError
from monitor.apps.publish import subject_token
from monitor.io.records import ProbeInfo
from spiralwatch_errors import SpiralwatchError

_REQUIRED = object()


@dataclass(frozen=True)
class Limits:
    """Input validation bounds and rate limits (``[limits]``)."""

    max_amplitude_um_pp: float = 10000.0
    max_speed_rpm: float = 100000.0
    max_future_s: float = 5.0  # a sample further ahead of the daemon's clock is "future"
    min_time_s: float = 946684800.0  # 2000-01-01: older sample times are "time out of range"
    max_line_bytes: int = 4096
    max_connections: int = 64
    connection_rate: float = 5000.0  # lines/s per TCP connection (0: unlimited)
    connection_burst: float = 20000.0
    machine_rate: float = 1000.0  # samples+events/s per machine (0: unlimited)
    machine_burst: float = 5000.0
    queue_batches: int = 1024
    reject_log_interval_s: float = 10.0
    reject_log_burst: int = 5
    time_alarm_rejects: int = 20  # this many time rejects of a machine ...
    time_alarm_window_s: float = 60.0  # ... within this window raise a "data quality" alarm
    restart_backoff_s: float = 1.0  # first delay before a failed source starts again (doubles, jittered)
    restart_backoff_max_s: float = 60.0


@dataclass(frozen=True)
class MachineConfig:
    """One ``[[machine]]``: name, machine file, the probes accepted, tracker options."""

    name: str
    machine_file: str | None
    probes: tuple
    probe_info: tuple  # ProbeInfo of the probes (machine-file geometry when known)
    tracker: dict
    tracker_class: str = DEFAULT_TRACKER
    slow_roll: dict = field(default_factory=dict)  # probe -> monitor.extract.slowroll.SlowRoll, subtracted


@dataclass(frozen=True)
class TcpConfig:
    host: str = "127.0.0.1"
    port: int = 7878
    idle_timeout_s: float = 300.0
    line_timeout_s: float = 30.0
    max_connections_per_peer: int = 16
    token: str | None = field(default=None, repr=False)  # from token_file / token_env; never shown
    tls_cert: Path | None = None
    tls_key: Path | None = None


@dataclass(frozen=True)
class OpcuaProbe:
    machine: str
    probe: str
    amplitude: str
    phase: str
    speed: str | None = None
    speed_rpm: float | None = None  # fixed speed when there is no speed node


@dataclass(frozen=True)
class OpcuaConfig:
    url: str
    probes: tuple  # of OpcuaProbe
    publishing_interval_ms: float = 100.0
    pair_tolerance_s: float = 0.0
    pair_timeout_s: float = 10.0
    reconnect_s: float = 5.0
    timeout_s: float = 4.0
    queue_size: int = 100  # monitored-item queue: updates kept between two publishes
    reconnect_max_s: float = 60.0
    security_policy: str = "None"  # None | Basic256Sha256 | Aes128Sha256RsaOaep | Aes256Sha256RsaPss
    security_mode: str = "None"  # None | Sign | SignAndEncrypt
    application_uri: str = "urn:spiralwatch:daemon"
    certificate: Path | None = None
    private_key: Path | None = None
    server_certificate: Path | None = None
    username: str | None = None
    password: str | None = field(default=None, repr=False)  # from password_file / password_env


@dataclass(frozen=True)
class TailConfig:
    path: Path
    machine: str
    format: str = "auto"  # "csv" or "mcap" (auto: by extension)
    poll_interval_s: float = 0.5
    start: str = "beginning"  # or "end"
    speed_rpm: float | None = None  # CSV without a speed column
    max_read_bytes: int = 4 << 20


@dataclass(frozen=True)
class NatsConfig:
    """``[sources.nats]``: a durable JetStream pull consumer per machine (docs/daemon.md)."""

    url: str = "nats://127.0.0.1:4222"
    stream: str = "SPIRALWATCH"
    site: str = "*"  # subject token of the site; "*": any site
    consumer_prefix: str = "spiralwatch"  # durable consumer of a machine: <prefix>_<machine token>
    create_stream: bool = True  # create the stream on spiralwatch.> when it is missing
    batch: int = 256  # messages per fetch
    fetch_timeout_s: float = 1.0
    ack_wait_s: float = 30.0
    max_ack_pending: int = 20000
    max_in_flight: int = 5000  # messages fetched and not yet processed (all machines)
    connect_timeout_s: float = 3.0
    publish_results: bool = False  # estimates, states, alarms to spiralwatch.<site>.<machine>.results.<kind>
    results_interval_s: float = 1.0  # at most one estimate per machine per interval
    claim_machines: bool = True  # claim each owned machine in a KV bucket; refuse one another daemon holds
    claims_bucket: str = "spiralwatch_claims"
    claim_ttl_s: float = 15.0  # a claim not renewed (every ttl/3) lapses after this


@dataclass(frozen=True)
class McapConfig:
    dir: Path
    compression: str = "zstd"
    chunk_size: int = 256 << 10
    roll_size_mb: float = 64.0
    roll_interval_s: float = 3600.0
    fsync: bool = False
    recover_on_start: bool = True


@dataclass(frozen=True)
class RerunConfig:
    url: str
    application_id: str = "spiralwatch"
    interval_s: float = 0.5


@dataclass(frozen=True)
class HttpConfig:
    host: str = "127.0.0.1"
    port: int = 9108
    token: str | None = field(default=None, repr=False)  # bearer token; never shown


@dataclass(frozen=True)
class DaemonConfig:
    """The whole daemon configuration (:func:`load_config`)."""

    source: str
    machines: tuple
    checkpoint_dir: Path
    checkpoint_interval_s: float = 30.0
    flush_interval_s: float = 1.0
    replay_on_start: bool = True
    log_level: str = "info"
    limits: Limits = field(default_factory=Limits)
    tcp: TcpConfig | None = None
    opcua: tuple = ()
    tail: tuple = ()
    nats: NatsConfig | None = None
    mcap: McapConfig | None = None
    rerun: RerunConfig | None = None
    alarms_path: Path | None = None
    http: HttpConfig | None = None
    partition: tuple | None = None  # (i, n): this daemon owns the machines with partition_of(name, n) == i
    fleet_machines: int = 0  # [[machine]] tables in the file (machines owned: len(machines))
    adopt_from: tuple = ()  # glob patterns of other daemons' checkpoint dirs (a machine that moved partition)

    def machine(self, name: str) -> MachineConfig:
        for m in self.machines:
            if m.name == name:
                return m
        raise KeyError(name)


def partition_of(name: str, n: int) -> int:
    """The partition (0 .. n-1) of a machine: a stable hash of its name (SHA-256, the same
    in every process and release; Python's ``hash`` is salted per process)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "big") % int(n)


_PARTITION = re.compile(r"^\s*(\d+)\s*(?:of|/)\s*(\d+)\s*$")


def parse_partition(text: str, where: str) -> tuple[int, int]:
    """``"i of N"`` (or ``"i/N"``) -> (i, N) with 0 <= i < N."""
    m = _PARTITION.match(text) if isinstance(text, str) else None
    if m is None:
        _fail(where, f"partition = {text!r} must be \"i of N\" (0 <= i < N), e.g. \"0 of 2\"")
    i, n = int(m.group(1)), int(m.group(2))
    if not 0 <= i < n:
        _fail(where, f"partition = {text!r}: need 0 <= i < N")
    return i, n


def _fail(where: str, msg: str):
    raise DaemonConfigError(f"{where}: {msg}")


def _check_keys(d, where: str, known):
    if not isinstance(d, dict):
        _fail(where, f"must be a table, not {type(d).__name__}")
    unknown = sorted(set(d) - set(known))
    if unknown:
        _fail(where, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")


def _get(d, key, where, kind, default=_REQUIRED, *, lo=None, gt=None, choices=None):
    if key not in d:
        if default is _REQUIRED:
            _fail(where, f"missing required key {key!r}")
        return default
    v = d[key]
    what = f"{key} = {v!r}"
    if kind == "str":
        if not isinstance(v, str) or not v.strip():
            _fail(where, f"{what} must be a non-empty string")
        if choices is not None and v not in choices:
            _fail(where, f"{what} must be one of {', '.join(repr(c) for c in choices)}")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            _fail(where, f"{what} must be true or false")
        return v
    if kind in ("float", "int"):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind == "int" and not isinstance(v, int)):
            _fail(where, f"{what} must be {'a whole number' if kind == 'int' else 'a number'}")
        if not math.isfinite(v):
            _fail(where, f"{what} must be finite")
        if lo is not None and v < lo:
            _fail(where, f"{what} must be >= {lo:g}")
        if gt is not None and not v > gt:
            _fail(where, f"{what} must be > {gt:g}")
        return float(v) if kind == "float" else int(v)
    if kind == "strlist":
        if not isinstance(v, list) or not v or any(not isinstance(s, str) or not s.strip() for s in v):
            _fail(where, f"{what} must be a non-empty list of non-empty strings")
        dup = sorted({s for s in v if v.count(s) > 1})
        if dup:
            _fail(where, f"{key}: {dup[0]!r} listed twice")
        return tuple(v)
    if kind == "table":
        if not isinstance(v, dict):
            _fail(where, f"{key} must be a table")
        return v
    if kind == "tables":
        if isinstance(v, dict):
            v = [v]
        if not isinstance(v, list) or any(not isinstance(x, dict) for x in v):
            _fail(where, f"{key} must be an array of tables ([[{key}]])")
        return v
    raise AssertionError(kind)  # pragma: no cover - programming error


def _resolve(base: Path, text: str) -> Path:
    p = Path(os.path.expanduser(text))
    return p if p.is_absolute() else (base / p)


def _port(d, where, default):
    p = _get(d, "port", where, "int", default, lo=0)
    if p > 65535:
        _fail(where, f"port = {p} must be <= 65535 (0: any free port)")
    return p


def _host(d, where):
    h = _get(d, "host", where, "str", "127.0.0.1")
    return h


def _existing(base: Path, text: str, where: str, key: str) -> Path:
    p = _resolve(base, text)
    if not p.is_file():
        _fail(where, f"{key} = {text!r}: no such file ({p})")
    return p


def _secret(d, where: str, base: Path, what: str) -> str | None:
    """A secret from ``<what>_file`` (its first line) or ``<what>_env`` (an environment
    variable); None when neither is given. Errors name the file or variable, never the value."""
    fk, ek = f"{what}_file", f"{what}_env"
    f = _get(d, fk, where, "str", None)
    e = _get(d, ek, where, "str", None)
    if f is not None and e is not None:
        _fail(where, f"give {fk} or {ek}, not both")
    if f is not None:
        p = _resolve(base, f)
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as err:
            _fail(where, f"{fk} = {f!r}: cannot read it ({getattr(err, 'strerror', None) or type(err).__name__})")
        v = lines[0].strip() if lines else ""
        if not v:
            _fail(where, f"{fk} = {f!r}: the file is empty")
        return v
    if e is not None:
        v = os.environ.get(e, "").strip()
        if not v:
            _fail(where, f"{ek} = {e!r}: the environment variable is not set or empty")
        return v
    return None


_POLICIES = ("None", "Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss")


def _opcua_security(o, w, base: Path) -> dict:
    policy = _get(o, "security_policy", w, "str", "None", choices=_POLICIES)
    mode = _get(o, "security_mode", w, "str", "None" if policy == "None" else "SignAndEncrypt",
                choices=("None", "Sign", "SignAndEncrypt"))
    if (policy == "None") != (mode == "None"):
        _fail(w, f"security_policy = {policy!r} and security_mode = {mode!r}: both None, or neither")
    files = {k: _get(o, k, w, "str", None) for k in ("certificate", "private_key", "server_certificate")}
    if policy != "None" and (files["certificate"] is None or files["private_key"] is None):
        _fail(w, f"security_policy = {policy!r} needs the client's certificate and private_key")
    out = {k: None if v is None else _existing(base, v, w, k) for k, v in files.items()}
    user = _get(o, "username", w, "str", None)
    pw = _secret(o, w, base, "password")
    if pw is not None and user is None:
        _fail(w, "a password without a username")
    return {"security_policy": policy, "security_mode": mode, "username": user, "password": pw,
            "application_uri": _get(o, "application_uri", w, "str", "urn:spiralwatch:daemon"), **out}


def _machine_probes(spec: str, base: Path, where: str):
    """(name, ProbeInfo tuple) of a machine file (shipped name or path)."""
    import model

    cand = _resolve(base, spec)
    target = str(cand) if cand.exists() else spec
    try:
        system = model.load_machine(target)
    except SpiralwatchError as err:
        _fail(where, f"machine_file = {spec!r}: {err}")
    except OSError as err:
        _fail(where, f"machine_file = {spec!r}: {err}")
    infos = tuple(ProbeInfo(p.name, z_m=float(p.z), angle_deg=float(p.angle_deg), kind=str(p.kind))
                  for p in system.probes)
    return system.name, infos


def _tracker_check(cls_path: str, options: dict, probes: tuple, where: str):
    try:
        TrackerAdapter.create(cls_path, options, probes)
    except DaemonConfigError:
        raise
    except (SpiralwatchError, TypeError, ValueError) as err:
        _fail(where, f"tracker options rejected by {cls_path}: {err}")


def _parse_machine(d, i, base: Path, src: str):
    where = f"{src}, [[machine]] #{i + 1}"
    _check_keys(d, where, {"name", "machine_file", "probes", "tracker", "tracker_class", "slow_roll"})
    name = _get(d, "name", where, "str")
    where = f"{src}, [[machine]] #{i + 1} {name!r}"
    mfile = _get(d, "machine_file", where, "str", None)
    probes = _get(d, "probes", where, "strlist", None)
    infos = ()
    if mfile is not None:
        _mname, infos = _machine_probes(mfile, base, where)
        known = [p.name for p in infos]
        if probes is None:
            if not known:
                _fail(where, f"machine_file {mfile!r} declares no probes; list them in probes = [...]")
            probes = tuple(known)
        else:
            bad = [p for p in probes if p not in known]
            if bad:
                _fail(where, f"probe {bad[0]!r} is not a probe of {mfile!r} (its probes: {', '.join(known) or 'none'})")
            infos = tuple(p for p in infos if p.name in probes)
    elif probes is None:
        _fail(where, "give machine_file (shipped name or path) or probes = [...]")
    if not infos:
        infos = tuple(ProbeInfo(p) for p in probes)
    tracker = dict(_get(d, "tracker", where, "table", {}))
    cls_path = _get(d, "tracker_class", where, "str", DEFAULT_TRACKER)
    _tracker_check(cls_path, tracker, probes, where + ", [machine.tracker]")
    slow = {}
    if "slow_roll" in d:
        from monitor.extract.slowroll import parse_slow_roll

        try:
            slow = parse_slow_roll(_get(d, "slow_roll", where, "str"))
        except SpiralwatchError as err:
            _fail(where, f"slow_roll: {err}")
        if set(slow) - set(probes):
            _fail(where, f"slow_roll: probe {sorted(set(slow) - set(probes))[0]!r} is not one of {', '.join(probes)}")
    return MachineConfig(name=name, machine_file=mfile, probes=tuple(probes), probe_info=infos, tracker=tracker,
                         tracker_class=cls_path, slow_roll=slow)


def parse_config(data: dict, *, base: Path | str = ".", source: str = "<config>",
                 partition: str | None = None) -> DaemonConfig:
    """A :class:`DaemonConfig` from the parsed TOML ``data``; relative paths are resolved
    against ``base`` (the directory of the config file). ``partition`` ("i of N")
    overrides ``[daemon] partition``. Raises DaemonConfigError."""
    base = Path(base)
    src = source
    _check_keys(data, src, {"daemon", "limits", "machine", "sources", "sinks"})
    dm = _get(data, "daemon", src, "table", {})
    w = f"{src}, [daemon]"
    _check_keys(dm, w, {"checkpoint_dir", "checkpoint_interval_s", "flush_interval_s", "replay_on_start",
                        "log_level", "partition", "owns", "adopt_from"})
    part_text = partition if partition is not None else _get(dm, "partition", w, "str", None)
    part = None if part_text is None else parse_partition(part_text, w if partition is None else "--partition")
    owns = _get(dm, "owns", w, "strlist", None)
    if part is not None and owns is not None:
        _fail(w, "give partition or owns, not both")

    def _path(b: Path, text: str) -> Path:  # "{partition}" in a path: this daemon's partition number
        return _resolve(b, text.replace("{partition}", str(part[0])) if part is not None else text)

    ck_text = _get(dm, "checkpoint_dir", w, "str", "state")
    ck_dir = _path(base, ck_text)
    # where a machine new to this daemon may have left its tracker state (docs/fleet.md): by
    # default the other partitions' directories of a "{partition}" checkpoint_dir
    adopt = _get(dm, "adopt_from", w, "strlist", None)
    if adopt is None:
        adopt = [ck_text.replace("{partition}", "*")] if "{partition}" in ck_text else []
    adopt_from = tuple(str(_resolve(base, g)) for g in adopt)
    ck_int = _get(dm, "checkpoint_interval_s", w, "float", 30.0, gt=0)
    fl_int = _get(dm, "flush_interval_s", w, "float", 1.0, gt=0)
    replay = _get(dm, "replay_on_start", w, "bool", True)
    level = _get(dm, "log_level", w, "str", "info", choices=("debug", "info", "warning", "error"))

    lm = _get(data, "limits", src, "table", {})
    w = f"{src}, [limits]"
    lfields = {f.name: f for f in dataclasses.fields(Limits)}
    _check_keys(lm, w, lfields)
    lim = {}
    for k, f in lfields.items():
        kind = "int" if f.type in ("int", int) else "float"
        lim[k] = _get(lm, k, w, kind, f.default, lo=0)
    for k in ("max_line_bytes", "max_connections", "queue_batches", "time_alarm_rejects"):
        if lim[k] < 1:
            _fail(w, f"{k} = {lim[k]} must be >= 1")
    for k in ("restart_backoff_s", "time_alarm_window_s"):
        if not lim[k] > 0:
            _fail(w, f"{k} = {lim[k]:g} must be > 0")
    limits = Limits(**lim)

    machines = [_parse_machine(m, i, base, src) for i, m in enumerate(_get(data, "machine", src, "tables", []))]
    if not machines:
        _fail(src, "no [[machine]]: a daemon watches at least one machine")
    names = [m.name for m in machines]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        _fail(src, f"machine {dup[0]!r} is declared twice ([[machine]] names must be unique)")
    safe = {}
    for n in names:
        other = safe.setdefault(safe_name(n), n)
        if other != n:
            _fail(src, f"machines {other!r} and {n!r} would share the recording directory {safe_name(n)!r}; "
                  "rename one (letters, digits, '_', '.', '-')")
    if owns is not None:
        bad = [n for n in owns if n not in names]
        if bad:
            _fail(w, f"owns: {bad[0]!r} is not a [[machine]] (known: {', '.join(names)})")

    srcs = _get(data, "sources", src, "table", {})
    _check_keys(srcs, f"{src}, [sources]", {"tcp", "opcua", "tail", "nats"})
    tcp = None
    if "tcp" in srcs:
        w = f"{src}, [sources.tcp]"
        t = _get(srcs, "tcp", f"{src}, [sources]", "table")
        _check_keys(t, w, {"host", "port", "idle_timeout_s", "line_timeout_s", "max_connections_per_peer",
                           "token_file", "token_env", "tls_cert", "tls_key"})
        cert = _get(t, "tls_cert", w, "str", None)
        key = _get(t, "tls_key", w, "str", None)
        if (cert is None) != (key is None):
            _fail(w, "give both tls_cert and tls_key (PEM files), or neither")
        tcp = TcpConfig(host=_host(t, w), port=_port(t, w, 7878),
                        idle_timeout_s=_get(t, "idle_timeout_s", w, "float", 300.0, gt=0),
                        line_timeout_s=_get(t, "line_timeout_s", w, "float", 30.0, gt=0),
                        max_connections_per_peer=_get(t, "max_connections_per_peer", w, "int", 16, lo=1),
                        token=_secret(t, w, base, "token"),
                        tls_cert=None if cert is None else _existing(base, cert, w, "tls_cert"),
                        tls_key=None if key is None else _existing(base, key, w, "tls_key"))
    opcua = []
    for i, o in enumerate(_get(srcs, "opcua", f"{src}, [sources]", "tables", [])):
        w = f"{src}, [[sources.opcua]] #{i + 1}"
        _check_keys(o, w, {"url", "publishing_interval_ms", "pair_tolerance_s", "pair_timeout_s", "reconnect_s",
                           "timeout_s", "queue_size", "probe", "reconnect_max_s", "security_policy", "security_mode",
                           "application_uri", "certificate", "private_key", "server_certificate", "username",
                           "password_file", "password_env"})
        url = _get(o, "url", w, "str")
        if not url.startswith("opc.tcp://"):
            _fail(w, f"url = {url!r} must start with opc.tcp://")
        plist = []
        for j, p in enumerate(_get(o, "probe", w, "tables")):
            wp = f"{w}, [[sources.opcua.probe]] #{j + 1}"
            _check_keys(p, wp, {"machine", "probe", "amplitude", "phase", "speed", "speed_rpm"})
            mname = _get(p, "machine", wp, "str")
            if mname not in names:
                _fail(wp, f"machine = {mname!r} is not a [[machine]] (known: {', '.join(names)})")
            pname = _get(p, "probe", wp, "str")
            mc = machines[names.index(mname)]
            if pname not in mc.probes:
                _fail(wp, f"probe = {pname!r} is not a probe of machine {mname!r} ({', '.join(mc.probes)})")
            speed = _get(p, "speed", wp, "str", None)
            srpm = _get(p, "speed_rpm", wp, "float", None, lo=0)
            if speed is None and srpm is None:
                _fail(wp, "give the speed node id (speed = \"ns=...\") or a fixed speed_rpm")
            plist.append(OpcuaProbe(mname, pname, _get(p, "amplitude", wp, "str"), _get(p, "phase", wp, "str"),
                                    speed, srpm))
        if not plist:
            _fail(w, "no [[sources.opcua.probe]]")
        opcua.append(OpcuaConfig(
            url=url, probes=tuple(plist),
            publishing_interval_ms=_get(o, "publishing_interval_ms", w, "float", 100.0, gt=0),
            pair_tolerance_s=_get(o, "pair_tolerance_s", w, "float", 0.0, lo=0),
            pair_timeout_s=_get(o, "pair_timeout_s", w, "float", 10.0, gt=0),
            reconnect_s=_get(o, "reconnect_s", w, "float", 5.0, gt=0),
            timeout_s=_get(o, "timeout_s", w, "float", 4.0, gt=0),
            queue_size=_get(o, "queue_size", w, "int", 100, lo=1),
            reconnect_max_s=_get(o, "reconnect_max_s", w, "float", 60.0, gt=0), **_opcua_security(o, w, base)))
    tails = []
    for i, t in enumerate(_get(srcs, "tail", f"{src}, [sources]", "tables", [])):
        w = f"{src}, [[sources.tail]] #{i + 1}"
        _check_keys(t, w, {"path", "machine", "format", "poll_interval_s", "start", "speed_rpm", "max_read_bytes"})
        mname = _get(t, "machine", w, "str")
        if mname not in names:
            _fail(w, f"machine = {mname!r} is not a [[machine]] (known: {', '.join(names)})")
        path = _path(base, _get(t, "path", w, "str"))
        fmt = _get(t, "format", w, "str", "auto", choices=("auto", "csv", "mcap"))
        if fmt == "auto":
            suf = path.suffix.lower()
            fmt = "mcap" if suf == ".mcap" else "csv" if suf in (".csv", ".txt", ".tsv") else None
            if fmt is None:
                _fail(w, f"path {str(path)!r}: cannot tell the format from {suf or 'no extension'!r}; "
                      "set format = \"csv\" or \"mcap\"")
        tails.append(TailConfig(path=path, machine=mname, format=fmt,
                                poll_interval_s=_get(t, "poll_interval_s", w, "float", 0.5, gt=0),
                                start=_get(t, "start", w, "str", "beginning", choices=("beginning", "end")),
                                speed_rpm=_get(t, "speed_rpm", w, "float", None, lo=0),
                                max_read_bytes=_get(t, "max_read_bytes", w, "int", 4 << 20, lo=4096)))
    nats = _parse_nats(srcs["nats"], f"{src}, [sources.nats]", names) if "nats" in srcs else None
    if tcp is None and not opcua and not tails and nats is None:
        _fail(src, "no source: configure [sources.tcp], [[sources.opcua]], [[sources.tail]] or [sources.nats]")
    fleet_machines = len(machines)
    if part is not None or owns is not None:  # this daemon's share; sources of the other machines are dropped
        machines = [m for m in machines if (m.name in owns if owns is not None
                                            else partition_of(m.name, part[1]) == part[0])]
        if not machines:
            _fail(f"{src}, [daemon]", f"partition {part[0]} of {part[1]} owns none of the {fleet_machines} "
                  "[[machine]] (the partition of a machine is a hash of its name: use fewer partitions, or owns)")
        mine = {m.name for m in machines}
        tails = [t for t in tails if t.machine in mine]
        opcua = [dataclasses.replace(o, probes=tuple(q for q in o.probes if q.machine in mine)) for o in opcua]
        opcua = [o for o in opcua if o.probes]

    sinks = _get(data, "sinks", src, "table", {})
    _check_keys(sinks, f"{src}, [sinks]", {"mcap", "rerun", "alarms", "http"})
    mcap = None
    if "mcap" in sinks:
        w = f"{src}, [sinks.mcap]"
        s = _get(sinks, "mcap", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"dir", "compression", "chunk_size", "roll_size_mb", "roll_interval_s", "fsync",
                           "recover_on_start"})
        mcap = McapConfig(dir=_path(base, _get(s, "dir", w, "str", "recordings")),
                          compression=_get(s, "compression", w, "str", "zstd", choices=("zstd", "lz4", "none")),
                          chunk_size=_get(s, "chunk_size", w, "int", 256 << 10, lo=1024),
                          roll_size_mb=_get(s, "roll_size_mb", w, "float", 64.0, gt=0),
                          roll_interval_s=_get(s, "roll_interval_s", w, "float", 3600.0, gt=0),
                          fsync=_get(s, "fsync", w, "bool", False),
                          recover_on_start=_get(s, "recover_on_start", w, "bool", True))
    rerun = None
    if "rerun" in sinks:
        w = f"{src}, [sinks.rerun]"
        s = _get(sinks, "rerun", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"url", "application_id", "interval_s"})
        url = _get(s, "url", w, "str")
        if not url.startswith(("rerun+http://", "rerun+https://", "rerun://")):
            _fail(w, f"url = {url!r}: use rerun+http://HOST:PORT/proxy")
        rerun = RerunConfig(url=url, application_id=_get(s, "application_id", w, "str", "spiralwatch"),
                            interval_s=_get(s, "interval_s", w, "float", 0.5, gt=0))
    alarms_path = None
    if "alarms" in sinks:
        w = f"{src}, [sinks.alarms]"
        s = _get(sinks, "alarms", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"path"})
        alarms_path = _path(base, _get(s, "path", w, "str", "alarms.jsonl"))
    http = None
    if "http" in sinks:
        w = f"{src}, [sinks.http]"
        s = _get(sinks, "http", f"{src}, [sinks]", "table")
        _check_keys(s, w, {"host", "port", "token_file", "token_env"})
        http = HttpConfig(host=_host(s, w), port=_port(s, w, 9108), token=_secret(s, w, base, "token"))
    return DaemonConfig(source=src, machines=tuple(machines), checkpoint_dir=ck_dir, checkpoint_interval_s=ck_int,
                        flush_interval_s=fl_int, replay_on_start=replay, log_level=level, limits=limits, tcp=tcp,
                        opcua=tuple(opcua), tail=tuple(tails), nats=nats, mcap=mcap, rerun=rerun,
                        alarms_path=alarms_path, http=http, partition=part, fleet_machines=fleet_machines,
                        adopt_from=adopt_from)


def _parse_nats(t, w: str, names) -> NatsConfig:
    keys = {f.name: f for f in dataclasses.fields(NatsConfig)}
    _check_keys(t, w, keys)
    kw = {}
    for k, f in keys.items():
        kind = {"str": "str", "bool": "bool", "int": "int"}.get(str(f.type), "float")
        kw[k] = _get(t, k, w, kind, f.default, **({"gt": 0} if kind in ("int", "float") else {}))
    if not kw["url"].startswith(("nats://", "tls://")):
        _fail(w, f"url = {kw['url']!r} must start with nats:// or tls://")
    if kw["site"] != "*" and not _TOKEN.match(kw["site"]):
        _fail(w, f"site = {kw['site']!r}: one subject token (letters, digits, '_', '-') or \"*\"")
    for k in ("stream", "consumer_prefix", "claims_bucket"):
        if not _TOKEN.match(kw[k]):
            _fail(w, f"{k} = {kw[k]!r}: letters, digits, '_' and '-' only")
    tokens = {}
    for n in names:  # a machine's subjects and consumer are named by its token
        other = tokens.setdefault(subject_token(n), n)
        if other != n:
            _fail(w, f"machines {other!r} and {n!r} have the same NATS subject token {subject_token(n)!r}; rename one")
    return NatsConfig(**kw)


_TOKEN = re.compile(r"^[A-Za-z0-9_-]+$")


def load_config(path, partition: str | None = None) -> DaemonConfig:
    """Read and check DAEMON.toml (docs/daemon.md); ``partition`` ("i of N") overrides
    ``[daemon] partition``."""
    path = Path(path)
    data = read_toml(path, "daemon configuration", DaemonConfigError)  # missing, huge, binary, nested: one error
    return parse_config(data, base=path.resolve().parent, source=str(path), partition=partition)


_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_name(name: str) -> str:
    """A file-name-safe form of a machine name."""
    s = _SAFE.sub("_", name).strip("._")
    return s or "machine"
