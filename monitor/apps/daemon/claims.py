"""Who reads a machine's NATS consumer: ownership claims in a JetStream key-value bucket.

Two daemons configured to own the same machine (overlapping ``owns`` lists, or partitions
of different N) would bind the same durable consumer and split the machine's messages:
each tracker would see half the data. The configuration of one daemon cannot show this;
the broker can. Every daemon with ``[sources.nats] claim_machines = true`` (the default)
claims each machine it owns before it creates the machine's consumer:

* key ``<stream>.<consumer name>`` in the bucket ``claims_bucket`` (created with a
  per-entry age limit ``claim_ttl_s``), value: host, pid, config and a random instance id;
* the claim is made with *create* (succeeds only when the key does not exist), so of two
  daemons starting together exactly one gets it; the holder renews it every
  ``claim_ttl_s / 3`` (an *update* against its last revision) and deletes it on a clean stop;
* the rule: **the first claim holds**. A daemon that finds another live owner's claim does
  not create the consumer and does not track the machine; it logs an error and shows the
  machine and the owner under ``ownership_conflicts`` in ``/healthz`` (and
  ``spiralwatch_nats_ownership_conflicts``). It does not take the machine over later: a
  refused machine stays refused until that daemon is restarted;
* a claim is stale, and taken over at once, when it was written by a process of this host
  that no longer runs (a daemon restarted after ``kill -9``); a claim of a dead daemon on
  another host lapses after ``claim_ttl_s`` without renewal;
* a holder whose renewal fails because the key changed (its claim lapsed while it was cut
  off from the broker, and another daemon claimed the machine) counts it in
  ``claims_lost`` and logs an error; it keeps reading (the two then split the machine's
  messages until one is stopped) - the conflict is visible, not resolved.

Different consumer prefixes are different consumers (e.g. a second, independent reader of
the whole stream): they never conflict.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import uuid

log = logging.getLogger("spiralwatch.daemon")


def _alive_here(pid: int) -> bool:
    """Does process ``pid`` of this host still run (a zombie does not)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[-1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


class Claims:
    """The claims of one NATS source (module docstring)."""

    def __init__(self, bucket: str, ttl_s: float, daemon_label: str):
        self.bucket, self.ttl_s = bucket, ttl_s
        self.me = {"host": socket.gethostname(), "pid": os.getpid(), "config": daemon_label,
                   "instance": uuid.uuid4().hex}
        self.kv = None
        self.held: dict[str, tuple[str, int]] = {}   # machine -> (key, revision)
        self.conflicts: dict[str, dict] = {}         # machine -> the other owner's claim
        self.lost = 0
        self._task = None

    def _stale(self, other: dict) -> bool:
        return (other.get("host") == self.me["host"] and isinstance(other.get("pid"), int)
                and other["pid"] != self.me["pid"] and not _alive_here(other["pid"]))

    async def open(self, js) -> None:
        from nats.js.errors import BucketNotFoundError

        try:
            self.kv = await js.key_value(self.bucket)
        except BucketNotFoundError:
            self.kv = await js.create_key_value(bucket=self.bucket, ttl=self.ttl_s, history=1)

    async def claim(self, machine: str, key: str) -> bool:
        """True when this daemon owns ``machine`` now (claimed, renewed or taken over)."""
        from nats.js.errors import KeyNotFoundError, KeyWrongLastSequenceError

        value = json.dumps(self.me).encode()
        for _ in range(3):  # a claim that lapses or is deleted between the two calls: try again
            try:
                self.held[machine] = (key, await self.kv.create(key, value))
                self.conflicts.pop(machine, None)
                return True
            except KeyWrongLastSequenceError:
                pass
            try:
                entry = await self.kv.get(key)
            except KeyNotFoundError:  # also a deleted key
                continue
            try:
                other = json.loads(entry.value)
            except (TypeError, ValueError):
                other = {}
            if other.get("instance") == self.me["instance"] or self._stale(other):
                try:
                    self.held[machine] = (key, await self.kv.update(key, value, last=entry.revision))
                    self.conflicts.pop(machine, None)
                    return True
                except KeyWrongLastSequenceError:
                    continue
            self.conflicts[machine] = other
            self.held.pop(machine, None)
            log.error("nats: machine %r is claimed by another daemon (%s pid %s, %s): not tracked here "
                      "(two daemons own it; docs/fleet.md)", machine, other.get("host"), other.get("pid"),
                      other.get("config"))
            return False
        return False

    def start_renewing(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._renew(), name="nats claims")

    async def _renew(self) -> None:
        from nats.js.errors import KeyWrongLastSequenceError

        value = json.dumps(self.me).encode()
        while True:
            await asyncio.sleep(self.ttl_s / 3.0)
            for machine, (key, rev) in list(self.held.items()):
                try:
                    self.held[machine] = (key, await self.kv.update(key, value, last=rev))
                except KeyWrongLastSequenceError:
                    self.lost += 1
                    self.held.pop(machine, None)
                    log.error("nats: the claim of machine %r lapsed and another daemon took it; this daemon "
                              "still reads it (docs/fleet.md)", machine)
                except Exception as err:  # noqa: BLE001 - broker away: the source reconnects and claims again
                    log.debug("nats: renewing the claim of %r: %s", machine, err)

    async def release(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        for key, _rev in list(self.held.values()):
            try:
                await asyncio.wait_for(self.kv.delete(key), 2.0)
            except Exception:  # noqa: BLE001 - it lapses after claim_ttl_s
                pass
        self.held.clear()

    def status(self) -> dict:
        return {"claims_held": len(self.held), "claims_lost": self.lost,
                "ownership_conflicts": {m: {k: o.get(k) for k in ("host", "pid", "config")}
                                        for m, o in sorted(self.conflicts.items())}}
