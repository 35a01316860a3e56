"""Salvage of a truncated MCAP recording: every complete message rewritten into a valid file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Schema
from mcap.records import Metadata as McapMetadataRecord
from mcap.writer import Writer

from monitor.io.mcapfile import _compression
from monitor.io.records import DataError, ReadReport
from monitor.io.atomic import atomic_path
from monitor.io.scan import _Scan
from monitor.io.validate import ReadCounter


def _recover(src, dst) -> tuple[ReadReport, dict]:
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise DataError(f"{dst}: the recovered file must not overwrite its source")
    counter = ReadCounter(str(src))
    scan = _Scan(src)
    recs = list(scan.records())  # header, schemas, channels, messages ... up to the break
    comp = {"zstd": "zstd", "lz4": "lz4", "": "none", None: "zstd"}.get(scan.compression, "zstd")
    header = next((r for r in recs if isinstance(r, Header)), None)
    topics: dict[str, int] = {}
    with atomic_path(dst) as tmp, open(tmp, "wb") as f:
        w = Writer(f, chunk_size=max(scan.max_chunk, 1 << 16) if scan.max_chunk else 1 << 20,
                   compression=_compression(comp))
        w.start(profile=header.profile if header else "",
                library=f"spiralwatch recover ({header.library if header else 'unknown writer'})")
        schema_map: dict[int, int] = {}
        chan_map: dict[int, int] = {}
        chan_topic: dict[int, str] = {}
        n = 0
        for r in recs:
            if isinstance(r, Schema):
                if r.id not in schema_map:
                    schema_map[r.id] = w.register_schema(name=r.name, encoding=r.encoding, data=r.data)
            elif isinstance(r, Channel):
                if r.id not in chan_map:
                    sid = schema_map.get(r.schema_id, 0) if r.schema_id else 0
                    chan_map[r.id] = w.register_channel(topic=r.topic, message_encoding=r.message_encoding,
                                                        schema_id=sid, metadata=dict(r.metadata))
                    chan_topic[r.id] = r.topic
            elif isinstance(r, Message):
                if r.channel_id not in chan_map:
                    counter.reject("malformed message", f"message {n + 1} (channel {r.channel_id} never declared)")
                    continue
                n += 1
                w.add_message(channel_id=chan_map[r.channel_id], log_time=r.log_time, data=r.data,
                              publish_time=r.publish_time, sequence=r.sequence)
                t = chan_topic[r.channel_id]
                topics[t] = topics.get(t, 0) + 1
            elif isinstance(r, McapMetadataRecord):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                w.add_attachment(create_time=r.create_time, log_time=r.log_time, name=r.name,
                                 media_type=r.media_type, data=r.data)
        w.finish()
    counter.accepted = n
    counter.truncated = scan.truncated
    counter.lost = scan.lost_text()
    counter.topics = topics
    return dataclasses.replace(counter.report(), unit="messages"), topics


def recover_mcap(src, dst) -> ReadReport:
    """Rewrite the readable part of ``src`` (e.g. cut by a crash) into a valid MCAP
    ``dst`` with a summary section: every complete message on every topic, with its
    schema, channel, times and sequence number; metadata records and attachments too.

    Returns a ReadReport whose ``accepted`` is the number of messages written (all
    topics, not validated), ``truncated``/``lost`` describing what ``src`` lacked. A
    complete ``src`` is simply copied (``truncated`` False). ``dst`` is written to a
    temporary file and renamed, so it is never left half-written.
    """
    return _recover(src, dst)[0]
