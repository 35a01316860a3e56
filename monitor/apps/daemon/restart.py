"""Daemon restart after a stop or a kill: replaying what was recorded after the checkpoint,
the alarms already written, footerless MCAP files made valid again (used by
:class:`monitor.apps.daemon.core.Daemon` when it starts)."""

from __future__ import annotations

import json
import logging
import math
import os

from monitor.apps.daemon.machine import MachineRuntime
from monitor.apps.daemon.outputs import RollingMcap
from monitor.io.mcapfile import ReadCounter, iter_messages
from monitor.io.recover import recover_mcap
from monitor.io.records import TOPIC_EVENTS, TOPIC_VECTORS
from spiralwatch_errors import SpiralwatchError

log = logging.getLogger("spiralwatch.daemon")


def replay_recorded(mr: MachineRuntime, sink: RollingMcap, track, apply_event) -> int:
    """Feed machine ``mr``'s tracker the samples recorded after the checkpoint (from the
    MCAP file current at the checkpoint onwards, newer than the checkpoint per probe) by
    ``track(mr, sample, live=False)``, and its events by ``apply_event(mr, event)``;
    the number of samples replayed."""
    if mr.replay_from is None:
        return 0
    m = RollingMcap.PATTERN.search(mr.replay_from)
    first = int(m.group(1)) if m else 0
    files = [p for p in sink.files_on_disk() if int(RollingMcap.PATTERN.search(p.name).group(1)) >= first]
    if files and files[0].name != mr.replay_from:
        log.warning("machine %s: %s (current at the checkpoint) is missing; replaying the files after it",
                    mr.name, mr.replay_from)
    n = 0
    cut = dict(mr.last_t)
    cut_ev = mr.last_event_t
    seen_ev = set(mr.recent_events)
    for p in files:
        counter = ReadCounter(str(p))
        try:
            for topic, _t, obj in iter_messages(p, probes=mr.cfg.probes, report=counter):
                if topic == TOPIC_VECTORS:
                    if obj.t <= cut.get(obj.probe, -math.inf):
                        continue
                    track(mr, obj, live=False)
                    mr.validator.check(obj.t, obj.probe, obj.amplitude_um_pp, obj.phase_lag_deg,
                                       obj.speed_rpm, obj.quality, "")
                    n += 1
                elif topic == TOPIC_EVENTS:
                    if (obj.t, obj.kind) in seen_ev or (cut_ev is not None and obj.t < cut_ev):
                        continue
                    apply_event(mr, obj)
        except SpiralwatchError as err:
            log.error("machine %s: cannot replay %s: %s", mr.name, p.name, err)
    if n:
        log.info("machine %s: replayed %d samples recorded after the checkpoint", mr.name, n)
    return n


def alarms_seen(path, machines: dict) -> None:
    """Add to each machine of ``machines`` (name -> MachineRuntime) the (t, kind) of its
    alarms already in the alarm file (its last MiB): an alarm raised again by a resend
    after a kill -9 is not written twice."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - (1 << 20)))
            tail = f.read()
    except OSError:
        return
    for line in tail.splitlines():
        try:
            a = json.loads(line)
            mr = machines.get(a.get("machine"))
            if mr is not None:
                mr.alarms_seen.add((a["t"], a["kind"]))
        except (ValueError, KeyError, TypeError, AttributeError):
            continue  # the first (cut) line, or one torn by a kill


def recover_files(sink: RollingMcap) -> None:
    """Rewrite the machine's footerless files (a kill) into valid MCAP, in place."""
    for p in sink.files_on_disk():
        try:
            with open(p, "rb") as f:
                f.seek(0, os.SEEK_END)
                size = f.tell()
                f.seek(max(0, size - 8))
                tail = f.read(8)
        except OSError:
            continue
        if tail == b"\x89MCAP0\r\n" and size > 16:
            continue
        tmp = p.with_name(f".{p.name}.recovered.tmp")
        try:
            rep = recover_mcap(p, tmp)
            os.replace(tmp, p)
            log.info("recovered %s: %d messages kept (%s)", p.name, rep.accepted, rep.lost or "complete")
        except Exception as err:  # noqa: BLE001 - keep the original, it is still salvageable
            log.error("could not recover %s: %s (the file is kept as it is)", p.name, err)
            try:
                tmp.unlink()
            except OSError:
                pass
