"""A chunked MCAP writer (format v0) with a fast message path.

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

import struct
import sys
import zlib
from array import array
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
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

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, entries byte length
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MESSAGE_BODY = 22  # channel id + sequence + two times
_LITTLE = sys.byteorder == "little"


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
            Opcode.MESSAGE, _MESSAGE_BODY + len(data), channel_id, sequence, log_time, publish_time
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
        head = _CHUNK_HEAD.pack(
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
