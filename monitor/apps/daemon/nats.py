"""The NATS JetStream source of the daemon, and the results it publishes back.

Subjects (:mod:`monitor.apps.publish` writes them): ``spiralwatch.<site>.<machine>.samples``
and ``.events``, one data-contract JSON object per message (the daemon's TCP line format,
docs/daemon.md). Results go to ``spiralwatch.<site>.<machine>.results.<kind>``
(``estimate``, ``state``, ``alarm``) with the versioned schemas of
:mod:`monitor.sinks.topics`.

**One durable pull consumer per machine** (``<consumer_prefix>_<machine token>``, filter
``spiralwatch.<site>.<machine token>.*``), created for the machines this daemon owns (its
``[[machine]]`` tables after ``partition`` / ``owns``, config.py). Why per machine and not
per daemon: nats-server 2.9 takes one filter subject per consumer and the partition is not
a token of the subject, so a per-daemon consumer would read (and drop) every other
daemon's messages; a machine's consumer is read by the one daemon that owns it, keeps the
machine's samples and events in stream order, and its acknowledged position moves with
the machine when the partitions change (docs/fleet.md).

**Acknowledged once durable.** A fetched message goes to the ingest queue; once its batch
is processed it waits in ``processed``; at the next flush of the MCAP sinks
(:meth:`NatsSource.on_flush`, after ``McapSink.flush`` and the fsync when configured) it
is acknowledged. A machine whose inputs are held by a checkpoint (``deferred``) is
acknowledged at a later flush. So ``kill -9`` loses nothing: what was not acknowledged is
delivered again, and what was already recorded is rejected ("already recorded",
"duplicate") and acknowledged, never stored twice. A malformed message is a counted
reject and acknowledged the same way.

**Restart and redelivery order.** JetStream redelivers an unacknowledged message only
after ``ack_wait``; by then newer messages of the machine would have been accepted and
the late one would be "time backwards". So whenever the source (re)connects it recreates
each machine's consumer from its acknowledgement floor (``ack_floor + 1``): everything
not acknowledged comes again, in order. (This needs the stream's default ``limits``
retention: under ``interest`` or ``workqueue`` retention deleting a consumer can drop
messages.)

**Broker down.** At start an unreachable broker is one error (the daemon does not start,
exit 2). While running, a lost connection ends the source's body; the supervisor
(:class:`~monitor.apps.daemon.sources.Source`) counts it, backs off with jitter and
connects again; ``/healthz`` shows ``connected``, ``errors``, ``restarts``.
"""

from __future__ import annotations

import asyncio
import json
import logging

from monitor.apps.daemon.claims import Claims
from monitor.apps.daemon.config import NatsConfig
from monitor.apps.daemon.errors import DaemonError
from monitor.apps.daemon.sources import Source
from monitor.apps.publish import subject_token
from monitor.sinks.topics import TOPIC_ALARMS, TOPIC_ESTIMATE, TOPIC_STATE, estimate_payload, result_message

log = logging.getLogger("spiralwatch.daemon")

__all__ = ["NatsSource", "consumer_name", "filter_subject"]


def consumer_name(cfg: NatsConfig, machine: str) -> str:
    return f"{cfg.consumer_prefix}_{subject_token(machine)}"


def filter_subject(cfg: NatsConfig, machine: str) -> str:
    return f"spiralwatch.{cfg.site}.{subject_token(machine)}.*"


class _Lost(ConnectionError):
    pass


class NatsSource(Source):
    """``[sources.nats]``: JetStream pull consumers of the daemon's machines (module docstring)."""

    name = "nats"
    key = "nats"

    def __init__(self, daemon, cfg: NatsConfig):
        super().__init__(daemon)
        self.cfg = cfg
        self.nc = None
        self.js = None
        self.lost: asyncio.Event | None = None
        self.processed: dict[str, list] = {}  # machine -> replies of processed, not yet acknowledged messages
        self.site: dict[str, str] = {}  # machine -> site token of its last message (results go there)
        self.received = 0
        self.redelivered = 0
        self.acked = 0
        self.published = 0
        self.reconnects = 0
        self._subs = None  # the first subscriptions, made by start()
        self._ack_task = None
        self._out: list = []  # (subject, bytes) results waiting to be published
        self._pub_task = None
        self._next_estimate: dict[str, float] = {}
        self.in_flight = 0  # messages fetched and not yet processed
        self._reserved = 0  # places held by fetches under way
        self.in_flight_max = 0
        self._room = asyncio.Event()
        self.claims = (Claims(cfg.claims_bucket, cfg.claim_ttl_s, getattr(daemon.config, "source", ""))
                       if cfg.claim_machines else None)  # who else owns a machine (claims.py)

    # ------------------------------------------------------------------ connection

    async def _connect(self):
        import nats

        async def quiet(_err):  # nats-py logs a traceback per failure by default; the source reports once
            pass

        lost = asyncio.Event()  # of this connection (an old one's callbacks must not set the next one's)

        async def closed():
            lost.set()

        self.lost = lost
        try:
            # max_reconnect_attempts=1: with 0, nats-py retries the first connect forever; the back-off is ours
            nc = await asyncio.wait_for(
                nats.connect(self.cfg.url, connect_timeout=self.cfg.connect_timeout_s, allow_reconnect=False,
                             max_reconnect_attempts=1, reconnect_time_wait=0.1, error_cb=quiet,
                             disconnected_cb=closed, closed_cb=closed),
                4 * self.cfg.connect_timeout_s)
        except (OSError, asyncio.TimeoutError, nats.errors.Error) as err:
            raise DaemonError(f"[sources.nats]: NATS broker {self.cfg.url!r} is unreachable: "
                              f"{err or type(err).__name__}") from err
        self.nc, self.js = nc, nc.jetstream()

    async def _consumers(self) -> dict:
        """The pull subscription of every machine, its consumer recreated from its
        acknowledgement floor (module docstring)."""
        from nats.js.api import AckPolicy, ConsumerConfig, DeliverPolicy
        from nats.js.errors import NotFoundError

        cfg, js = self.cfg, self.js
        try:
            await js.stream_info(cfg.stream)
        except NotFoundError:
            if not cfg.create_stream:
                raise DaemonError(f"[sources.nats]: stream {cfg.stream!r} does not exist on {cfg.url!r} "
                                  "(create_stream = false)") from None
            await js.add_stream(name=cfg.stream, subjects=["spiralwatch.>"])
        if self.claims is not None:
            await self.claims.open(js)
        subs = {}
        for name in self.daemon.machines:
            durable = consumer_name(cfg, name)
            if self.claims is not None and not await self.claims.claim(name, f"{cfg.stream}.{durable}"):
                continue  # another daemon owns it: never two readers of one consumer
            want = ConsumerConfig(durable_name=durable, filter_subject=filter_subject(cfg, name),
                                  ack_policy=AckPolicy.EXPLICIT, deliver_policy=DeliverPolicy.ALL,
                                  ack_wait=cfg.ack_wait_s, max_ack_pending=cfg.max_ack_pending, max_deliver=-1)
            try:
                info = await js.consumer_info(cfg.stream, durable)
            except NotFoundError:
                info = None
            if info is not None:
                floor = info.ack_floor.stream_seq if info.ack_floor is not None else 0
                await js.delete_consumer(cfg.stream, durable)
                if floor > 0:
                    want.deliver_policy, want.opt_start_seq = DeliverPolicy.BY_START_SEQUENCE, floor + 1
            await js.add_consumer(cfg.stream, want)
            subs[name] = await js.pull_subscribe_bind(durable=durable, stream=cfg.stream)
        if self.claims is not None:
            self.claims.start_renewing()
        return subs

    async def start(self) -> None:
        await self._connect()  # unreachable at start: one error, the daemon does not start
        try:
            self._subs = await self._consumers()
        except DaemonError:
            raise
        except Exception as err:  # noqa: BLE001 - the broker refused the stream or a consumer
            raise DaemonError(f"[sources.nats]: {self.cfg.url!r}, stream {self.cfg.stream!r}: "
                              f"{type(err).__name__}: {err}") from err
        self.task = asyncio.create_task(self.supervise(), name=self.name)
        if self.cfg.publish_results:
            self.daemon.results = self
            self._pub_task = asyncio.create_task(self._publisher(), name="nats results")

    def address(self):
        refused = self.claims.conflicts if self.claims is not None else {}
        return {"url": self.cfg.url, "stream": self.cfg.stream,
                "consumers": [consumer_name(self.cfg, n) for n in self.daemon.machines if n not in refused]}

    def status(self) -> dict:
        return {**super().status(), "url": self.cfg.url, "received": self.received, "redelivered": self.redelivered,
                "acked": self.acked, "in_flight": self.in_flight, "in_flight_max": self.in_flight_max,
                "waiting_ack": sum(len(v) for v in self.processed.values()),
                "results_published": self.published, **(self.claims.status() if self.claims is not None else {})}

    # ------------------------------------------------------------------ reading

    async def body(self) -> None:
        subs, self._subs = self._subs, None
        if subs is None:  # a restart: connect again, consumers from their floor
            await self._close_nc()
            await self._connect()
            self.reconnects += 1
            self.daemon.flush_sinks()  # acknowledge what is durable before the consumers restart from their floor
            if self._ack_task is not None:
                await asyncio.gather(self._ack_task, return_exceptions=True)
            await self.nc.flush()
            subs = await self._consumers()
        self.connected = True
        tasks = [asyncio.create_task(self._read(name, sub), name=f"nats {name}") for name, sub in subs.items()]
        lost = asyncio.create_task(self.lost.wait())
        try:
            done, _ = await asyncio.wait([*tasks, lost], return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is not lost and t.exception() is not None:
                    raise t.exception()
            raise _Lost(f"connection to {self.cfg.url} lost")
        finally:
            self.connected = False
            for t in [*tasks, lost]:
                t.cancel()
            await asyncio.wait([*tasks, lost], timeout=5.0)  # bounded: a fetch must not hold a stop

    async def _read(self, machine: str, sub) -> None:
        import nats

        cfg, d = self.cfg, self.daemon
        maxlen = d.limits.max_line_bytes
        loads = json.loads
        idle = False
        while True:
            # in flight (fetched, not yet processed) at most max_in_flight: a message waits in the
            # ingest queue seconds, not ack_wait_s (it would be delivered again); an idle machine
            # long-polls for one message and holds one place
            while self.in_flight + self._reserved >= cfg.max_in_flight:
                self._room.clear()
                await self._room.wait()
            n = 1 if idle else min(cfg.batch, cfg.max_in_flight - self.in_flight - self._reserved)
            self._reserved += n
            try:
                msgs = await sub.fetch(n, timeout=cfg.fetch_timeout_s)
            except nats.errors.TimeoutError:
                msgs = []
            finally:
                self._reserved -= n
            idle = not msgs
            if not msgs:
                if self.lost.is_set():
                    return
                continue
            self.in_flight += len(msgs)  # given back by _processed
            self.in_flight_max = max(self.in_flight_max, self.in_flight)
            items, replies = [], []
            origin = f"nats {machine}"
            for m in msgs:
                self.received += 1
                replies.append(m.reply)
                try:
                    if m.metadata.num_delivered > 1:
                        self.redelivered += 1
                except (ValueError, AttributeError, IndexError):
                    pass
                parts = m.subject.split(".")
                if len(parts) == 4:
                    self.site[machine] = parts[1]
                if len(m.data) > maxlen:
                    self.reject("line too long", origin, f"message of {len(m.data)} bytes > {maxlen}")
                    continue
                try:
                    obj = loads(m.data)
                except (ValueError, RecursionError) as err:
                    self.reject("invalid json", origin, f"{str(err)[:80]}: {m.data[:60]!r}")
                    continue
                if isinstance(obj, dict) and "machine" in obj and obj["machine"] != machine:
                    self.reject("malformed message", origin, f"machine {str(obj.get('machine'))[:60]!r} on the "
                                f"subject {m.subject} of machine {machine!r}")
                    continue
                items.append(obj)
            self.delivered(items)
            try:
                await d.submit(items, origin, ack=lambda r=replies, n=machine: self._processed(n, r), source=self)
            except asyncio.CancelledError:  # not queued: never processed here, delivered again
                self.in_flight -= len(msgs)
                raise

    def _processed(self, machine: str, replies: list) -> None:
        """Called by the consumer once the batch is processed: acknowledged at the next flush."""
        self.processed.setdefault(machine, []).extend(replies)
        self.in_flight -= len(replies)
        self._room.set()  # the fetches waiting for room try again

    def on_flush(self) -> None:
        """The sinks were flushed: acknowledge what was processed before (module docstring)."""
        if self.nc is None or self.nc.is_closed:
            return
        out = []
        for name, replies in self.processed.items():
            mr = self.daemon.machines.get(name)
            if replies and (mr is None or not mr.deferred):
                out.extend(replies)
                self.processed[name] = []
        if out:
            prev = self._ack_task
            self._ack_task = asyncio.get_running_loop().create_task(self._ack(out, prev))

    async def _ack(self, replies: list, prev) -> None:
        if prev is not None:
            await asyncio.gather(prev, return_exceptions=True)  # in order
        nc = self.nc
        try:
            for r in replies:
                await nc.publish(r, b"")
                self.acked += 1
        except Exception as err:  # noqa: BLE001 - not acknowledged: redelivered, rejected as recorded
            self.failed(err, "acknowledging")

    # ------------------------------------------------------------------ results back to NATS

    def result(self, machine: str, kind: str, payload: dict, t: float) -> None:
        """Queue a result (``estimate``, ``state``, ``alarm``); estimates at most once per
        ``results_interval_s`` of sample time per machine."""
        if kind == "estimate":
            if t < self._next_estimate.get(machine, -1e300):
                return
            self._next_estimate[machine] = t + self.cfg.results_interval_s
            try:
                msg = result_message(TOPIC_ESTIMATE, estimate_payload(payload), machine=machine)
            except (AttributeError, TypeError):  # another tracker's estimate: its own dict
                msg = {"version": 0, **(payload.to_dict() if hasattr(payload, "to_dict") else {}), "machine": machine}
        else:
            topic = TOPIC_ALARMS if kind == "alarm" else TOPIC_STATE
            msg = result_message(topic, {k: v for k, v in payload.items() if k not in ("schema", "machine")},
                                 machine=machine)
        site = self.cfg.site if self.cfg.site != "*" else self.site.get(machine, "site")
        subj = f"spiralwatch.{site}.{subject_token(machine)}.results.{kind}"
        try:
            self._out.append((subj, json.dumps(msg, allow_nan=False, default=str).encode()))
        except ValueError:
            from monitor.apps.daemon.outputs import _finite

            self._out.append((subj, json.dumps(_finite(msg)).encode()))

    async def _publisher(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            out, self._out = self._out, []
            if len(out) > 100000:  # broker away for long: keep the newest
                out = out[-100000:]
            nc = self.nc
            if nc is None or nc.is_closed or not nc.is_connected:
                self._out = out + self._out
                continue
            for subj, data in out:
                try:
                    await nc.publish(subj, data)
                    self.published += 1
                except Exception as err:  # noqa: BLE001 - a dashboard feed: counted, dropped
                    self.failed(err, "publishing results")
                    break

    # ------------------------------------------------------------------ stopping

    async def stop(self) -> None:
        """Stop reading (the connection stays open for the acknowledgements of the final flush)."""
        if self.task is not None:
            self.task.cancel()
            done, _ = await asyncio.wait([self.task], timeout=10.0)
            if not done:
                log.error("nats: the source did not stop within 10 s; closing its connection")
        self.connected = False

    async def close(self) -> None:
        """After the final flush: send the last acknowledgements and results, close."""
        if self._pub_task is not None:
            self._pub_task.cancel()
            await asyncio.gather(self._pub_task, return_exceptions=True)
        if self._ack_task is not None:
            await asyncio.gather(self._ack_task, return_exceptions=True)
        nc = self.nc
        if self.claims is not None and nc is not None and not nc.is_closed:
            await self.claims.release()  # a successor may claim the machines at once
        if nc is not None and not nc.is_closed:
            for subj, data in self._out:
                try:
                    await nc.publish(subj, data)
                except Exception:  # noqa: BLE001
                    break
            try:
                await asyncio.wait_for(nc.flush(), 2.0)
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        await self._close_nc()

    async def _close_nc(self) -> None:
        nc, self.nc = self.nc, None
        if nc is not None and not nc.is_closed:
            try:
                await asyncio.wait_for(nc.close(), 2.0)
            except Exception:  # noqa: BLE001
                pass
