"""Zenoh samples -> MCAP, in the layout fixed by DESIGN.md (the recorder/replay/viewer contract).

- One channel per key expression: topic = the key (``hqm/s1/obs``), ``message_encoding``
  ``json``, channel metadata ``{"kind": ..., "section": ...}``. A key that
  :func:`hqm_twin.twin.messages.parse_key` cannot parse is still recorded, on a channel with schema
  id 0 and empty channel metadata.
- One schema per message type, registered with the first channel of that type: name
  ``hqm.<kind>``, encoding ``jsonschema``, data = the type's JSON Schema.
- Message data is the payload bytes verbatim (malformed ones included); ``sequence`` is a
  per-channel counter starting at 1 (MCAP reads 0 as "unset").
- zstd chunks (written by :mod:`hqm_twin.recorder.mcap_file`: mcap's record classes, plus a fast
  path for messages); metadata ``hqm.versions`` (always) plus whatever the caller passes
  (``hqm.run``, ``hqm.twin`` ...); attachments passed as ``(name, bytes)`` (TOML files get
  ``application/toml``).

Chunk and flush policy (what a ``kill -9`` can lose). A chunk is closed, compressed, written
and flushed to the OS (``flush()`` on the file, no fsync: a killed process loses nothing the
OS already has) as soon as either

- it holds ``chunk_size`` bytes of records (default 1 MiB: about 3,000 obs messages; at
  50k msg/s a chunk closes every ~70 ms), or
- its oldest message is ``flush_interval_s`` old (default 1 s), checked on every write
  against the message's log time and, when the stream goes quiet, by :meth:`tick`, which
  the recorder service calls every ``flush_interval_s / 10`` of wall time.

So a killed recorder loses at most the open chunk, i.e. about ``flush_interval_s`` of
messages, and everything before it reads back through :func:`hqm_twin.replay.reader.open_recording`
(MCAP's streaming reader recovers every complete chunk of a file that has no footer).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import mimetypes
import os
import platform
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from hqm_twin.recorder.mcap_format import McapFile
from hqm_twin.twin.errors import HqmError
from hqm_twin.twin.messages import KINDS, json_schema, parse_key, schema_name

PROFILE = ""  # no well-known MCAP profile fits JSON-over-zenoh; the layout is ours
LIBRARY = "hqm-twin recorder"
DEFAULT_CHUNK_SIZE = 1 << 20
MAX_CHANNELS = 65_000  # MCAP channel ids are uint16; a few left for what a reader adds
DEFAULT_FLUSH_INTERVAL_S = 1.0

_DIST_NAMES = {
    "hqm-twin": "hqm-twin",
    "numpy": "numpy",
    "zenoh": "eclipse-zenoh",
    "mcap": "mcap",
    "zstandard": "zstandard",
    "sumo": "eclipse-sumo",
    "libsumo": "libsumo",
    "rerun": "rerun-sdk",
}


class RecorderError(HqmError):
    """The recording cannot be written (bad path, disk full, closed recorder)."""


def versions() -> dict[str, str]:
    """Package versions for the ``hqm.versions`` metadata record, read without importing."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name, dist in _DIST_NAMES.items():
        try:
            out[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def media_type_of(name: str) -> str:
    if name.lower().endswith(".toml"):
        return "application/toml"
    if name.lower().endswith((".xml", ".sumocfg")):
        return "application/xml"
    if name.lower().endswith(".log"):
        return "text/plain"
    guessed, _ = mimetypes.guess_type(name)
    return guessed or "application/octet-stream"


def _as_str(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping | list | tuple):
        return json.dumps(value, sort_keys=True, separators=(",", ":"))
    return str(value)


def string_map(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings only: dicts/lists become JSON, the rest ``str()``."""
    return {str(k): _as_str(v) for k, v in values.items()}


class McapRecorder:
    """Writes samples to one MCAP file. Thread-safe: ``write``, ``tick`` and ``close`` lock.

    ``metadata`` maps a record name to its key/value pairs (values become strings);
    ``hqm.versions`` is added unless given. ``attachments`` are ``(name, bytes)`` or
    ``(name, bytes, media_type)``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
        attachments: Iterable[tuple[str, bytes] | tuple[str, bytes, str]] = (),
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        max_channels: int = MAX_CHANNELS,
    ) -> None:
        if not 1 <= max_channels <= MAX_CHANNELS:
            raise ValueError(f"max_channels must be in [1, {MAX_CHANNELS}], got {max_channels}")
        self.max_channels = int(max_channels)
        self.refused = 0  # samples not written: their key would exceed max_channels
        self._refused_keys: set[str] = set()  # distinct refused keys (counted up to a bound)
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s}")
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        self._interval_ns = int(flush_interval_s * 1e9)
        try:
            self._file = open(self.path, "wb")
        except OSError as e:
            raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._chunk_t0_ns: int | None = None
        self._chunk_wall0_ns = 0
        self.messages = 0  # handed to write()
        self.messages_on_disk = 0  # in chunks that reached the OS
        self._chunk_messages = 0
        self.payload_bytes = 0
        self.chunks = 0
        self.closed = False
        try:
            self._writer = McapFile(self._file, profile=PROFILE, library=LIBRARY)
            meta = {name: string_map(values) for name, values in (metadata or {}).items()}
            meta.setdefault("hqm.versions", versions())
            for name, values in meta.items():
                self._writer.add_metadata(name, values)
            now = time.time_ns()
            for att in attachments:
                name, data = att[0], att[1]
                media = att[2] if len(att) > 2 else media_type_of(name)  # type: ignore[misc]
                self._writer.add_attachment(now, now, name, media, bytes(data))
            self._file.flush()
        except OSError as e:
            with contextlib.suppress(OSError):
                self._file.close()
            raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None

    # ------------------------------------------------------------------ channels
    def channel_id(self, key: str) -> int:
        """The channel of a key, registered (with its schema) on first use."""
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        parsed = parse_key(key)
        if parsed is None:
            schema_id, meta = 0, {}
        else:
            section, kind = parsed
            schema_id = self._schema_id(kind)
            meta = {"kind": kind, "section": section}
        cid = self._writer.register_channel(key, "json", schema_id, meta)
        self._channels[key] = cid
        self._sequence[cid] = 0
        return cid

    def _schema_id(self, kind: str) -> int:
        sid = self._schemas.get(kind)
        if sid is None:
            assert kind in KINDS
            data = json.dumps(json_schema(kind)).encode()
            sid = self._writer.register_schema(schema_name(kind), "jsonschema", data)
            self._schemas[kind] = sid
        return sid

    @property
    def keys(self) -> list[str]:
        return list(self._channels)

    @property
    def refused_keys(self) -> int:
        """Distinct keys refused at the channel limit (counted up to 100,000)."""
        return len(self._refused_keys)

    # ------------------------------------------------------------------ writing
    def write(
        self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Append one sample. ``publish_time_ns`` defaults to ``log_time_ns``."""
        with self._lock:
            if self.closed:
                raise RecorderError(f"{self.path}: recorder is closed")
            cid = self._channels.get(key)
            if cid is None:
                if len(self._channels) >= self.max_channels:
                    # MCAP channel ids are 16-bit: at the limit a new key is refused, counted
                    # and reported (summary, exit status), never dropped in silence
                    self.refused += 1
                    if len(self._refused_keys) < 100_000:
                        self._refused_keys.add(key)
                    return
                cid = self.channel_id(key)
            seq = self._sequence[cid] + 1
            self._sequence[cid] = seq
            if self._chunk_t0_ns is None:
                self._chunk_t0_ns = log_time_ns
                self._chunk_wall0_ns = time.monotonic_ns()
            try:
                self._writer.add_message(
                    cid,
                    log_time_ns,
                    payload,
                    log_time_ns if publish_time_ns is None else publish_time_ns,
                    seq & 0xFFFFFFFF,
                )
                self.messages += 1
                self._chunk_messages += 1
                self.payload_bytes += len(payload)
                if (
                    self._writer.chunk_bytes >= self.chunk_size
                    or log_time_ns - self._chunk_t0_ns >= self._interval_ns
                ):
                    self._flush_locked()
            except OSError as e:
                raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None

    def tick(self) -> bool:
        """Close the open chunk if it has been open ``flush_interval_s``; True if it did.

        Call it regularly while the stream may be quiet (the service does, every
        ``flush_interval_s / 10``); a busy stream flushes from :meth:`write` anyway.
        """
        with self._lock:
            if self.closed or self._chunk_t0_ns is None:
                return False
            if time.monotonic_ns() - self._chunk_wall0_ns < self._interval_ns:
                return False
            try:
                self._flush_locked()
            except OSError as e:
                raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None
            return True

    def flush(self) -> None:
        """Close the open chunk now and hand everything to the OS."""
        with self._lock:
            if not self.closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._writer.end_chunk():  # compressed and written with its message indexes
            self.chunks += 1
        self._file.flush()  # to the OS: from here on a kill -9 cannot lose it
        self.messages_on_disk += self._chunk_messages
        self._chunk_messages = 0
        self._chunk_t0_ns = None

    def add_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A metadata record written now (e.g. the recorder's closing figures)."""
        with self._lock:
            if self.closed:
                raise RecorderError(f"{self.path}: recorder is closed")
            try:
                self._writer.add_metadata(name, string_map(values))
            except OSError as e:
                raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None

    def add_attachment(self, name: str, data: bytes, media_type: str | None = None) -> None:
        """An attachment written now (files that exist only once the run is under way)."""
        with self._lock:
            if self.closed:
                raise RecorderError(f"{self.path}: recorder is closed")
            now = time.time_ns()
            try:
                self._writer.add_attachment(
                    now, now, name, media_type or media_type_of(name), bytes(data)
                )
            except OSError as e:
                raise RecorderError(f"cannot write {self.path}: {e.strerror or e}") from None

    def close(self) -> None:
        """Write the last chunk, the indexes, the summary and the footer; close the file."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                if self._writer.chunk_messages:
                    self.chunks += 1
                self._writer.finish()
                self._file.flush()
                self.messages_on_disk += self._chunk_messages
                self._chunk_messages = 0
            except OSError as e:
                raise RecorderError(f"cannot finish {self.path}: {e.strerror or e}") from None
            finally:
                with contextlib.suppress(OSError):  # reported above: the buffer failed too
                    self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
