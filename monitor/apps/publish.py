"""Replay a recording onto NATS JetStream, as a plant gateway would publish it.

Subjects: ``spiralwatch.<site>.<machine>.samples`` and ``spiralwatch.<site>.<machine>.events``
(tokens made NATS-safe: anything but letters, digits, ``_`` and ``-`` becomes ``_``).
Each message is one JSON object in the daemon's line format (docs/daemon.md, "TCP"):
``{"machine", "t", "probe", "amplitude_um_pp", "phase_lag_deg", "speed_rpm", "quality"}``
for a sample, ``{"machine", "t", "event", "value", "text"}`` for an event. Every message
carries a ``Nats-Msg-Id`` header (machine, probe or event kind, time), so JetStream drops
a message published twice within the stream's duplicate window: a publisher restarted
after a crash may resend everything.

The stream (default ``SPIRALWATCH`` on ``spiralwatch.>``) is created when missing.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

from spiralwatch_errors import SpiralwatchError

SCHEMA = "spiralwatch.publish/1"
STREAM = "SPIRALWATCH"
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")


class PublishError(SpiralwatchError, RuntimeError):
    """The broker cannot be reached or refuses the stream (named URL)."""


def subject_token(name: str) -> str:
    """A NATS subject token for ``name`` (never empty, no dots or wildcards)."""
    return _UNSAFE.sub("_", str(name)) or "_"


def subjects(site: str, machine: str) -> tuple[str, str]:
    base = f"spiralwatch.{subject_token(site)}.{subject_token(machine)}"
    return f"{base}.samples", f"{base}.events"


def messages(rec, machine: str):
    """(kind, msg_id, payload dict) in time order (events before samples at equal times)."""
    from monitor.apps.replay import _events_and_samples

    for t, kind, obj in _events_and_samples(rec):
        if kind == "event":
            yield "events", f"{machine}|event:{obj.kind}|{obj.t!r}", {
                "machine": machine, "t": obj.t, "event": obj.kind,
                "value": None if obj.value is None or not math.isfinite(obj.value) else obj.value, "text": obj.text}
        else:
            yield "samples", f"{machine}|{obj.probe}|{obj.t!r}", {
                "machine": machine, "t": obj.t, "probe": obj.probe, "amplitude_um_pp": obj.amplitude_um_pp,
                "phase_lag_deg": obj.phase_lag_deg, "speed_rpm": obj.speed_rpm, "quality": obj.quality}


@dataclass(frozen=True)
class PublishResult:
    url: str
    stream: str
    subjects: tuple
    samples: int
    events: int
    duplicates: int
    seconds: float

    def to_dict(self) -> dict:
        return {"url": self.url, "stream": self.stream, "subjects": list(self.subjects), "samples": self.samples,
                "events": self.events, "duplicates": self.duplicates, "seconds": self.seconds}


async def _publish(rec, machine, url, site, stream, pace, connect_timeout):
    import nats
    from nats.js.errors import NotFoundError

    async def quiet(err):  # nats-py prints a traceback per failed attempt by default; we raise once
        pass

    try:
        # max_reconnect_attempts=1: nats-py retries the initial connect forever with 0
        nc = await asyncio.wait_for(nats.connect(url, connect_timeout=connect_timeout, max_reconnect_attempts=1,
                                                 reconnect_time_wait=0.2, allow_reconnect=False, error_cb=quiet),
                                    4 * connect_timeout)
    except (OSError, asyncio.TimeoutError, nats.errors.Error) as err:
        raise PublishError(f"NATS broker {url!r} is unreachable: {err or type(err).__name__}") from err
    try:
        js = nc.jetstream()
        try:
            await js.stream_info(stream)
        except NotFoundError:
            await js.add_stream(name=stream, subjects=["spiralwatch.>"])
        subj = dict(zip(("samples", "events"), subjects(site, machine)))
        counts = {"samples": 0, "events": 0, "duplicates": 0}
        wall0, t0 = time.monotonic(), None
        for kind, msg_id, payload in messages(rec, machine):
            if pace:
                t0 = payload["t"] if t0 is None else t0
                delay = (payload["t"] - t0) / pace - (time.monotonic() - wall0)
                if delay > 0:
                    await asyncio.sleep(min(delay, 1.0))
            ack = await js.publish(subj[kind], json.dumps(payload, allow_nan=False).encode(),
                                   headers={"Nats-Msg-Id": msg_id})
            counts["duplicates" if ack.duplicate else kind] += 1
        return subj, counts
    except nats.errors.Error as err:
        raise PublishError(f"NATS broker {url!r}: {err}") from err
    finally:
        await nc.close()


def publish(recording, *, url: str = "nats://127.0.0.1:4222", site: str = "site", machine: str | None = None,
            stream: str = STREAM, pace: float | None = None, connect_timeout: float = 3.0) -> PublishResult:
    """Publish ``recording`` (MCAP or CSV) onto JetStream; returns what was sent.

    ``machine`` defaults to the recording's metadata, then its file stem; ``pace`` replays at
    that multiple of real time (None: as fast as the broker acks)."""
    from monitor.io.csvfile import read_any

    path = Path(recording)
    rec = read_any(path)
    name = machine or (rec.metadata.machine if rec.metadata is not None and rec.metadata.machine else path.stem)
    t = time.perf_counter()
    subj, counts = asyncio.run(_publish(rec, name, url, site, stream, pace, connect_timeout))
    return PublishResult(url=url, stream=stream, subjects=tuple(subj.values()), samples=counts["samples"],
                         events=counts["events"], duplicates=counts["duplicates"], seconds=time.perf_counter() - t)
