"""The daemon's outputs: rolling MCAP recordings per machine and the optional rerun sink."""

from __future__ import annotations

import math
import os
import re
import time
from datetime import datetime, timezone
from pathlib import Path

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
    """Live view in a rerun viewer: samples batched per probe and sent with
    ``send_columns`` every ``interval_s`` (rerun logs ~22k rows/s row by row, millions
    per second in columns); alarms and state changes as text logs."""

    def __init__(self, cfg: RerunConfig):
        import numpy as np
        import rerun as rr

        self.rr = rr
        self.np = np
        self.cfg = cfg
        self.rec = rr.RecordingStream(cfg.application_id)
        self.rec.connect_grpc(cfg.url)
        self.buf: dict[tuple, list] = {}
        self.sent = 0
        self.errors = 0

    def sample(self, machine: str, s: Sample) -> None:
        b = self.buf.get((machine, s.probe))
        if b is None:
            b = self.buf[(machine, s.probe)] = [[], [], []]
        b[0].append(s.t)
        b[1].append(s.amplitude_um_pp)
        b[2].append(s.phase_lag_deg)

    def text(self, machine: str, t: float, text: str, warn: bool = True) -> None:
        rr = self.rr
        self.rec.set_time("time", timestamp=t)
        self.rec.log(f"{machine}/alarms", rr.TextLog(text, level=rr.TextLogLevel.WARN if warn else rr.TextLogLevel.INFO))

    def flush(self) -> None:
        rr, np = self.rr, self.np
        buf, self.buf = self.buf, {}
        for (machine, probe), (ts, amp, ph) in buf.items():
            idx = [rr.TimeColumn("time", timestamp=np.asarray(ts))]
            base = f"{machine}/{probe}"
            self.rec.send_columns(f"{base}/amplitude_um_pp", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(amp)))
            self.rec.send_columns(f"{base}/phase_lag_deg", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(ph)))
            self.sent += len(ts)

    def close(self) -> None:
        try:
            self.flush()
            self.rec.flush()
            self.rec.disconnect()
        except Exception:  # noqa: BLE001 - the viewer may be gone
            pass
