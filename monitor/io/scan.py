"""A record-by-record MCAP scanner that survives a file cut by a crash (mcap's own reader needs the summary)."""

from __future__ import annotations

import io
import os
import struct
import zlib
from datetime import datetime, timezone

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Schema
from mcap.records import Metadata as McapMetadataRecord

from monitor.io.records import DataError

MAGIC = b"\x89MCAP0\r\n"


def _iso(t: float) -> str:
    try:
        return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
    except (OverflowError, OSError, ValueError):
        return f"{t!r} s"


_OPNAMES = {op.value: op.name.title().replace("_", "") for op in Opcode}
_PARSERS = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read, Opcode.HEADER: Header.read,
            Opcode.METADATA: McapMetadataRecord.read, Opcode.ATTACHMENT: Attachment.read}


class _Corrupt(Exception):
    pass


def _parse_body(op: int, body) -> object | None:
    """The record of ``op`` from its body bytes, or None for records we skip."""
    if op == Opcode.MESSAGE:
        if len(body) < 22:
            raise _Corrupt(f"Message record of {len(body)} bytes is shorter than its 22-byte header")
        cid, seq, lt, pt = struct.unpack_from("<HIQQ", body, 0)
        return Message(channel_id=cid, log_time=lt, data=bytes(body[22:]), publish_time=pt, sequence=seq)
    parser = _PARSERS.get(op)
    if parser is None:
        return None
    try:
        return parser(ReadDataStream(io.BytesIO(bytes(body))))
    except Exception as err:  # noqa: BLE001 - any parse failure means a corrupt record
        raise _Corrupt(f"unreadable {_OPNAMES.get(op, op)} record ({type(err).__name__})") from None


def _inner_records(buf: bytes):
    """Records inside decompressed chunk data: (list, clean); clean=False when the data
    ends inside a record (partial chunk)."""
    out = []
    pos, n = 0, len(buf)
    view = memoryview(buf)
    head, msg = struct.Struct("<BQ").unpack_from, struct.Struct("<HIQQ").unpack_from
    message, MESSAGE = Message, Opcode.MESSAGE
    while pos < n:
        if pos + 9 > n:
            return out, False
        op, ln = head(buf, pos)
        end = pos + 9 + ln
        if end > n:
            return out, False
        if op == MESSAGE and ln >= 22:  # the common record, as _parse_body reads it
            cid, seq, lt, pt = msg(buf, pos + 9)
            out.append(message(channel_id=cid, log_time=lt, data=bytes(view[pos + 31:end]), publish_time=pt,
                               sequence=seq))
        else:
            rec = _parse_body(op, view[pos + 9:end])
            if rec is not None:
                out.append(rec)
        pos = end
    return out, True


def _decompress(compression: str, data: bytes, size: int | None = None, partial: bool = False) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size or 0)
    if compression == "lz4":
        import lz4.frame

        if partial:
            return lz4.frame.LZ4FrameDecompressor().decompress(data)
        return lz4.frame.decompress(data)
    raise _Corrupt(f"unknown chunk compression {compression!r}")


class _Scan:
    """Record-by-record scan of an MCAP file that survives truncation and corruption.

    :meth:`records` yields Header, Schema, Channel, Message, Metadata and Attachment
    records of the data section in file order and stops at the footer or at the first
    incomplete or corrupt record; afterwards ``truncated``/``lost`` describe the break.
    """

    def __init__(self, path):
        self.path = str(path)
        self.size = 0
        self.truncated = False
        self.complete = False
        self.break_at: int | None = None
        self.break_what: str | None = None
        self.in_summary = False
        self.salvaged = 0
        self.n_messages = 0
        self.last_log_time: int | None = None
        self.compression: str | None = None
        self.max_chunk = 0

    def _stop(self, pos, what):
        self.truncated = True
        self.break_at = pos
        self.break_what = what

    def _track(self, recs):
        for r in recs:
            if isinstance(r, Message):
                self.n_messages += 1
                self.last_log_time = r.log_time
            yield r

    def records(self):
        with open(self.path, "rb") as f:
            self.size = os.fstat(f.fileno()).st_size
            magic = f.read(8)
            if not magic:
                raise DataError(f"{self.path}: empty file (0 bytes), not an MCAP recording")
            if magic != MAGIC[:len(magic)]:
                raise DataError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)")
            if len(magic) < 8:
                self._stop(0, f"the file ends inside the 8-byte MCAP magic ({len(magic)} bytes)")
                return
            pos = 8
            while True:
                head = f.read(9)
                if not head:
                    self._stop(pos, None)
                    return
                if len(head) < 9:
                    self._stop(pos, f"an incomplete record header ({len(head)} of 9 bytes)")
                    return
                op, ln = struct.unpack("<BQ", head)
                name = _OPNAMES.get(op, f"opcode 0x{op:02x}")
                if op == 0 or 0x0F < op < 0x80:
                    self._stop(pos, f"an invalid record (opcode 0x{op:02x}): the file is corrupt here")
                    return
                avail = self.size - pos - 9
                if ln > avail:
                    rest = f.read(avail)
                    if op == Opcode.CHUNK and not self.in_summary:
                        yield from self._track(self._salvage(rest))
                    self._stop(pos, f"an incomplete {name} record ({avail} of {ln} bytes)")
                    return
                body = f.read(ln)
                try:
                    if op == Opcode.CHUNK:
                        if not self.in_summary:
                            yield from self._track(self._chunk(body))
                    elif op == Opcode.FOOTER:
                        tail = f.read(8)
                        if tail != MAGIC:
                            self._stop(pos + 9 + ln, "the closing magic after the footer is missing")
                        else:
                            self.complete = True
                        return
                    elif op == Opcode.DATA_END:
                        self.in_summary = True
                    elif not self.in_summary:
                        rec = _parse_body(op, body)
                        if rec is not None:
                            yield from self._track([rec])
                except _Corrupt as err:
                    self._stop(pos, f"a corrupt {name} record: {err}")
                    return
                pos += 9 + ln

    def _chunk(self, body: bytes):
        try:
            ch = Chunk.read(ReadDataStream(io.BytesIO(body)))
        except Exception as err:  # noqa: BLE001
            raise _Corrupt(f"unreadable chunk header ({type(err).__name__})") from None
        self.compression = self.compression if self.compression is not None else ch.compression
        self.max_chunk = max(self.max_chunk, ch.uncompressed_size)
        try:
            data = _decompress(ch.compression, ch.data, ch.uncompressed_size)
        except _Corrupt:
            raise
        except Exception as err:  # noqa: BLE001
            raise _Corrupt(f"chunk does not decompress ({type(err).__name__}: {err})") from None
        if ch.uncompressed_crc and zlib.crc32(data) != ch.uncompressed_crc:
            raise _Corrupt("chunk CRC mismatch")
        recs, clean = _inner_records(data)
        if not clean:
            raise _Corrupt("chunk data ends inside a record")
        return recs

    def _salvage(self, partial: bytes):
        """Complete records at the start of a chunk cut short (no CRC check possible)."""
        if len(partial) < 32:
            return []
        (clen,) = struct.unpack_from("<I", partial, 28)
        if 32 + clen + 8 > len(partial):
            return []
        try:
            comp = partial[32:32 + clen].decode()
            data = _decompress(comp, partial[40 + clen:], partial=True)
        except Exception:  # noqa: BLE001 - nothing salvageable
            return []
        recs, _ = _inner_records(data)
        self.salvaged = sum(isinstance(r, Message) for r in recs)
        return recs

    def lost_text(self) -> str:
        if not self.truncated:
            return ""
        last = ("no message could be read" if self.last_log_time is None else
                f"last good message at log time {_iso(self.last_log_time / 1e9)} "
                f"({self.last_log_time / 1e9:.3f} s)")
        if self.break_what is None:
            if self.in_summary:
                return (f"the summary section ends at byte {self.break_at} without the footer: all "
                        f"{self.n_messages} messages were read; {last}")
            return (f"the file ends at byte {self.break_at} after a complete record but without the summary "
                    f"and footer (the writer did not close it): no bytes unreadable, but messages the writer "
                    f"still held in memory are not in the file; {last}")
        lost = self.size - self.break_at
        if self.in_summary:
            return (f"the summary section is cut: the last {lost} bytes (from byte {self.break_at}: "
                    f"{self.break_what}) could not be read, but all {self.n_messages} messages were; {last}")
        salv = (f", {self.salvaged} complete messages salvaged from its readable part" if self.salvaged else "")
        return (f"the last {lost} bytes (from byte {self.break_at}: {self.break_what}) could not be read"
                f"{salv}; {last}")
