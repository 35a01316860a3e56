"""The daemon's outputs: rolling MCAP recordings per machine and the optional rerun sink."""

from __future__ import annotations

import math
import os
import re
import time
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace

from monitor.apps.daemon.config import MachineConfig, McapConfig, RerunConfig, safe_name
from monitor.io.mcapfile import McapSink
from monitor.io.records import Event, Metadata, Sample
from monitor.sinks.mcap import ResultLog


def _finite(obj):
    """JSON-safe copy: NaN and infinities become None (alarm lines stay strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    try:
        return _finite(float(obj))
    except (TypeError, ValueError):
        return str(obj)


class RollingMcap:
    """MCAP files of one machine, ``DIR/<machine>/<machine>_<UTC start>_<seq>.mcap``,
    chunked, flushed by the daemon, rolled by size or age.

    A file is created under a hidden temporary name, its header flushed, and then renamed,
    so every ``*.mcap`` in the directory starts with a complete MCAP header.
    """

    PATTERN = re.compile(r"_(\d{6})\.mcap$")

    def __init__(self, cfg: McapConfig, machine: MachineConfig, on_file=None):
        self.cfg = cfg
        self.machine = machine
        self.dir = cfg.dir / safe_name(machine.name)
        self.prefix = safe_name(machine.name)
        self.sink: McapSink | None = None
        self.path: Path | None = None
        self.opened_mono = 0.0
        self.n_messages = 0
        self.pending = 0  # samples written since the last flush
        self.durable = 0  # samples flushed to the operating system
        self.files = 0
        self.errors = 0
        self.on_file = on_file
        self.roll_bytes = int(cfg.roll_size_mb * (1 << 20))

    def files_on_disk(self) -> list[Path]:
        """The machine's MCAP files in creation order."""
        out = []
        if self.dir.is_dir():
            for p in self.dir.iterdir():
                m = self.PATTERN.search(p.name)
                if m and p.name.startswith(self.prefix + "_") and not p.name.startswith("."):
                    out.append((int(m.group(1)), p))
        return [p for _s, p in sorted(out)]

    def _next_seq(self) -> int:
        files = self.files_on_disk()
        if not files:
            return 1
        return int(self.PATTERN.search(files[-1].name).group(1)) + 1

    def open(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        for p in self.dir.glob(".*.tmp"):  # a kill between create and rename, or during a recovery
            try:
                p.unlink()
            except OSError:
                pass
        seq = self._next_seq()
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        final = self.dir / f"{self.prefix}_{stamp}_{seq:06d}.mcap"
        tmp = self.dir / f".{final.name}.tmp"
        md = Metadata(machine=self.machine.name, probes=self.machine.probe_info, source="spiralwatch daemon",
                      description=f"live recording of {self.machine.name}, file {seq}",
                      extra={"machine_file": self.machine.machine_file, "file_seq": seq,
                             **({"slow_roll": {k: v.to_dict() for k, v in self.machine.slow_roll.items()}}
                                if self.machine.slow_roll else {})})
        sink = McapSink(tmp, md, compression=self.cfg.compression, chunk_size=self.cfg.chunk_size,
                        flush_interval_s=None)
        self.results = ResultLog(sink, machine=self.machine.name)
        sink.flush()  # the header reaches the file before the name appears
        os.replace(tmp, final)
        self.sink, self.path = sink, final
        self.opened_mono = time.monotonic()
        self.n_messages = 0
        self.files += 1
        if self.on_file is not None:
            self.on_file(self, final)

    def write_sample(self, s: Sample) -> None:
        self.sink.write_sample(s)
        self.n_messages += 1
        self.pending += 1

    def write_event(self, e: Event) -> None:
        self.sink.write_event(e)
        self.n_messages += 1

    def write_alarm(self, d: dict) -> None:
        self.results.alarm(d)
        self.n_messages += 1

    def flush(self) -> None:
        if self.sink is None:
            return
        self.sink.flush()
        if self.cfg.fsync:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self.durable += self.pending
        self.pending = 0

    def maybe_roll(self) -> bool:
        """Close the file and start the next when it is too big or too old (and not empty)."""
        if self.sink is None or self.n_messages == 0:
            return False
        too_old = time.monotonic() - self.opened_mono >= self.cfg.roll_interval_s
        too_big = False
        if not too_old:
            try:
                too_big = self.path.stat().st_size >= self.roll_bytes
            except OSError:
                too_big = False
        if not (too_old or too_big):
            return False
        self.close()
        self.open()
        return True

    def close(self) -> None:
        """Close the file (summary and footer); a file without messages is removed."""
        if self.sink is None:
            return
        try:
            self.sink.close()
        finally:
            self.durable += self.pending
            self.pending = 0
            self.sink = None
        if self.n_messages == 0 and self.path is not None:
            try:
                self.path.unlink()
            except OSError:
                pass


class RerunSink:
    """Live view in a rerun viewer: one recording per machine (recording id = the machine's
    name) with the replay's views and blueprint (:class:`monitor.sinks.rerun.RerunLog`):
    polar plot per probe, amplitude, phase lag, speed, spiral rate and growth with bands,
    the fitted and predicted spiral, alarms. Samples and estimates are buffered and sent as
    columns every ``interval_s``; the spiral curves are drawn for the last estimate of a
    flush only."""

    def __init__(self, cfg: RerunConfig, machines: dict[str, MachineConfig]):
        import rerun  # noqa: F401 - fail at start (logged by the daemon) when rerun is missing

        self.cfg = cfg
        self.machines = machines
        self.logs: dict = {}
        self.estimates: dict[str, list] = {}
        self.sent = 0

    def _log(self, machine: str):
        log = self.logs.get(machine)
        if log is None:
            from monitor.sinks.rerun import RerunLog

            mc = self.machines[machine]
            angles = {p.name: p.angle_deg for p in mc.probe_info if p.angle_deg is not None}
            log = self.logs[machine] = RerunLog(machine=machine, probes=mc.probes, probe_angles=angles,
                                                grpc_url=self.cfg.url, application_id=self.cfg.application_id,
                                                recording_id=machine)
        return log

    def sample(self, machine: str, s: Sample) -> None:
        self._log(machine).sample(s)
        self.sent += 1

    def estimate(self, machine: str, e) -> None:
        if hasattr(e, "omega_rad_s"):  # a SpiralEstimate (a plug-in tracker's estimate is not drawn)
            self.estimates.setdefault(machine, []).append(e)

    def alarm(self, machine: str, rec: dict) -> None:
        """An alarm record of the daemon (spiralwatch.alarm/1 fields) as a text log line."""
        self._log(machine).alarm(SimpleNamespace(**{k: rec.get(k) for k in ("t", "kind", "state", "probes", "reason")}))

    def flush(self) -> None:
        """Send every machine's buffer; a machine whose send fails does not stop the others
        (the first error is raised at the end, for the daemon to count)."""
        est, self.estimates = self.estimates, {}
        first = None
        for machine, log in self.logs.items():
            try:
                log.flush()
                if machine in est:
                    log.estimates(est[machine], spirals="last")
            except Exception as err:  # noqa: BLE001
                first = first or err
        if first is not None:
            raise first

    def close(self) -> None:
        try:
            self.flush()
        finally:
            for log in self.logs.values():
                try:
                    log.close()
                except Exception:  # noqa: BLE001 - the viewer may be gone
                    pass
