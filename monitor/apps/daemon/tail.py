"""Tailed files as daemon sources: a growing CSV (long layout) or MCAP file.

A tail polls its file every ``poll_interval_s`` and follows replacement (new inode) and
truncation (size below the offset) by reading it again from the beginning. The offset
is checkpointed only once the inputs before it have been processed.

A tail never dies on what the file holds (issue 13): every row or record that cannot be
read is a counted reject ("malformed row", "malformed message") with its reason, and
the offset moves past it, so a restart does not stop at the same row again. The CSV
tail screens each new line first (an unterminated quote, a field above the csv module's
128 KiB limit, a line longer than ``max_read_bytes``) and parses the rest in one batch
with :func:`monitor.io.csvfile.read_csv`; should the reader raise anyway, whatever the
exception, the batch is parsed again line by line and only the lines that raise are lost.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import struct
import tempfile
from pathlib import Path

from monitor.apps.daemon.sources import Source

log = logging.getLogger("spiralwatch.daemon")

__all__ = ["CsvTail", "McapTail"]

CSV_FIELD_LIMIT = 128 << 10  # the csv module's default field_size_limit (131072)



class _Tail(Source):
    """Poll a growing file every ``poll_interval_s``; follow replacement (new inode) and
    truncation (size below the offset) by starting again from the beginning."""

    def __init__(self, daemon, cfg):
        super().__init__(daemon)
        self.cfg = cfg
        self.path = Path(cfg.path)
        self.key = f"tail:{self.path}"
        self.name = f"tail {self.path.name}"
        self.origin = f"tail {self.path}"
        self.inode = None
        self.offset = 0  # next byte to read
        self.acked = 0  # offset whose inputs have been processed (checkpointed)
        self.samples = 0
        self.reopens = 0  # file replaced or truncated
        self._restored = None
        self._first = True

    def status(self) -> dict:
        return {**super().status(), "path": str(self.path), "offset": self.offset, "samples": self.samples,
                "reopens": self.reopens}

    def address(self):
        return str(self.path)

    def checkpoint(self):
        if self.inode is None:
            return None
        return {"inode": self.inode, "offset": self.acked, **self._extra_state()}

    def _extra_state(self) -> dict:
        return {}

    def restore(self, state) -> None:
        self._restored = dict(state)

    def _reset(self, inode) -> None:
        self.inode = inode
        self.offset = 0
        self.acked = 0
        self._reset_format()

    def _reset_format(self) -> None:
        pass

    async def body(self) -> None:
        while True:
            try:
                st = os.stat(self.path)
            except FileNotFoundError:
                self.connected = False
                await asyncio.sleep(self.cfg.poll_interval_s)
                continue
            except OSError as err:
                log.warning("%s: %s", self.name, err)
                await asyncio.sleep(self.cfg.poll_interval_s)
                continue
            self.connected = True
            if self.inode != st.st_ino or st.st_size < self.offset:
                if self.inode is not None:
                    self.reopens += 1
                    log.info("%s: file replaced or truncated; reading it from the start", self.name)
                self._reset(st.st_ino)
                r = self._restored
                self._restored = None
                if self._first and r is not None and r.get("inode") == st.st_ino and st.st_size >= r.get("offset", 0):
                    self._resume(r)
                elif self._first and self.cfg.start == "end" and r is None:
                    self._skip_to_end(st.st_size)
            self._first = False
            if st.st_size > self.offset:
                try:
                    items, new_offset = self._read(st.st_size)
                except OSError as err:
                    log.warning("%s: %s", self.name, err)
                    items, new_offset = [], self.offset
                if new_offset != self.offset or items:
                    self.offset = new_offset
                    if items:
                        self.samples += len(items)
                        self.delivered(items)
                        await self.daemon.submit(items, self.origin, ack=lambda off=new_offset: self._ack(off),
                                                 source=self)
                    else:
                        self.acked = new_offset
                    if new_offset < st.st_size:
                        await asyncio.sleep(0)  # more to read: do not wait a poll interval
                        continue
            await asyncio.sleep(self.cfg.poll_interval_s)

    def _ack(self, off) -> None:
        self.acked = max(self.acked, off)

    def _resume(self, r) -> None:
        self.offset = self.acked = int(r.get("offset", 0))

    def _skip_to_end(self, size) -> None:
        self.offset = self.acked = size


class CsvTail(_Tail):
    """Tail a CSV file in the long layout (docs/data-contract.md): the header is read
    once, then every complete new line (ending in a newline) is parsed with
    :func:`monitor.io.csvfile.read_csv`, so units, synonyms and time formats are those of
    ``spiralwatch convert``. A partial last line waits for the next poll."""

    def __init__(self, daemon, cfg):
        super().__init__(daemon, cfg)
        self.header: bytes | None = None
        self._discarding = False

    def _reset_format(self) -> None:
        self.header = None
        self._discarding = False

    def _extra_state(self) -> dict:
        return {"header": None if self.header is None else self.header.decode("utf-8", "replace")}

    def _resume(self, r) -> None:
        super()._resume(r)
        self.header = r.get("header").encode() if r.get("header") else None
        if self.header is None:
            self.offset = self.acked = 0

    def _skip_to_end(self, size) -> None:
        with open(self.path, "rb") as f:
            data = f.read(min(size, 1 << 16))
        self._take_header(data)
        if self.header is not None:
            self.offset = self.acked = size

    def _take_header(self, data: bytes) -> int:
        """Find the header line in ``data`` (from offset 0); returns bytes consumed."""
        pos = 0
        while True:
            nl = data.find(b"\n", pos)
            if nl < 0:
                return 0
            line = data[pos:nl + 1]
            s = line.strip()
            if s and not s.startswith(b"#"):
                self.header = line if line.endswith(b"\n") else line + b"\n"
                return nl + 1
            pos = nl + 1

    def _read(self, size):
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read(min(size - self.offset, self.cfg.max_read_bytes))
        base = self.offset
        if self.header is None:
            used = self._take_header(data)
            if self.header is None:
                return [], base
            data = data[used:]
            base += used
        if self._discarding:  # the rest of a line longer than max_read_bytes
            nl = data.find(b"\n")
            if nl < 0:
                return [], base + len(data)
            data = data[nl + 1:]
            base += nl + 1
            self._discarding = False
        end = data.rfind(b"\n")
        if end < 0:
            if len(data) >= self.cfg.max_read_bytes:  # no newline in a whole read: give the line up
                self.reject("malformed row", self.origin, f"line at byte {base} longer than max_read_bytes = "
                            f"{self.cfg.max_read_bytes}")
                self._discarding = True
                return [], base + len(data)
            return [], base
        new_offset = base + end + 1
        lines = []
        for k, line in enumerate(data[:end + 1].splitlines(keepends=True)):
            if not line.strip():
                continue
            why = _screen(line)
            if why is not None:
                self.reject("malformed row", self.origin, f"line {k + 1} after byte {base}: {why}")
            else:
                lines.append(line)
        return self._parse(lines, base), new_offset

    def _parse(self, lines: list, base: int) -> list:
        """Sample dicts of the screened ``lines``; one batch, or line by line should the
        reader raise on the batch."""
        if not lines:
            return []
        try:
            return self._parse_batch(lines, base)
        except Exception as err:  # noqa: BLE001 - whatever a reader raises: retry line by line
            if len(lines) == 1:
                self.reject("malformed row", self.origin, f"line after byte {base}: {err}"[:200])
                return []
        items = []
        for line in lines:
            try:
                items.extend(self._parse_batch([line], base))
            except Exception as err:  # noqa: BLE001
                self.reject("malformed row", self.origin, f"line after byte {base}: {err}"[:200])
        return items

    def _parse_batch(self, lines: list, base: int) -> list:
        from monitor.io.csvfile import read_csv

        mr = self.daemon.machines.get(self.cfg.machine)
        probes = mr.cfg.probes if mr is not None else None
        fd, tmp = tempfile.mkstemp(suffix=".csv", prefix="spiralwatch-tail-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.header)
                f.writelines(lines)
            rec = read_csv(tmp, layout="long", probes=probes, speed_rpm=self.cfg.speed_rpm)
        except Exception as err:  # noqa: BLE001 - whatever the reader raises; the message names our file
            raise _ReadFailed(f"{type(err).__name__}: {str(err).replace(tmp, str(self.path))}") from err
        finally:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        rep = rec.report
        for reason, n in rep.rejected.items():
            ex = ", ".join(rep.examples.get(reason, [])[:3]).replace(tmp, str(self.path))
            self.reject(reason, self.origin, f"{n} in lines after byte {base}: {ex}", n=n)
        df = rec.samples
        m = self.cfg.machine
        return [{"machine": m, "t": t, "probe": p, "amplitude_um_pp": a, "phase_lag_deg": ph, "speed_rpm": sp,
                 "quality": q}
                for t, p, a, ph, sp, q in zip(df["t_s"].tolist(), df["probe"].tolist(),
                                              df["amplitude_um_pp"].tolist(), df["phase_lag_deg"].tolist(),
                                              df["speed_rpm"].tolist(), df["quality"].tolist())]


class _ReadFailed(Exception):
    """The CSV reader raised on a batch of lines (any exception, renamed)."""


def _screen(line: bytes) -> str | None:
    """Why a CSV line of the tail cannot be a row (None when it may be)."""
    if line.count(b'"') % 2:
        return "unterminated quote"
    if len(line) > CSV_FIELD_LIMIT and max(len(c) for c in line.replace(b";", b",").split(b",")) > CSV_FIELD_LIMIT:
        return f"a field longer than {CSV_FIELD_LIMIT} bytes"
    return None


_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 1, 2, 3, 4, 5, 6, 0x0F


class McapTail(_Tail):
    """Tail a growing MCAP file written by another program.

    mcap has no tailing reader, and a chunked file shows its messages only when a chunk
    is closed. This tail keeps the offset of the last *complete top-level record* and,
    at every poll, parses the records from there: schemas and channels are remembered,
    messages (bare, or inside a complete chunk) decoded; an incomplete record at the end
    (a chunk still being written) is left for the next poll, read again from the same
    offset. The data-end record stops the tail (the file is finished). Topics read:
    ``/vibration/1x`` and ``/machine/events``; others are skipped.
    """

    def __init__(self, daemon, cfg):
        super().__init__(daemon, cfg)
        self.channels: dict[int, str] = {}
        self.finished = False
        self.skip_before = 0  # after a restart: records ending before this were processed

    def _reset_format(self) -> None:
        self.channels = {}
        self.finished = False

    def _resume(self, r) -> None:
        # channels are declared early in the file: read again from the start, but only
        # deliver messages of records that end after the checkpointed offset
        self.skip_before = int(r.get("offset", 0))

    def _skip_to_end(self, size) -> None:
        self.skip_before = size

    def _read(self, size):
        if self.finished:
            return [], self.offset
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk

        items = []
        m = self.cfg.machine
        with open(self.path, "rb") as f:
            pos = self.offset
            if pos == 0:
                magic = f.read(8)
                if len(magic) < 8:
                    return [], 0
                if magic != _MAGIC:
                    log.error("%s: not an MCAP file (no magic); not tailing it", self.name)
                    self.finished = True
                    return [], 0
                pos = 8
            f.seek(pos)
            budget = self.cfg.max_read_bytes
            while budget > 0:
                head = f.read(9)
                if len(head) < 9:
                    break
                op, ln = struct.unpack("<BQ", head)
                if op == 0 or 0x0F < op < 0x80:
                    log.error("%s: corrupt record (opcode 0x%02x) at byte %d; waiting for the file to be replaced",
                              self.name, op, pos)
                    self.finished = True
                    break
                if pos + 9 + ln > size:
                    break  # incomplete: read again from pos at the next poll
                body = f.read(ln)
                if len(body) < ln:
                    break
                end = pos + 9 + ln
                deliver = end > self.skip_before
                try:
                    if op == _OP_CHANNEL:
                        ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                        self.channels[ch.id] = ch.topic
                    elif op == _OP_MESSAGE and deliver:
                        self._message(body, items, m)
                    elif op == _OP_CHUNK:
                        ch = Chunk.read(ReadDataStream(io.BytesIO(body)))
                        self._chunk(ch, items, m, deliver)
                    elif op in (_OP_DATA_END, _OP_FOOTER):
                        self.finished = True
                        pos = end
                        break
                except Exception as err:  # noqa: BLE001 - a bad record: count, skip it
                    self.reject("malformed message", self.origin, f"record at byte {pos}: {err}")
                pos = end
                budget -= 9 + ln
        return items, pos

    def _chunk(self, ch, items, m, deliver) -> None:
        data = ch.data
        if ch.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=ch.uncompressed_size)
        elif ch.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(data)
        elif ch.compression:
            raise ValueError(f"unknown chunk compression {ch.compression!r}")
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel

        p, n = 0, len(data)
        while p + 9 <= n:
            op, ln = struct.unpack_from("<BQ", data, p)
            body = data[p + 9:p + 9 + ln]
            p += 9 + ln
            if op == _OP_CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(bytes(body))))
                self.channels[c.id] = c.topic
            elif op == _OP_MESSAGE and deliver:
                self._message(body, items, m)

    def _message(self, body, items, m) -> None:
        cid, _seq, lt, _pt = struct.unpack_from("<HIQQ", body, 0)
        topic = self.channels.get(cid)
        if topic not in ("/vibration/1x", "/machine/events"):
            return
        try:
            d = json.loads(bytes(body[22:]))
        except ValueError:
            self.reject("malformed message", self.origin, f"{topic}: not JSON")
            return
        if not isinstance(d, dict):
            self.reject("malformed message", self.origin, f"{topic}: not an object")
            return
        t = d.get("t_s", lt / 1e9)
        if topic == "/vibration/1x":
            items.append({"machine": m, "t": t, "probe": d.get("probe"), "amplitude_um_pp": d.get("amplitude_um_pp"),
                          "phase_lag_deg": d.get("phase_lag_deg"), "speed_rpm": d.get("speed_rpm"),
                          "quality": d.get("quality", "good")})
        else:
            items.append({"machine": m, "t": t, "event": d.get("kind"), "value": d.get("value"),
                          "text": d.get("text", "")})
