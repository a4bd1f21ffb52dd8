"""The MCAP format, in one place: magic, opcodes, record layouts, the crash-tolerant scan,
and a chunked writer (format v0) with a fast message path.

Everything that writes or parses MCAP bytes by hand goes through this module: the
recorder's writer (:class:`McapFile`), the reader (:mod:`hqm_twin.replay.reader`, through
:func:`chunk_records`, :func:`read_record` and :func:`scan`) and the test fixtures.

Why not ``mcap.writer.Writer``: it builds a ``Message`` dataclass, five ``struct.pack``
calls and a seek per message, about two thirds of the recorder's time per sample (see
``benchmarks/bench_recorder.py``). Here a message is one ``struct.pack`` appended to a
``bytearray`` plus two ints appended to its channel's message index; every other record
(header, schema, channel, chunk index, metadata, attachment, statistics, summary offsets,
footer) is serialised by ``mcap.records``, so the file is exactly what the spec says and
what mcap's readers (and Foxglove, the mcap CLI ...) read. The tests check files with
mcap's own readers, CRCs validated, and check every message index entry.

Layout choices: schemas and channels are written *outside* chunks, to the file, when they
are registered (before any message that uses them), and repeated in the summary; so a
streaming reader of a cut file knows every channel even if a chunk is lost. Chunks are
zstd-compressed with their uncompressed CRC; each is followed by its message indexes. The
data section CRC in DataEnd is 0 (not computed), as mcap's writer does by default.
"""

from __future__ import annotations

import io
import os
import struct
import sys
import zlib
from array import array
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO, Protocol

import numba
import numpy as np
import zstandard
from hqm_twin.twin.errors import HqmError
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

# ----------------------------------------------------------------------------- layouts
MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MESSAGE_BODY = MESSAGE_HEAD.size  # 22: channel id + sequence + two times, then the payload
CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
FOOTER_LEN = 9 + 8 + 8 + 4  # a footer record: head + summary start + offset start + crc
_MESSAGE = struct.Struct("<BQHIQQ")  # RECORD_HEAD + MESSAGE_HEAD, packed in one call
_CHUNK_RECORD = struct.Struct("<BQQQQI")  # RECORD_HEAD + CHUNK_HEAD
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, entries byte length
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_LITTLE = sys.byteorder == "little"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_METADATA, OP_ATTACHMENT, OP_STATISTICS, OP_DATA_END = 0x0C, 0x09, 0x0B, 0x0F
OP_MESSAGE_INDEX = 0x07
KNOWN_OPS = frozenset(range(0x01, 0x10))
OP_NAMES = {
    1: "header",
    2: "footer",
    3: "schema",
    4: "channel",
    5: "message",
    6: "chunk",
    7: "message index",
    8: "chunk index",
    9: "attachment",
    10: "attachment index",
    11: "statistics",
    12: "metadata",
    13: "metadata index",
    14: "summary offset",
    15: "data end",
}


class McapFile:
    """Writes one MCAP file to ``stream``; call :meth:`finish` to write the summary."""

    def __init__(self, stream: BinaryIO, *, profile: str = "", library: str = "") -> None:
        self._f = stream
        self._pos = 0
        self._zstd = zstandard.ZstdCompressor(level=3)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._index: dict[int, array] = {}  # channel id -> flat (log time, offset) pairs
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_messages = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._start = 0
        self._end = 0
        self._write(MAGIC)
        self._record(Header(profile, library))

    # ------------------------------------------------------------------ low level
    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._f.write(data)
        self._pos += len(data)

    def _record(self, rec: object) -> tuple[int, int]:
        """Serialise one mcap.records record to the file; (offset, length)."""
        b = RecordBuilder()
        rec.write(b)  # type: ignore[attr-defined]
        data = b.end()
        offset = self._pos
        self._write(data)
        return offset, len(data)

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return len(self._chunk)

    @property
    def chunk_messages(self) -> int:
        return self._chunk_messages

    # ------------------------------------------------------------------ registration
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._schemas[sid] = schema
        self._record(schema)
        return sid

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError("more than 65535 channels in one recording")
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            metadata=dict(metadata),
            schema_id=schema_id,
        )
        self._channels[cid] = channel
        self._counts[cid] = 0
        self._record(channel)
        return cid

    # ------------------------------------------------------------------ messages
    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        chunk = self._chunk
        offset = len(chunk)
        chunk += _MESSAGE.pack(
            Opcode.MESSAGE, MESSAGE_BODY + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = array("Q")
        idx.append(log_time)
        idx.append(offset)
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1

    def end_chunk(self) -> bool:
        """Compress and write the open chunk and its message indexes; False if it was empty."""
        if self._chunk_messages == 0:
            return False
        raw = bytes(self._chunk)
        packed = self._zstd.compress(raw)
        compression = b"zstd"
        body_len = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(packed)
        head = _CHUNK_RECORD.pack(
            Opcode.CHUNK, body_len, self._chunk_start, self._chunk_end, len(raw), zlib.crc32(raw)
        )
        chunk_offset = self._pos
        self._write(
            b"".join(
                (head, _U32.pack(len(compression)), compression, _U64.pack(len(packed)), packed)
            )
        )
        chunk_length = self._pos - chunk_offset
        index_offsets: dict[int, int] = {}
        parts = []
        pos = self._pos
        for cid in sorted(self._index):
            entries = self._index[cid]
            if not _LITTLE:
                entries.byteswap()
            blob = entries.tobytes()
            index_offsets[cid] = pos
            rec = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(blob), cid, len(blob)) + blob
            parts.append(rec)
            pos += len(rec)
            self._counts[cid] += len(entries) // 2
        index_blob = b"".join(parts)
        self._write(index_blob)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=len(index_blob),
                compression="zstd",
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )
        if self._messages == 0:
            self._start, self._end = self._chunk_start, self._chunk_end
        else:
            self._start = min(self._start, self._chunk_start)
            self._end = max(self._end, self._chunk_end)
        self._messages += self._chunk_messages
        self._chunk = bytearray()
        self._index = {}
        self._chunk_messages = 0
        return True

    # ------------------------------------------------------------------ other records
    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        offset, length = self._record(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        att = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )
        offset, length = self._record(att)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    # ------------------------------------------------------------------ the end
    def finish(self) -> None:
        """Last chunk, DataEnd, the summary (repeated schemas and channels, statistics,
        chunk/attachment/metadata indexes, summary offsets), the footer and the magic."""
        self.end_chunk()
        self._record(DataEnd(0))
        summary_start = self._pos
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            if not records:
                return
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(opcode, summary_start + start, b.count - start))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        stats = Statistics(
            message_count=self._messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start,
            message_end_time=self._end,
            channel_message_counts={c: n for c, n in self._counts.items() if n},
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        # the footer's CRC covers the summary and the footer up to (not including) the CRC
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            crc,
        )
        self._write(summary)
        self._record(Footer(summary_start, summary_offset_start, crc))
        self._write(MAGIC)


# ----------------------------------------------------------------------------- reading
SIGNATURES = (
    (b"\x89PNG", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"PK\x03\x04", "a zip archive"),
    (b"\x1f\x8b", "a gzip file"),
    (b"\x28\xb5\x2f\xfd", "a zstd file"),
    (b"SQLite format", "an SQLite database"),
    (b"RRF", "a rerun .rrd file"),
    (b"\x7fELF", "an executable"),
    (b"{", "JSON text"),
    (b"[", "JSON or TOML text"),
)


class FormatError(HqmError):
    """Bytes that break the MCAP format (a corrupt chunk, a record cut inside a chunk)."""


def magic_problem(head: bytes, size: int) -> str | None:
    """Why a file starting with ``head`` (of ``size`` bytes) is no MCAP file, or None."""
    if size == 0:
        return "empty file, not an MCAP recording"
    if head == MAGIC:
        return None
    if MAGIC.startswith(head):
        return f"cut short inside the MCAP magic ({size} bytes)"
    what = next((name for sig, name in SIGNATURES if head.startswith(sig)), None)
    detail = f"it looks like {what}" if what else f"it starts with {head!r}"
    return f"not an MCAP file ({detail})"


def chunk_records(body: bytes) -> bytes:
    """Decompress a chunk record body and check its CRC; returns its inner records."""
    try:
        _start, _end, usize, ucrc = CHUNK_HEAD.unpack_from(body, 0)
        (clen,) = _U32.unpack_from(body, CHUNK_HEAD.size)
        p = CHUNK_HEAD.size + 4
        compression = body[p : p + clen].decode()
        p += clen
        (rlen,) = _U64.unpack_from(body, p)
        p += 8
        raw = body[p : p + rlen]
    except (struct.error, UnicodeDecodeError) as e:
        raise FormatError(f"bad chunk header ({e})") from None
    if len(raw) != rlen:
        raise FormatError("chunk data is cut")
    if compression == "zstd":
        try:
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
        except zstandard.ZstdError as e:
            raise FormatError(f"zstd: {e}") from None
    elif compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise FormatError(
                "lz4-compressed chunk, and the lz4 package is not installed"
            ) from None
        try:
            data = lz4.frame.decompress(raw)
        except RuntimeError as e:
            raise FormatError(f"lz4: {e}") from None
    elif compression == "":
        data = bytes(raw)
    else:
        raise FormatError(f"unknown compression {compression!r}")
    if len(data) != usize:
        raise FormatError(f"decompressed to {len(data)} bytes, expected {usize}")
    if ucrc != 0 and zlib.crc32(data) != ucrc:
        raise FormatError("CRC mismatch")
    return data


def read_record(op: int, body: bytes) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if op == OP_HEADER:
        return Header.read(stream)
    if op == OP_SCHEMA:
        return Schema.read(stream)
    if op == OP_CHANNEL:
        return Channel.read(stream)
    if op == OP_METADATA:
        return Metadata.read(stream)
    if op == OP_ATTACHMENT:
        return Attachment.read(stream)
    if op == OP_STATISTICS:
        return Statistics.read(stream)
    if op == OP_FOOTER:
        return Footer.read(stream)
    return None


def inner_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record in a chunk; raises FormatError."""
    pos, end = 0, len(data)
    while pos < end:
        if end - pos < 9:
            raise FormatError("cut record header inside chunk")
        op, length = RECORD_HEAD.unpack_from(data, pos)
        body = pos + 9
        if body + length > end:
            raise FormatError("record runs past the end of its chunk")
        if op == OP_MESSAGE and length < 22:
            raise FormatError("message record too short")
        yield op, body, body + length
        pos = body + length


class ScanSink(Protocol):
    """What :func:`scan` fills: the records it read and where the messages are."""

    channels: dict[int, Any]

    def add(self, rec: Any) -> None: ...
    def count(self, cid: int, log_time: int) -> None: ...
    def segment(self, offset: int, length: int, chunk: bool) -> None: ...
    def skip(self, offset: int, end: int, messages: int | None, reason: str) -> None: ...


def index_entries(body: bytes) -> int | None:
    """Messages a MessageIndex record body lists (channel u16, then a u32-prefixed array of
    (log_time u64, offset u64)); None if the body is malformed."""
    if len(body) < 6:
        return None
    (n,) = struct.unpack_from("<I", body, 2)
    if n % 16 or 6 + n > len(body):
        return None
    return n // 16


def chunk_index_count(f: BinaryIO, chunk_offset: int, chunk_length: int, size: int) -> int | None:
    """Messages the message indexes right after a chunk list for it (how much a skipped chunk
    held); None when they are absent or unreadable. Leaves the file position undefined."""
    pos = chunk_offset + 9 + chunk_length
    total, seen = 0, False
    while pos + 9 <= size:
        f.seek(pos)
        op, length = RECORD_HEAD.unpack(f.read(9))
        if op != OP_MESSAGE_INDEX or pos + 9 + length > size:
            break
        n = index_entries(f.read(length))
        if n is None:
            return None
        total += n
        seen = True
        pos += 9 + length
    return total if seen else None


@dataclass(frozen=True)
class ScanEnd:
    """Where a scan stopped: the offset understood, why it stopped early, a footer seen."""

    pos: int
    reason: str  # empty when the data section was read whole
    footer: bool


def scan(f: BinaryIO, size: int, b: ScanSink) -> ScanEnd:
    """Record by record from the start (the crash-tolerant path, like ``mcap recover``);
    a chunk whose content is corrupt (CRC, compression, inner records) but whose framing is
    intact is skipped and reported to ``b.skip`` (with the message count its indexes give);
    the scan stops at the first truncated record or broken framing. Every complete chunk
    before it counts.
    Raises :class:`FormatError` when not even the header can be read."""
    pos = 8
    f.seek(pos)
    reason = ""
    footer = False
    while pos < size:
        head = f.read(9)
        if len(head) < 9:
            reason = f"record header cut at offset {pos}"
            break
        op, length = RECORD_HEAD.unpack(head)
        name = OP_NAMES.get(op, f"opcode {op:#x}")
        if op == 0 or (op not in KNOWN_OPS and op < 0x80):
            reason = f"invalid record (opcode {op:#x}) at offset {pos}"
            break
        if pos + 9 + length > size:
            reason = (
                f"{name} record at offset {pos} is cut: {length} bytes declared, "
                f"{size - pos - 9} present"
            )
            break
        if pos == 8 and op != OP_HEADER:
            raise FormatError("corrupt MCAP file: no header after the magic")
        if op == OP_CHUNK:
            body = f.read(length)
            found: list[tuple[int, int]] = []
            inner: list[Any] = []
            try:
                data = chunk_records(body)
                known = set(b.channels)
                for iop, s, e in inner_records(data):
                    if iop == OP_MESSAGE:
                        cid, _seq, lt, _pt = MESSAGE_HEAD.unpack_from(data, s)
                        if cid not in known:
                            raise FormatError(f"message on unknown channel {cid}")
                        found.append((cid, lt))
                    elif iop in (OP_SCHEMA, OP_CHANNEL):
                        rec = read_record(iop, data[s:e])
                        inner.append(rec)
                        if iop == OP_CHANNEL:
                            known.add(rec.id)
            except Exception as e:
                # The chunk's own framing is intact (its length fits the file): skip it, as
                # ``mcap recover`` does, say what it held, and go on with the next record.
                why = str(e) if isinstance(e, FormatError) else type(e).__name__
                here = f.tell()
                n = chunk_index_count(f, pos, length, size)
                f.seek(here)
                b.skip(pos, pos + 9 + length, n, f"corrupt chunk: {why}")
                pos += 9 + length
                continue
            for rec in inner:
                b.add(rec)
            for cid, lt in found:
                b.count(cid, lt)
            b.segment(pos, length, True)
        elif op in (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_ATTACHMENT, OP_FOOTER):
            body = f.read(length)
            try:
                rec = read_record(op, body)
            except Exception as e:  # struct/Unicode/EOF from a corrupt record
                if pos == 8:
                    raise FormatError(f"corrupt MCAP header ({type(e).__name__})") from None
                reason = f"corrupt {name} record at offset {pos}"
                break
            b.add(rec)
            if op == OP_FOOTER:
                pos += 9 + length
                if f.read(8) == MAGIC:
                    footer = True
                    pos += 8
                else:
                    reason = f"closing magic missing after the footer at offset {pos - 9 - length}"
                break
        elif op == OP_MESSAGE:
            body = f.read(length)
            if length < 22:
                reason = f"corrupt message record at offset {pos}"
                break
            cid, _seq, lt, _pt = MESSAGE_HEAD.unpack_from(body, 0)
            if cid not in b.channels:
                reason = f"message on unknown channel {cid} at offset {pos}"
                break
            b.count(cid, lt)
            b.segment(pos, length, False)
        else:
            f.seek(length, io.SEEK_CUR)  # indexes, statistics, data end, user records
        pos += 9 + length
    return ScanEnd(pos, reason, footer)


class _Counter:
    """A :class:`ScanSink` that only counts messages."""

    def __init__(self) -> None:
        self.channels: dict[int, Any] = {}
        self.messages = 0

    def add(self, rec: Any) -> None:
        if isinstance(rec, Channel):
            self.channels[rec.id] = rec

    def count(self, cid: int, log_time: int) -> None:
        self.messages += 1

    def segment(self, offset: int, length: int, chunk: bool) -> None:
        pass

    def skip(self, offset: int, end: int, messages: int | None, reason: str) -> None:
        pass


def count_messages(path: str | os.PathLike[str]) -> int | None:
    """Messages a scan recovers from the file (complete or cut short); None when it is no
    readable MCAP file."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if magic_problem(f.read(8), size) is not None:
                return None
            counter = _Counter()
            scan(f, size, counter)
            return counter.messages
    except (OSError, FormatError):
        return None


# ----------------------------------------------------------------------------- fast summary
OP_CHUNK_INDEX, OP_ATTACHMENT_INDEX, OP_METADATA_INDEX = 0x08, 0x0A, 0x0D
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQ")  # message start/end time, chunk offset, length


@dataclass
class QuickSummary:
    """The summary section as :func:`read_summary` reads it: schemas, channels, statistics,
    the chunk index reduced to what a reader needs (offset, length, message time range) and
    where the metadata and attachment records are. A day-long recording closes a chunk a
    second (86 400 chunk indexes): record by record through the mcap library that takes
    seconds; here, one struct unpack per chunk index."""

    header: Header | None
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunks: np.ndarray  # (N, 4) uint64: message start time, end time, chunk offset, length
    metadata_offsets: list[int]
    attachment_offsets: list[int]


def _record_at(f: BinaryIO, offset: int, size: int) -> tuple[int, bytes]:
    f.seek(offset)
    head = f.read(9)
    if len(head) != 9:
        raise FormatError(f"cut record at offset {offset}")
    op, length = RECORD_HEAD.unpack(head)
    if offset + 9 + length > size:
        raise FormatError(f"record at offset {offset} runs past the end of the file")
    return op, f.read(length)


def read_summary(f: BinaryIO, size: int) -> QuickSummary | None:
    """The summary of a complete file (footer and closing magic present), or None when the
    file has no usable summary. Raises :class:`FormatError` on a corrupt one."""
    if size < len(MAGIC) * 2 + FOOTER_LEN:
        return None
    f.seek(size - len(MAGIC) - FOOTER_LEN)
    tail = f.read(FOOTER_LEN + len(MAGIC))
    if tail[-len(MAGIC) :] != MAGIC:
        return None
    op, length = RECORD_HEAD.unpack_from(tail, 0)
    if op != OP_FOOTER or length != FOOTER_LEN - 9:
        return None
    summary_start, summary_offset_start = struct.unpack_from("<QQ", tail, 9)
    if summary_start == 0:
        return None
    end = summary_offset_start or (size - len(MAGIC) - FOOTER_LEN)
    if not len(MAGIC) <= summary_start <= end <= size:
        raise FormatError("summary offsets point outside the file")
    f.seek(summary_start)
    data = f.read(end - summary_start)
    hop, hbody = _record_at(f, len(MAGIC), size)
    header = read_record(hop, hbody) if hop == OP_HEADER else None
    out = QuickSummary(header, {}, {}, None, np.empty((0, 4), np.uint64), [], [])
    buf = np.frombuffer(data, dtype=np.uint8)
    ops, bodies, ends, ok = _record_table(buf)
    if not ok:
        raise FormatError("cut record in the summary")
    ci = np.flatnonzero(ops == OP_CHUNK_INDEX)
    if len(ci):  # message start/end time, chunk offset, chunk length: 4 u64 at the body
        cols = buf[bodies[ci, None] + np.arange(32)].copy().view("<u8").reshape(-1, 4)
        out.chunks = cols
    for i in np.flatnonzero(ops != OP_CHUNK_INDEX).tolist():
        op, body, end = int(ops[i]), int(bodies[i]), int(ends[i])
        if op == OP_METADATA_INDEX:
            out.metadata_offsets.append(_U64.unpack_from(data, body)[0])
        elif op == OP_ATTACHMENT_INDEX:
            out.attachment_offsets.append(_U64.unpack_from(data, body)[0])
        elif op in (OP_SCHEMA, OP_CHANNEL, OP_STATISTICS):
            rec = read_record(op, data[body:end])
            if op == OP_SCHEMA:
                out.schemas[rec.id] = rec
            elif op == OP_CHANNEL:
                out.channels[rec.id] = rec
            else:
                out.statistics = rec
    return out


@numba.njit(cache=True, nogil=True)
def _record_table(buf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """(opcode, body start, body end) of every record in a run of records, and whether the
    run ends exactly at the end of the buffer (a serial walk: compiled, it takes ~1 ms for
    the ~86 400 chunk indexes of a day-long recording)."""
    n = buf.shape[0]
    cap = max(16, n // 40)
    ops = np.empty(cap, np.uint8)
    bodies = np.empty(cap, np.int64)
    ends = np.empty(cap, np.int64)
    k = 0
    pos = 0
    while pos < n:
        if n - pos < 9:
            return ops[:k], bodies[:k], ends[:k], False
        length = 0
        for j in range(8):
            length |= np.int64(buf[pos + 1 + j]) << (8 * j)
        body = pos + 9
        end = body + length
        if length < 0 or end > n:
            return ops[:k], bodies[:k], ends[:k], False
        if k == cap:
            cap *= 2
            ops2 = np.empty(cap, np.uint8)
            bodies2 = np.empty(cap, np.int64)
            ends2 = np.empty(cap, np.int64)
            ops2[:k] = ops[:k]
            bodies2[:k] = bodies[:k]
            ends2[:k] = ends[:k]
            ops, bodies, ends = ops2, bodies2, ends2
        ops[k] = buf[pos]
        bodies[k] = body
        ends[k] = end
        k += 1
        pos = end
    return ops[:k], bodies[:k], ends[:k], True


def warm_up() -> None:
    """Load the compiled summary walk from numba's cache now (a few tenths of a second of
    CPU at its first call): ``hqm run`` does it while SUMO starts, not at its read-back."""
    _record_table(np.empty(0, np.uint8))


def records_at(f: BinaryIO, offsets: list[int], size: int) -> Iterator[Any]:
    """The records (metadata, attachments) at these file offsets."""
    for off in offsets:
        op, body = _record_at(f, off, size)
        rec = read_record(op, body)
        if rec is not None:
            yield rec


# ----------------------------------------------------------------------------- recovery
def chunk_header(f: BinaryIO, offset: int) -> tuple[str, int, int]:
    """(compression, compressed size, uncompressed size) of the chunk record at ``offset``."""
    f.seek(offset + 9)
    head = f.read(CHUNK_HEAD.size + 4)
    _start, _end, usize, _crc = CHUNK_HEAD.unpack_from(head, 0)
    (clen,) = _U32.unpack_from(head, CHUNK_HEAD.size)
    compression = f.read(clen).decode("utf-8", "replace")
    (rlen,) = _U64.unpack(f.read(8))
    return compression, rlen, usize


class _Collector:
    """A :class:`ScanSink` that keeps every record a copy needs, in file order."""

    def __init__(self) -> None:
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.segments: list[tuple[int, int, bool]] = []
        self.messages = 0

    def add(self, rec: Any) -> None:
        if isinstance(rec, Header):
            self.header = rec
        elif isinstance(rec, Schema):
            self.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            self.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Metadata):
            self.metadata.append(rec)
        elif isinstance(rec, Attachment):
            self.attachments.append(rec)

    def count(self, cid: int, log_time: int) -> None:
        self.messages += 1

    def segment(self, offset: int, length: int, chunk: bool) -> None:
        self.segments.append((offset, length, chunk))


@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover` copied, and what it could not read."""

    messages: int
    chunks: int
    channels: int
    schemas: int
    metadata: int
    attachments: int
    complete_before: bool  # the source had a footer (the copy is a re-indexed copy)
    reason: str  # why the source's tail was unreadable (empty when it was whole)
    bytes_read: int
    file_size: int

    @property
    def bytes_lost(self) -> int:
        return self.file_size - self.bytes_read


def recover(src: BinaryIO, size: int, dst: BinaryIO, note: dict[str, str]) -> RecoverResult:
    """Copy every readable record of ``src`` (complete, cut short or damaged) to ``dst`` as a
    complete, indexed MCAP file: schemas, channels, metadata and attachments as they were,
    every message of every complete chunk with its log time, publish time and sequence, one
    chunk per source chunk, then a ``hqm.recover`` metadata record (``note`` plus what was
    recovered), the summary and the footer — what ``mcap recover`` does. Raises
    :class:`FormatError` when not even the header can be read."""
    problem = magic_problem(src.read(8), size)
    if problem is not None:
        raise FormatError(problem)
    c = _Collector()
    end = scan(src, size, c)
    header = c.header or Header("", "")
    out = McapFile(dst, profile=header.profile, library=header.library)
    schema_ids = {0: 0}
    for old_id, s in sorted(c.schemas.items()):
        schema_ids[old_id] = out.register_schema(s.name, s.encoding, s.data)
    channel_ids: dict[int, int] = {}
    for old_id, ch in sorted(c.channels.items()):
        channel_ids[old_id] = out.register_channel(
            ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), ch.metadata
        )
    for m in c.metadata:
        out.add_metadata(m.name, dict(m.metadata))
    for a in c.attachments:
        out.add_attachment(a.create_time, a.log_time, a.name, a.media_type, bytes(a.data))
    messages = chunks = 0
    for offset, length, is_chunk in c.segments:
        src.seek(offset + 9)
        body = src.read(length)
        if is_chunk:
            data = chunk_records(body)
            for op, s, _e in inner_records(data):
                if op == OP_MESSAGE:
                    cid, seq, lt, pt = MESSAGE_HEAD.unpack_from(data, s)
                    out.add_message(channel_ids[cid], lt, data[s + MESSAGE_BODY : _e], pt, seq)
                    messages += 1
            chunks += out.end_chunk()
        else:
            cid, seq, lt, pt = MESSAGE_HEAD.unpack_from(body, 0)
            out.add_message(channel_ids[cid], lt, body[MESSAGE_BODY:], pt, seq)
            messages += 1
    chunks += out.end_chunk()
    result = RecoverResult(
        messages=messages,
        chunks=chunks,
        channels=len(channel_ids),
        schemas=len(c.schemas),
        metadata=len(c.metadata),
        attachments=len(c.attachments),
        complete_before=end.footer,
        reason=end.reason,
        bytes_read=end.pos,
        file_size=size,
    )
    out.add_metadata(
        "hqm.recover",
        {
            **note,
            "messages": str(messages),
            "source_complete": str(end.footer).lower(),
            "source_bytes": str(size),
            "source_bytes_unreadable": str(result.bytes_lost),
            "reason": end.reason,
        },
    )
    out.finish()
    return result
