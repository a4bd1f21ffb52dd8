"""Read a recording back: the one way every other part (replay, viewer, report) reads MCAP.

``open_recording(path)`` checks the file, reads its summary, metadata, attachments and
schemas, and returns a :class:`Recording`; ``Recording.messages()`` then yields every
message in file order as a :class:`RecordedMessage` (payload bytes verbatim).

Two paths, one result:

- A complete file (footer and summary present, as written by a recorder that was closed or
  got SIGINT/SIGTERM) is read through mcap's seeking reader: summary, metadata and
  attachment indexes, then the chunks the chunk index lists.
- A file without a footer (the recorder was killed) is scanned record by record from the
  start, stopping cleanly at the first truncated or corrupt record; every complete chunk
  before it is recovered. :attr:`Recording.recovery` says what was recovered and why the
  tail was cut.

Chunks are decompressed (their CRC checked) and their message records parsed with
``struct.unpack_from`` directly, one tuple per message, which is several times faster than
building mcap's record objects (see ``benchmarks/bench_recorder.py``).

A missing, empty, foreign (a PNG, a JSON file, ...) or hopelessly corrupt file raises
:class:`RecordingError` with a one-line message naming the file and the problem.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Footer, Header, Metadata, Schema, Statistics
from mcap.summary import Summary

from twin.messages import parse_key

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_FOOTER_LEN = 9 + 8 + 8 + 4

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_METADATA, OP_ATTACHMENT, OP_STATISTICS, OP_DATA_END = 0x0C, 0x09, 0x0B, 0x0F
_KNOWN_OPS = set(range(0x01, 0x10))
_OP_NAMES = {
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
_SIGNATURES = (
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


class RecordingError(Exception):
    """A file that cannot be read as a recording. The message is one line, for the user."""


class RecordedMessage(NamedTuple):
    """One recorded sample: where it went, when, and its payload bytes verbatim."""

    topic: str
    kind: str | None  # obs, pred, ... or None for a key of another shape
    section: str | None
    sequence: int  # the recorder's per-channel counter (1, 2, ...)
    log_time_ns: int  # receive wall time
    publish_time_ns: int  # zenoh timestamp when the sample had one, else log time
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    kind: str | None
    section: str | None
    message_encoding: str
    schema_name: str | None
    metadata: dict[str, str]


@dataclass(frozen=True)
class RecoveryReport:
    """What a read recovered. For a complete file: everything, from the summary."""

    complete: bool
    messages: int
    chunks: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    tail_cut: bool  # bytes at the end could not be read (killed recorder, truncated copy)
    reason: str  # why the tail was cut (empty when it was not)
    bytes_read: int  # offset up to which the file was understood
    file_size: int
    first_t: int | None = None  # simulation step of the first / last message carrying one
    last_t: int | None = None

    @property
    def duration_s(self) -> float:
        if self.first_log_time_ns is None or self.last_log_time_ns is None:
            return 0.0
        return (self.last_log_time_ns - self.first_log_time_ns) / 1e9

    def describe(self) -> str:
        state = "complete" if self.complete else "incomplete (no footer)"
        text = (
            f"{state}: {self.messages} messages in {self.chunks} chunks, "
            f"{self.duration_s:.1f} s of log time"
        )
        if self.first_t is not None:
            text += f", t {self.first_t}..{self.last_t}"
        if self.tail_cut:
            lost = self.file_size - self.bytes_read
            text += f"; last {lost} bytes unreadable ({self.reason})"
        return text


@dataclass
class _Segment:
    """A piece of the data section holding messages: a chunk, or one unchunked message."""

    offset: int  # of the record's opcode byte
    length: int  # record body length
    chunk: bool


@dataclass
class Recording:
    path: Path
    complete: bool
    header_profile: str
    header_library: str
    metadata: dict[str, dict[str, str]]
    attachments: list[tuple[str, str, bytes]]  # (name, media_type, data)
    schemas: dict[str, Any]  # kind (or full schema name if not hqm.*) -> parsed JSON Schema
    channels: dict[int, ChannelInfo]
    recovery: RecoveryReport
    topic_counts: dict[str, int] = field(default_factory=dict)
    _segments: list[_Segment] = field(default_factory=list, repr=False)

    @property
    def message_count(self) -> int:
        return self.recovery.messages

    @property
    def chunk_offsets(self) -> list[int]:
        """File offsets of the chunk records messages are read from, in file order."""
        return [s.offset for s in self._segments if s.chunk]

    @property
    def topics(self) -> list[str]:
        return sorted({c.topic for c in self.channels.values()})

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Every message in file order (= receive order), optionally only some topics."""
        return self._read(self._segments, topics)

    def _read(
        self, segments: list[_Segment], topics: Iterable[str] | None = None
    ) -> Iterator[RecordedMessage]:
        wanted = None if topics is None else set(topics)
        info = {
            cid: (c.topic, c.kind, c.section)
            for cid, c in self.channels.items()
            if wanted is None or c.topic in wanted
        }
        try:
            f = open(self.path, "rb")
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot open: {e.strerror or e}") from None
        try:
            for seg in segments:
                f.seek(seg.offset + 9)
                body = f.read(seg.length)
                if len(body) != seg.length:
                    raise RecordingError(
                        f"{self.path}: file shrank while reading (at offset {seg.offset})"
                    )
                if seg.chunk:
                    try:
                        records = _chunk_records(body)
                    except _Corrupt as e:
                        raise RecordingError(
                            f"{self.path}: corrupt chunk at offset {seg.offset}: {e}"
                        ) from None
                    try:
                        yield from _messages_in(records, info)
                    except struct.error:
                        raise RecordingError(
                            f"{self.path}: corrupt record inside the chunk at offset {seg.offset}"
                        ) from None
                else:
                    cid, seq, lt, pt = _MSG.unpack_from(body, 0)
                    t = info.get(cid)
                    if t is not None:
                        yield RecordedMessage(t[0], t[1], t[2], seq, lt, pt, body[22:])
        finally:
            f.close()


class _Corrupt(Exception):
    pass


def _messages_in(
    data: bytes, info: dict[int, tuple[str, str | None, str | None]]
) -> Iterator[RecordedMessage]:
    unpack_rec = _REC.unpack_from
    unpack_msg = _MSG.unpack_from
    new = tuple.__new__
    cls = RecordedMessage
    pos, end = 0, len(data)
    while pos < end:
        op, length = unpack_rec(data, pos)
        body = pos + 9
        pos = body + length
        if op == OP_MESSAGE:
            cid, seq, lt, pt = unpack_msg(data, body)
            t = info.get(cid)
            if t is not None:
                yield new(cls, (t[0], t[1], t[2], seq, lt, pt, data[body + 22 : pos]))


def _chunk_records(body: bytes) -> bytes:
    """Decompress a chunk record body and check its CRC; returns its inner records."""
    try:
        _start, _end, usize, ucrc = _CHUNK.unpack_from(body, 0)
        (clen,) = _U32.unpack_from(body, _CHUNK.size)
        p = _CHUNK.size + 4
        compression = body[p : p + clen].decode()
        p += clen
        (rlen,) = _U64.unpack_from(body, p)
        p += 8
        raw = body[p : p + rlen]
    except (struct.error, UnicodeDecodeError) as e:
        raise _Corrupt(f"bad chunk header ({e})") from None
    if len(raw) != rlen:
        raise _Corrupt("chunk data is cut")
    if compression == "zstd":
        import zstandard

        try:
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
        except zstandard.ZstdError as e:
            raise _Corrupt(f"zstd: {e}") from None
    elif compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise _Corrupt("lz4-compressed chunk, and the lz4 package is not installed") from None
        try:
            data = lz4.frame.decompress(raw)
        except RuntimeError as e:
            raise _Corrupt(f"lz4: {e}") from None
    elif compression == "":
        data = bytes(raw)
    else:
        raise _Corrupt(f"unknown compression {compression!r}")
    if len(data) != usize:
        raise _Corrupt(f"decompressed to {len(data)} bytes, expected {usize}")
    if ucrc != 0 and zlib.crc32(data) != ucrc:
        raise _Corrupt("CRC mismatch")
    return data


def _read_record(op: int, body: bytes) -> Any:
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


def _inner_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record in a chunk; raises _Corrupt."""
    pos, end = 0, len(data)
    while pos < end:
        if end - pos < 9:
            raise _Corrupt("cut record header inside chunk")
        op, length = _REC.unpack_from(data, pos)
        body = pos + 9
        if body + length > end:
            raise _Corrupt("record runs past the end of its chunk")
        if op == OP_MESSAGE and length < 22:
            raise _Corrupt("message record too short")
        yield op, body, body + length
        pos = body + length


# --------------------------------------------------------------------------- opening


class _Builder:
    """Collects records (from the summary or from a scan) into a Recording."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: list[tuple[str, str, bytes]] = []
        self.segments: list[_Segment] = []
        self.topic_counts: dict[str, int] = {}
        self.counts: dict[int, int] = {}
        self.messages = 0
        self.first: int | None = None
        self.last: int | None = None

    def add(self, rec: Any) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            self.metadata.setdefault(rec.name, {}).update(rec.metadata)
        elif isinstance(rec, Attachment):
            self.attachments.append((rec.name, rec.media_type, bytes(rec.data)))
        elif isinstance(rec, Header):
            self.header = rec

    def count(self, cid: int, log_time: int) -> None:
        self.messages += 1
        self.counts[cid] = self.counts.get(cid, 0) + 1
        if self.first is None or log_time < self.first:
            self.first = log_time
        if self.last is None or log_time > self.last:
            self.last = log_time

    def build(self, complete: bool, report: RecoveryReport) -> Recording:
        schemas: dict[str, Any] = {}
        for s in self.schemas.values():
            if s.encoding != "jsonschema":
                continue
            key = s.name[4:] if s.name.startswith("hqm.") else s.name
            try:
                schemas[key] = json.loads(s.data)
            except (ValueError, UnicodeDecodeError):
                raise RecordingError(f"{self.path}: schema {s.name!r} is not valid JSON") from None
        channels: dict[int, ChannelInfo] = {}
        for c in self.channels.values():
            kind = c.metadata.get("kind") or None
            section = c.metadata.get("section") or None
            if kind is None:
                parsed = parse_key(c.topic)
                if parsed is not None:
                    section, kind = parsed
            schema = self.schemas.get(c.schema_id)
            channels[c.id] = ChannelInfo(
                id=c.id,
                topic=c.topic,
                kind=kind,
                section=section,
                message_encoding=c.message_encoding,
                schema_name=schema.name if schema else None,
                metadata=dict(c.metadata),
            )
        topic_counts: dict[str, int] = {}
        for cid, n in self.counts.items():
            topic = channels[cid].topic if cid in channels else f"<channel {cid}>"
            topic_counts[topic] = topic_counts.get(topic, 0) + n
        return Recording(
            path=self.path,
            complete=complete,
            header_profile=self.header.profile if self.header else "",
            header_library=self.header.library if self.header else "",
            metadata=self.metadata,
            attachments=self.attachments,
            schemas=schemas,
            channels=channels,
            recovery=report,
            topic_counts=topic_counts,
            _segments=self.segments,
        )


_T_RE = re.compile(rb'"t"\s*:\s*(\d+)\s*[,}]')


def _t_of(data: bytes) -> int | None:
    m = _T_RE.search(data)
    return int(m.group(1)) if m else None


def _t_range(rec: Recording) -> tuple[int | None, int | None]:
    """t of the first and of the last message that has one, from the first and last two
    segments only (a few chunks: cheap, and bounded for foreign files without t)."""
    segs = rec._segments
    try:
        first = next((t for m in rec._read(segs[:2]) if (t := _t_of(m.data)) is not None), None)
        if first is None:
            return None, None
        last = None
        for m in rec._read(segs[-2:] if len(segs) > 2 else segs):
            t = _t_of(m.data)
            if t is not None:
                last = t
    except RecordingError:
        return None, None
    return first, last


def _with_t(rec: Recording) -> Recording:
    first, last = _t_range(rec)
    rec.recovery = replace(rec.recovery, first_t=first, last_t=last)
    return rec


def open_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a recording (complete or cut short). Raises :class:`RecordingError`."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if p.is_dir():
            raise RecordingError(f"{p}: is a directory, not an MCAP recording")
        f = open(p, "rb")
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file") from None
    except PermissionError:
        raise RecordingError(f"{p}: permission denied") from None
    except OSError as e:
        raise RecordingError(f"{p}: cannot open: {e.strerror or e}") from None
    with f:
        _check_magic(p, f.read(8), size)
        rec = None
        if size >= 8 + _FOOTER_LEN + 8 + 8:
            f.seek(size - 8)
            if f.read(8) == MAGIC:
                rec = _open_complete(p, f, size)
        if rec is None:
            rec = _scan(p, f, size)
    return _with_t(rec)


def _check_magic(p: Path, head: bytes, size: int) -> None:
    if size == 0:
        raise RecordingError(f"{p}: empty file, not an MCAP recording")
    if head == MAGIC:
        return
    if MAGIC.startswith(head):
        raise RecordingError(f"{p}: cut short inside the MCAP magic ({size} bytes)")
    what = next((name for sig, name in _SIGNATURES if head.startswith(sig)), None)
    detail = f"it looks like {what}" if what else f"it starts with {head!r}"
    raise RecordingError(f"{p}: not an MCAP file ({detail})")


def _open_complete(p: Path, f: BinaryIO, size: int) -> Recording | None:
    """Through the summary; None when the summary is missing or unusable (then: scan)."""
    b = _Builder(p)
    try:
        f.seek(0)
        reader = SeekingReader(f)
        b.add(reader.get_header())
        summary: Summary | None = reader.get_summary()
        if summary is None or not summary.chunk_indexes or summary.statistics is None:
            return None
        if not set(summary.statistics.channel_message_counts) <= set(summary.channels):
            return None  # channels not repeated in the summary: only a scan finds them
        for s in summary.schemas.values():
            b.add(s)
        for c in summary.channels.values():
            b.add(c)
        for m in reader.iter_metadata():
            b.add(m)
        for a in reader.iter_attachments():
            b.add(a)
    except Exception:  # any failure here means: read it the slow way
        return None
    stats = summary.statistics
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.chunk_start_offset + ci.chunk_length > size:
            return None
        b.segments.append(_Segment(ci.chunk_start_offset, ci.chunk_length - 9, True))
    b.counts = dict(stats.channel_message_counts)
    b.messages = stats.message_count
    if stats.message_count:
        b.first, b.last = stats.message_start_time, stats.message_end_time
    report = RecoveryReport(
        complete=True,
        messages=stats.message_count,
        chunks=len(b.segments),
        first_log_time_ns=b.first,
        last_log_time_ns=b.last,
        tail_cut=False,
        reason="",
        bytes_read=size,
        file_size=size,
    )
    return b.build(True, report)


def _scan(p: Path, f: BinaryIO, size: int) -> Recording:
    """Record by record from the start; stops at the first truncated or corrupt record."""
    b = _Builder(p)
    pos = 8
    f.seek(pos)
    reason = ""
    footer = False
    while pos < size:
        head = f.read(9)
        if len(head) < 9:
            reason = f"record header cut at offset {pos}"
            break
        op, length = _REC.unpack(head)
        name = _OP_NAMES.get(op, f"opcode {op:#x}")
        if op == 0 or (op not in _KNOWN_OPS and op < 0x80):
            reason = f"invalid record (opcode {op:#x}) at offset {pos}"
            break
        if pos + 9 + length > size:
            reason = (
                f"{name} record at offset {pos} is cut: {length} bytes declared, "
                f"{size - pos - 9} present"
            )
            break
        if pos == 8 and op != OP_HEADER:
            raise RecordingError(f"{p}: corrupt MCAP file: no header after the magic")
        if op == OP_CHUNK:
            body = f.read(length)
            found: list[tuple[int, int]] = []
            inner: list[Any] = []
            try:
                data = _chunk_records(body)
                known = set(b.channels)
                for iop, s, e in _inner_records(data):
                    if iop == OP_MESSAGE:
                        cid, _seq, lt, _pt = _MSG.unpack_from(data, s)
                        if cid not in known:
                            raise _Corrupt(f"message on unknown channel {cid}")
                        found.append((cid, lt))
                    elif iop in (OP_SCHEMA, OP_CHANNEL):
                        rec = _read_record(iop, data[s:e])
                        inner.append(rec)
                        if iop == OP_CHANNEL:
                            known.add(rec.id)
            except _Corrupt as e:
                reason = f"corrupt chunk at offset {pos}: {e}"
                break
            except Exception as e:  # a corrupt schema/channel record inside the chunk
                reason = f"corrupt chunk at offset {pos}: {type(e).__name__}"
                break
            for rec in inner:
                b.add(rec)
            for cid, lt in found:
                b.count(cid, lt)
            b.segments.append(_Segment(pos, length, True))
        elif op in (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_ATTACHMENT, OP_FOOTER):
            body = f.read(length)
            try:
                rec = _read_record(op, body)
            except Exception as e:  # struct/Unicode/EOF from a corrupt record
                if pos == 8:
                    raise RecordingError(f"{p}: corrupt MCAP header ({type(e).__name__})") from None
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
            cid, _seq, lt, _pt = _MSG.unpack_from(body, 0)
            if cid not in b.channels:
                reason = f"message on unknown channel {cid} at offset {pos}"
                break
            b.count(cid, lt)
            b.segments.append(_Segment(pos, length, False))
        else:
            f.seek(length, io.SEEK_CUR)  # indexes, statistics, data end, user records
        pos += 9 + length
    if b.header is None:
        raise RecordingError(f"{p}: corrupt MCAP file: no readable header ({reason})")
    # A footer followed by the closing magic would have taken the seeking path; reaching
    # it here means the summary was unusable, but the data section was whole.
    tail_cut = bool(reason) or (not footer and pos < size)
    report = RecoveryReport(
        complete=footer,
        messages=b.messages,
        chunks=sum(1 for s in b.segments if s.chunk),
        first_log_time_ns=b.first,
        last_log_time_ns=b.last,
        tail_cut=tail_cut,
        reason=reason,
        bytes_read=pos,
        file_size=size,
    )
    return b.build(footer, report)
