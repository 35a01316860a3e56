"""Checkpoints of the daemon: atomic writes, one file per machine written incrementally
and off the event loop, and the checked read of a checkpoint.

Layout of ``checkpoint_dir``::

    checkpoint.json          schema, time, clean flag, source positions, and per machine
                             the name of its file
    machines/<machine>.json  one machine: tracker state (an exact round trip), last sample
                             time per probe, recent events, the MCAP file to replay from

Every file is written atomically (temporary file, fsync, ``os.replace``, fsync of the
directory). A machine file is rewritten only when the machine changed since it was
last written. ``checkpoint.json`` goes last, with the source positions taken *before*
any machine was snapshotted, so a kill between two writes leaves positions that are
never ahead of a machine's state (what they point past is resent and rejected as
"already recorded").

**What runs on the event loop** (:meth:`Checkpointing.write_checkpoint_async`): per
changed machine, only the flush of its MCAP sink and the copy of a few small fields.
Its tracker's ``to_dict()`` and the JSON encoding run in a worker thread; while they do,
the inputs of that machine (only) are held in ``MachineRuntime.deferred`` and processed,
in order, right after; the other machines go on. The JSON is encoded in pieces
(:func:`dumps_chunked`) so no single call holds the interpreter lock for long: the
encoder of the json module does not release it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time
from pathlib import Path

from monitor.apps.daemon.adapter import TrackerAdapter
from monitor.apps.daemon.config import safe_name
from monitor.apps.daemon.errors import DaemonError
from monitor.apps.daemon.machine import MachineRuntime

log = logging.getLogger("spiralwatch.daemon")

CHECKPOINT_SCHEMA = "spiralwatch.daemon.checkpoint/2"
_OLD_SCHEMAS = ("spiralwatch.daemon.checkpoint/1",)  # machines inline; still read
CHECKPOINT_NAME = "checkpoint.json"
MACHINES_DIR = "machines"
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


_CHUNK = 2000  # list items per json.dumps call


def dumps_chunked(obj) -> str:
    """``json.dumps(obj, separators=(",", ":"))``, byte for byte, made of many small calls
    of the C encoder (long lists in slices of 2000 items, dicts key by key), so that a
    thread encoding a large state lets the event loop run in between."""
    if isinstance(obj, dict) and len(obj) > 1 and all(isinstance(k, str) for k in obj):
        return "{" + ",".join(json.dumps(k) + ":" + dumps_chunked(v) for k, v in obj.items()) + "}"
    if isinstance(obj, (list, tuple)) and len(obj) > _CHUNK:
        return "[" + ",".join(dumps_chunked(obj[i:i + _CHUNK])[1:-1] for i in range(0, len(obj), _CHUNK)) + "]"
    if isinstance(obj, (list, tuple)) and len(obj) > 1 and any(isinstance(x, (dict, list, tuple)) for x in obj):
        return "[" + ",".join(dumps_chunked(x) for x in obj) + "]"
    return json.dumps(obj, separators=(",", ":"))


def machine_file(checkpoint_dir, name: str) -> Path:
    return Path(checkpoint_dir) / MACHINES_DIR / f"{safe_name(name)}.json"


def read_checkpoint(checkpoint_dir) -> dict | None:
    """The daemon checkpoint in ``checkpoint_dir`` with every machine's state under
    ``machines`` (None when there is none)."""
    path = Path(checkpoint_dir) / CHECKPOINT_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        d = json.loads(text)
    except ValueError as err:
        raise DaemonError(f"{path}: checkpoint is not valid JSON ({err}); move it away to start afresh") from err
    schema = d.get("schema") if isinstance(d, dict) else None
    if schema in _OLD_SCHEMAS:
        return d
    if schema != CHECKPOINT_SCHEMA:
        raise DaemonError(f"{path}: not a daemon checkpoint (schema {schema!r}, expected {CHECKPOINT_SCHEMA!r})")
    machines = {}
    for name, ref in (d.get("machines") or {}).items():
        st = {}
        if ref.get("file"):
            mp = Path(checkpoint_dir) / ref["file"]
            try:
                st = json.loads(mp.read_text())
            except FileNotFoundError:
                log.error("machine %s: %s (named in the checkpoint) is missing; its tracker starts afresh", name, mp)
            except ValueError as err:
                log.error("machine %s: %s is not valid JSON (%s); its tracker starts afresh", name, mp, err)
        machines[name] = {**st, "replay_from": ref.get("replay_from")}
    d["machines"] = machines
    return d


def read_machine_state(checkpoint_dir, name: str) -> dict | None:
    """Machine ``name``'s state in the checkpoint of ``checkpoint_dir`` (None when it has
    none or it cannot be read: logged, never raised)."""
    path = Path(checkpoint_dir) / CHECKPOINT_NAME
    try:
        head = json.loads(path.read_text())
        ref = (head.get("machines") or {}).get(name)
        if not isinstance(ref, dict):
            return None
        if head.get("schema") in _OLD_SCHEMAS:  # machines inline
            return ref
        if head.get("schema") != CHECKPOINT_SCHEMA or not ref.get("file"):
            return None
        return json.loads((Path(checkpoint_dir) / ref["file"]).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError, AttributeError) as err:
        log.warning("machine %s: the checkpoint in %s cannot be read (%s); not adopted", name, checkpoint_dir, err)
        return None


def adoptable_state(patterns, own_dir, name: str):
    """``(state, directory)`` of machine ``name`` from the other daemons' checkpoint
    directories matching the glob ``patterns`` (``[daemon] adopt_from``), the one with the
    newest sample time, or None. ``own_dir`` is never adopted from."""
    import glob

    own = Path(own_dir).resolve()
    best = None
    for pat in patterns:
        for d in sorted(glob.glob(pat)):
            d = Path(d)
            if not d.is_dir() or d.resolve() == own:
                continue
            st = read_machine_state(d, name)
            if st is None or "tracker" not in st:
                continue
            newest = max((float(t) for t in (st.get("last_t") or {}).values()), default=-1e300)
            if best is None or newest > best[0]:
                best = (newest, st, d)
    return None if best is None else best[1:]


def _encode_machine(tracker: TrackerAdapter, fields: dict) -> bytes:
    """The machine file's bytes (runs in a worker thread)."""
    return dumps_chunked({"tracker": tracker.to_dict(), **fields}).encode()


class Checkpointing:
    """Checkpoint writing and restoring of the daemon (a mixin of Daemon)."""

    def _machine_fields(self, mr: MachineRuntime) -> dict:
        """Everything of a machine's checkpoint but the tracker (cheap: on the loop)."""
        return {"machine": mr.name, "tracker_options": mr.cfg.tracker, "last_t": dict(mr.last_t),
                "last_event_t": mr.last_event_t, "events": mr.events_state(), "state": mr.state,
                "accepted": mr.accepted}

    def _change_key(self, mr: MachineRuntime):
        return (mr.accepted, mr.events, mr.tracker_errors)

    def _wrote_machine(self, mr: MachineRuntime, key) -> None:
        """Machine ``mr``'s file now holds its state as of ``key``: what is recorded from
        now on is in its current MCAP file and after (the head's ``replay_from``)."""
        self._ck_written[mr.name] = key
        self._ck_refs[mr.name] = {"file": f"{MACHINES_DIR}/{machine_file('.', mr.name).name}",
                                  "replay_from": None if mr.sink is None or mr.sink.path is None
                                  else mr.sink.path.name}

    def _adopt_checkpoint(self, ck: dict | None) -> None:
        """At start: the machine files restored without any replayed change stay as they
        are (not written again); a machine without a recorded position to replay from
        (a clean stop, a new machine) replays from its new MCAP file."""
        for name, mr in self.machines.items():
            st = (ck or {}).get("machines", {}).get(name) or {}
            new = None if mr.sink is None or mr.sink.path is None else mr.sink.path.name
            self._ck_refs[name] = {"file": f"{MACHINES_DIR}/{machine_file('.', name).name}" if "tracker" in st
                                   else None, "replay_from": st.get("replay_from") or new}
            if "tracker" in st and mr.restored_clean:
                self._ck_written[name] = self._change_key(mr)

    def _sources_snapshot(self) -> dict:
        out = {}
        for s in self.sources:
            st = s.checkpoint()
            if st is None:  # not started yet: keep the restored position
                st = self.source_state.get(s.key)
            if st is not None:
                out[s.key] = st
        return out

    def _write_head(self, clean: bool, sources: dict) -> None:
        refs = {n: dict(self._ck_refs.get(n) or {"file": None, "replay_from": None}) for n in self.machines}
        if clean:
            for r in refs.values():
                r["replay_from"] = None
        head = {"schema": CHECKPOINT_SCHEMA, "written_at": time.time(), "clean": bool(clean), "pid": os.getpid(),
                "sources": sources, "machines": refs}
        write_json_atomic(self.config.checkpoint_dir / CHECKPOINT_NAME, head)
        self.checkpoints += 1
        self.last_checkpoint_mono = time.monotonic()

    def write_checkpoint(self, clean: bool = False) -> None:
        """Flush every sink, then write the whole checkpoint now (at start and at the stop,
        when nothing else runs). Unchanged machines are not written again."""
        self.flush_sinks()
        sources = self._sources_snapshot()
        (self.config.checkpoint_dir / MACHINES_DIR).mkdir(parents=True, exist_ok=True)
        for name, mr in self.machines.items():
            key = self._change_key(mr)
            if self._ck_written.get(name) == key:
                continue
            write_bytes_atomic(machine_file(self.config.checkpoint_dir, name),
                               _encode_machine(mr.tracker, self._machine_fields(mr)))
            self._wrote_machine(mr, key)
        self._write_head(clean, sources)

    async def write_checkpoint_async(self) -> None:
        """The periodic checkpoint, without stalling ingest (module docstring).

        Consistency: the source positions are taken first; then each machine's sink is
        flushed right before its snapshot, and the machine's inputs wait until the
        snapshot is taken. A machine's file therefore never holds a sample that is not
        in its recordings, and a tail offset never passes a sample that is not in them.
        ``ck_stats`` records the time spent on the loop (total and longest step), the
        wall time, and the machines written.
        """
        if self._ck_busy:
            return
        self._ck_busy = True
        t_begin = time.perf_counter()
        self.loop_lag_max = 0.0
        on_loop = 0.0
        max_step = 0.0
        written = 0
        try:
            t0 = time.perf_counter()
            sources = self._sources_snapshot()
            (self.config.checkpoint_dir / MACHINES_DIR).mkdir(parents=True, exist_ok=True)
            step = time.perf_counter() - t0
            on_loop += step
            max_step = max(max_step, step)
            for name, mr in list(self.machines.items()):
                t0 = time.perf_counter()
                key = self._change_key(mr)
                if self._ck_written.get(name) == key:
                    step = time.perf_counter() - t0
                    on_loop += step
                    continue
                if mr.sink is not None:
                    try:
                        mr.sink.flush()
                    except Exception as err:  # noqa: BLE001
                        self._sink_error("mcap", err)
                fields = self._machine_fields(mr)
                refs = {"replay_from": None if mr.sink is None or mr.sink.path is None else mr.sink.path.name}
                mr.deferred = []
                step = time.perf_counter() - t0
                on_loop += step
                max_step = max(max_step, step)
                try:
                    data = await asyncio.to_thread(_encode_machine, mr.tracker, fields)
                finally:
                    t0 = time.perf_counter()
                    self._release(mr)
                    step = time.perf_counter() - t0
                    on_loop += step
                    max_step = max(max_step, step)
                await asyncio.to_thread(write_bytes_atomic, machine_file(self.config.checkpoint_dir, name), data)
                self._ck_written[name] = key
                self._ck_refs[name] = {"file": f"{MACHINES_DIR}/{machine_file('.', name).name}", **refs}
                written += 1
            await asyncio.to_thread(self._write_head, False, sources)
        finally:
            self._ck_busy = False
        self.ck_stats.update(loop_s=on_loop, max_step_s=max_step, duration_s=time.perf_counter() - t_begin,
                             machines_written=written, loop_lag_max_s=self.loop_lag_max)

    def _release(self, mr: MachineRuntime) -> None:
        """Process, in order, the inputs a machine received while it was being snapshotted."""
        held, mr.deferred = mr.deferred, None
        keep = self._batch_source
        try:
            for d, origin, recv, src in held or ():
                self._batch_source = src
                self.process(d, origin, recv)
        finally:
            self._batch_source = keep

    def flush_sinks(self) -> None:
        """Flush every machine's sink; then the sources learn that what was processed is
        durable (NATS acknowledges it, unless a sink failed to flush)."""
        ok = True
        for mr in self.machines.values():
            if mr.sink is not None:
                try:
                    mr.sink.flush()
                except Exception as err:  # noqa: BLE001
                    ok = False
                    self._sink_error("mcap", err)
        self.last_flush_mono = time.monotonic()
        if ok:
            for s in self.sources:
                s.on_flush()

    def _restore(self, ck: dict | None) -> None:
        for mc in self.config.machines:
            tracker = None
            restored = False
            st = (ck or {}).get("machines", {}).get(mc.name)
            if st is None and self.config.adopt_from:  # new to this daemon: did it move from another one?
                found = adoptable_state(self.config.adopt_from, self.config.checkpoint_dir, mc.name)
                if found is not None:
                    st, where = found
                    st = {**st, "replay_from": None}  # that file is in the other daemon's recordings
                    self.ck_stats["adopted"] = self.ck_stats.get("adopted", 0) + 1
                    log.info("machine %s: tracker state adopted from the checkpoint in %s (the machine moved "
                             "partition)", mc.name, where)
            if st is not None and "tracker" in st:
                same = st.get("tracker_options") == mc.tracker and st.get("tracker", {}).get("class") == mc.tracker_class
                if same:
                    try:
                        tracker = TrackerAdapter.from_dict(st["tracker"])
                        restored = True
                    except Exception as err:  # noqa: BLE001 - an unreadable state: start afresh, say so
                        log.error("machine %s: tracker state in the checkpoint cannot be restored (%s); "
                                  "starting the tracker afresh", mc.name, err)
                else:
                    log.warning("machine %s: tracker options changed since the checkpoint; starting the tracker "
                                "afresh (the recorded samples are kept)", mc.name)
            if tracker is None:
                tracker = TrackerAdapter.create(mc.tracker_class, mc.tracker, mc.probes)
            mr = MachineRuntime(mc, self.limits, tracker)
            mr.restored_clean = restored
            if st is not None:
                mr.last_t = {p: float(t) for p, t in (st.get("last_t") or {}).items() if p in mr.probes}
                for t, kind in st.get("events") or ():
                    mr.note_event(float(t), kind)
                if st.get("last_event_t") is not None:
                    mr.last_event_t = float(st["last_event_t"])
                if restored:
                    mr.state = st.get("state")
                mr.replay_from = st.get("replay_from")
            self.machines[mc.name] = mr
        for name in (ck or {}).get("machines", {}):
            if name not in self.machines:
                log.warning("machine %s is in the checkpoint but not in the configuration: its state is dropped", name)
        self.source_state = dict((ck or {}).get("sources") or {})
