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

import json
import os
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

from hqm_twin.recorder import mcap_format
from hqm_twin.recorder.mcap_format import (
    FOOTER_LEN,
    MAGIC,
    MESSAGE_HEAD,
    OP_MESSAGE,
    RECORD_HEAD,
    FormatError,
    chunk_records,
    magic_problem,
)
from hqm_twin.twin.errors import HqmError
from hqm_twin.twin.messages import parse_key
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.summary import Summary


class RecordingError(HqmError):
    """A file that cannot be read as a recording. The message is one line, for the user."""


class NotARecording(RecordingError):
    """The file named is not there, or is no MCAP file at all (empty, a directory, a PNG,
    a text file): the wrong argument, a usage mistake. A damaged recording is a plain
    :class:`RecordingError` (a failure)."""

    exit_status = 2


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


@dataclass(frozen=True)
class SkippedChunk:
    """A chunk that could not be read and was skipped (what ``mcap recover`` would drop)."""

    offset: int  # of the chunk record
    end: int  # one past its last byte
    messages: int | None  # what its message indexes list; None when they do not say
    reason: str

    def describe(self) -> str:
        n = "unknown number of" if self.messages is None else str(self.messages)
        return f"chunk at bytes {self.offset}..{self.end} skipped ({n} messages): {self.reason}"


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
    # chunks skipped as unreadable: found by the scan at open, or while reading (a complete
    # file's chunk fails its CRC only when read); complete after one full messages() pass
    skipped: list[SkippedChunk] = field(default_factory=list)

    @property
    def skipped_messages(self) -> int:
        return sum(s.messages or 0 for s in self.skipped)

    def describe_skipped(self) -> list[str]:
        return [s.describe() for s in self.skipped]

    def _skip(self, f: BinaryIO, seg: _Segment, reason: str) -> None:
        if any(s.offset == seg.offset for s in self.skipped):
            return  # a second pass over the same file
        size = os.fstat(f.fileno()).st_size
        n = mcap_format.chunk_index_count(f, seg.offset, seg.length, size)
        f.seek(0)
        self.skipped.append(SkippedChunk(seg.offset, seg.offset + 9 + seg.length, n, reason))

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
                        # whole chunks or nothing: a chunk that fails half-way yields none
                        msgs = list(_messages_in(chunk_records(body), info))
                    except FormatError as e:
                        self._skip(f, seg, f"corrupt chunk: {e}")
                        continue
                    except struct.error:
                        self._skip(f, seg, "corrupt record inside the chunk")
                        continue
                    yield from msgs
                else:
                    cid, seq, lt, pt = MESSAGE_HEAD.unpack_from(body, 0)
                    t = info.get(cid)
                    if t is not None:
                        yield RecordedMessage(t[0], t[1], t[2], seq, lt, pt, body[22:])
        finally:
            f.close()


def _messages_in(
    data: bytes, info: dict[int, tuple[str, str | None, str | None]]
) -> Iterator[RecordedMessage]:
    unpack_rec = RECORD_HEAD.unpack_from
    unpack_msg = MESSAGE_HEAD.unpack_from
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
        self.skipped: list[SkippedChunk] = []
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

    def segment(self, offset: int, length: int, chunk: bool) -> None:
        self.segments.append(_Segment(offset, length, chunk))

    def skip(self, offset: int, end: int, messages: int | None, reason: str) -> None:
        self.skipped.append(SkippedChunk(offset, end, messages, reason))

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
            skipped=list(self.skipped),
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
            raise NotARecording(f"{p}: is a directory, not an MCAP recording")
        f = open(p, "rb")
    except FileNotFoundError:
        raise NotARecording(f"{p}: no such file") from None
    except PermissionError:
        raise RecordingError(f"{p}: permission denied") from None
    except OSError as e:
        raise RecordingError(f"{p}: cannot open: {e.strerror or e}") from None
    with f:
        _check_magic(p, f.read(8), size)
        rec = None
        if size >= 8 + FOOTER_LEN + 8 + 8:
            f.seek(size - 8)
            if f.read(8) == MAGIC:
                rec = _open_complete(p, f, size)
        if rec is None:
            rec = _scan(p, f, size)
    return _with_t(rec)


def _check_magic(p: Path, head: bytes, size: int) -> None:
    problem = magic_problem(head, size)
    if problem is not None:
        raise NotARecording(f"{p}: {problem}")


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
    """Record by record from the start (:func:`mcap_format.scan`); every complete chunk
    before the first truncated or corrupt record is recovered."""
    b = _Builder(p)
    try:
        end = mcap_format.scan(f, size, b)
    except FormatError as e:
        raise RecordingError(f"{p}: {e}") from None
    pos, reason, footer = end.pos, end.reason, end.footer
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
