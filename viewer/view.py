"""``hqm view``: show a recording or the live bus in rerun, or turn recordings into ``.rrd``.

Verbs::

    hqm view run.mcap [whatif.mcap ...] [--save OUT.rrd] [--spawn | --connect-viewer [URL]
                                                          | --serve-web]
    hqm view --live [--save OUT.rrd] [--spawn | --connect-viewer [URL] | --serve-web]
                    [--for S] [--max-messages N] [zenoh flags]

``--save`` alone writes the .rrd headless; with a viewer flag it does both. No flag at all:
spawn a native viewer (which needs a display).

Library API (what ``hqm run`` uses):

- :class:`~hqm_twin.viewer.sink.RerunSink` — ``RerunSink(rec).log_payload(key, payload,
  log_time_ns)``, ``.close()``; the one place that logs (see ``twin/viewer_sink.py`` for the
  entity paths, timelines and the default blueprint).
- :func:`open_stream` — a :class:`ViewerStream` (``.rec``, ``.close()``) for the ``save``,
  ``spawn``, ``connect`` and ``serve-web`` modes. Everything it starts listens on 127.0.0.1.
- :func:`mcap_to_rrd` — one or several MCAP files to one ``.rrd``; deterministic: the
  recording id is a hash of the files' bytes, every time comes from the file, so two
  conversions of the same MCAP hold identical data.
- :func:`log_recordings` — the same into any stream; :func:`run_live` — zenoh ``hqm/**`` into
  a sink until a duration, a message count or a stop event.

Viewer connect flag: zenoh's ``--connect`` is taken by the bus flags, so connecting to a
running rerun viewer is ``--connect-viewer [URL]``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import Recording, RecordingError, open_recording
from hqm_twin.twin.errors import HqmError, UsageError
from hqm_twin.twin.outputs import check_output, replacing_file
from hqm_twin.viewer.sink import PayloadSink, RerunSink, default_blueprint

__all__ = [
    "LAYOUT_VERSION",
    "RerunSink",
    "ViewerError",
    "ViewerStream",
    "add_arguments",
    "deterministic_recording_id",
    "log_recordings",
    "main",
    "mcap_to_rrd",
    "open_stream",
    "read_mcap",
    "run_live",
]

APPLICATION_ID = "hqm-twin"
LAYOUT_VERSION = "hqm-viewer-1"  # goes into the recording id: a new layout, a new id
DEFAULT_VIEWER_PORT = 9876
MODES = ("save", "spawn", "connect", "serve-web")
# File conversion sends each series as columns of up to this many messages' rows (for one
# section ~2,000 steps per chunk): measured 10-15 % faster than one column per series for a
# 2-hour recording, because rerun encodes and writes one batch in its own thread while the
# next is decoded, and it keeps chunks near rerun's own compaction size. Deterministic: the
# cut points depend on the message count only.
CONVERT_FLUSH_MESSAGES = 8192


class ViewerError(HqmError):
    """Bad input or a viewer that cannot be reached: a clear message, no traceback."""


# ---------------------------------------------------------------------- reading MCAP


def read_mcap(path: str | os.PathLike[str]) -> Recording:
    """Open one recording with the project's reader (``hqm_twin.replay.reader.open_recording``): a
    complete file through its summary, a file without a footer (a recorder that was killed)
    up to its last complete chunk. Raises :class:`ViewerError` with the reader's message."""
    try:
        return open_recording(path)
    except RecordingError as e:
        err = ViewerError(str(e))
        err.exit_status = e.exit_status  # a missing file stays a usage mistake
        raise err from None


def deterministic_recording_id(paths: Sequence[str | os.PathLike[str]]) -> str:
    """A UUID-shaped id from the files' bytes (not their names) and the layout version."""
    h = hashlib.sha256(LAYOUT_VERSION.encode())
    for p in paths:
        with open(p, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        h.update(b"\x00file\x00")
    return str(uuid.UUID(bytes=h.digest()[:16]))


def source_labels(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Entity prefixes for several files: the stem, with parent folders until unique."""
    ps = [Path(p) for p in paths]
    if len(ps) <= 1:
        return [""] * len(ps)
    for depth in range(1, 6):
        labels = []
        for p in ps:
            parts = [*p.parent.parts[-(depth - 1) :], p.stem] if depth > 1 else [p.stem]
            labels.append("/".join(rr.escape_entity_path_part(x) for x in parts if x not in "/"))
        if len(set(labels)) == len(labels):
            return labels
    return [f"{i}_{rr.escape_entity_path_part(p.stem)}" for i, p in enumerate(ps)]


# ---------------------------------------------------------------------- streams


@dataclass
class ViewerStream:
    """A recording stream and whatever it talks to. ``close()`` flushes and finishes it
    (a saved file gets its footer); a spawned viewer keeps running, a served web viewer is
    stopped by ``close()`` (``wait()`` first to keep serving until Ctrl-C)."""

    rec: rr.RecordingStream
    mode: str
    url: str = ""
    web_url: str = ""
    path: Path | None = None
    process: subprocess.Popen[bytes] | None = None
    owns_process: bool = False

    def wait(self) -> None:
        """Block until the served process exits, Ctrl-C or SIGTERM."""
        if self.process is None:
            return
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
        try:
            self.process.wait()
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)

    def close(self) -> None:
        try:
            self.rec.flush(timeout_sec=10.0)
        finally:
            self.rec.disconnect()
            if self.owns_process and self.process is not None and self.process.poll() is None:
                self.process.terminate()
                try:
                    self.process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait(timeout=10)


def rerun_executable() -> str:
    """The ``rerun`` CLI shipped with rerun-sdk (the venv's), else the one on PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("the rerun CLI was not found (pip install rerun-sdk)")
    return found


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _start_rerun(
    args: list[str], port: int, timeout_s: float, detach: bool
) -> subprocess.Popen[bytes]:
    """Start the rerun CLI and wait until it listens on 127.0.0.1:``port``. Its stderr goes
    to an unlinked temp file (read back if it fails to start), so no pipe can fill up."""
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [rerun_executable(), *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=detach,
            # as rerun's own spawn(): the process is an app of the SDK (no opt-in banner)
            env={**os.environ, "RERUN_APP_ONLY": "true"},
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                err.seek(0)
                text = re.sub(r"\x1b\[[0-9;]*m", "", err.read().decode(errors="replace"))
                lines = [ln for ln in text.strip().splitlines() if ln.strip()]
                errors = [ln for ln in lines if "error" in ln.lower()]
                tail = (errors or lines or [""])[-1].strip()
                raise ViewerError(
                    f"rerun {' '.join(args[:2])} exited with {proc.returncode}: "
                    f"{tail or 'no output'} (no display? try --save OUT.rrd or --serve-web)"
                )
            if _port_open(port):
                return proc
            time.sleep(0.05)
        proc.terminate()
        proc.wait(timeout=10)
    raise ViewerError(f"rerun did not listen on 127.0.0.1:{port} within {timeout_s:g} s")


def open_stream(
    mode: str,
    *,
    application_id: str = APPLICATION_ID,
    recording_id: str | None = None,
    recording_name: str | None = None,
    start_time_ns: int | None = None,
    path: str | os.PathLike[str] | None = None,
    url: str | None = None,
    port: int | None = None,
    web_port: int | None = None,
    memory_limit: str = "50%",
    server_memory_limit: str = "1GiB",
    startup_timeout_s: float = 20.0,
) -> ViewerStream:
    """Make the :class:`rerun.RecordingStream` for one of the modes.

    - ``save``: write ``path`` (.rrd).
    - ``spawn``: start a native viewer listening on 127.0.0.1:``port`` (9876), or use the one
      already listening there, with ``memory_limit`` (the viewer drops the oldest data
      beyond it, which bounds a long live run).
    - ``connect``: a running viewer / proxy at ``url`` (``rerun+http://127.0.0.1:9876/proxy``).
    - ``serve-web``: start ``rerun --serve-web`` bound to 127.0.0.1 (gRPC on ``port``, the web
      viewer on ``web_port``; ``server_memory_limit`` bounds its buffer) and log into it.

    With ``path`` in another mode, the stream also saves to that .rrd (one stream, two
    sinks: what ``hqm run --viewer`` needs). The stream sends no wall-clock properties of its
    own: pass ``recording_name`` and ``start_time_ns`` (file conversion takes them from the
    file).
    """
    if mode not in MODES:
        raise ViewerError(f"unknown viewer mode {mode!r}; one of {', '.join(MODES)}")
    save_to = None if path is None else Path(path)
    if save_to is not None and not save_to.parent.exists():
        raise ViewerError(f"{save_to.parent}: no such directory")
    if mode == "save" and save_to is None:
        raise ViewerError("save mode needs a path (.rrd)")
    rec = rr.RecordingStream(
        application_id,
        recording_id=recording_id or str(uuid.uuid4()),
        send_properties=False,
    )
    stream = ViewerStream(rec, mode, path=save_to)
    if mode == "connect":
        stream.url = url or f"rerun+http://127.0.0.1:{port or DEFAULT_VIEWER_PORT}/proxy"
    elif mode == "spawn":
        p_ = port or DEFAULT_VIEWER_PORT
        if not _port_open(p_):
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise ViewerError(
                    "no display to spawn a viewer on (DISPLAY/WAYLAND_DISPLAY unset): "
                    "use --save OUT.rrd, --serve-web or --connect-viewer URL"
                )
            args = ["--bind", "127.0.0.1", "--port", str(p_), "--memory-limit", memory_limit]
            stream.process = _start_rerun(
                [*args, "--expect-data-soon"], p_, startup_timeout_s, detach=True
            )
        stream.url = f"rerun+http://127.0.0.1:{p_}/proxy"
    elif mode == "serve-web":
        g = port or bus.free_port()
        w = web_port or bus.free_port()
        args = ["--serve-web", "--bind", "127.0.0.1", "--port", str(g)]
        args += ["--web-viewer-port", str(w), "--server-memory-limit", server_memory_limit]
        stream.process = _start_rerun(args, g, startup_timeout_s, detach=False)
        stream.owns_process = True
        stream.url = f"rerun+http://127.0.0.1:{g}/proxy"
        stream.web_url = f"http://127.0.0.1:{w}/?url={stream.url}"
    if mode == "save":
        rec.save(save_to)  # type: ignore[arg-type]
    elif save_to is not None:  # show it and save it: one stream, two sinks
        rec.set_sinks(rr.FileSink(str(save_to)), rr.GrpcSink(stream.url))
    else:
        rec.connect_grpc(stream.url)
    if recording_name:
        rec.send_recording_name(recording_name)
    if start_time_ns is not None:
        rec.send_recording_start_time_nanos(int(start_time_ns))
    # the properties go through rerun's batcher; flush so they precede the data chunks
    # (which the sink sends directly) in a deterministic order
    rec.flush(timeout_sec=10.0)
    return stream


# ---------------------------------------------------------------------- files


def log_recordings(
    rec: rr.RecordingStream,
    paths: Sequence[str | os.PathLike[str] | Recording],
    *,
    prefixes: Sequence[str] | None = None,
    blueprint: bool = True,
) -> dict[str, Any]:
    """Log MCAP recordings into ``rec``, one entity prefix per file; each series is sent as
    columns (``send_columns``) of up to :data:`CONVERT_FLUSH_MESSAGES` messages' rows.
    Returns stats: per file and in total, messages read, logged per kind, rejected per
    reason, sections, rows, whether each file was complete."""
    sources = [p if isinstance(p, Recording) else read_mcap(p) for p in paths]
    labels = list(prefixes) if prefixes is not None else source_labels([s.path for s in sources])
    if len(labels) != len(sources):
        raise ViewerError("one prefix per file")
    per_file = []
    all_sources: list[tuple[str, str]] = []
    status_sources: list[tuple[str, str]] = []
    totals: dict[str, Counter[str]] = {"logged": Counter(), "rejected": Counter()}
    messages = rows = 0
    for src, label in zip(sources, labels, strict=True):
        sink = RerunSink(
            rec,
            prefix=label,
            variant=len(per_file) % 2,
            flush_rows=CONVERT_FLUSH_MESSAGES,
            flush_interval_s=None,
            blueprint=False,
        )
        read = 0
        for m in src.messages():
            read += 1
            sink.log_payload(m.topic, m.data, m.log_time_ns)
        sink.close()
        st = sink.stats()
        st.update(
            path=str(src.path),
            prefix=label,
            messages=read,
            complete=src.complete and not src.skipped,
            recovery=src.recovery.describe(),
            skipped=src.describe_skipped(),
        )
        per_file.append(st)
        all_sources += [(label, s) for s in sink.data_sections]
        status_sources += [(label, s) for s in sink.status_sections]
        totals["logged"].update(sink.logged)
        totals["rejected"].update(sink.rejected)
        messages += read
        rows += st["rows"]
    if blueprint:
        rec.send_blueprint(default_blueprint(all_sources, status_sources))
    return {
        "files": per_file,
        "messages": messages,
        "logged": dict(sorted(totals["logged"].items())),
        "rejected": dict(sorted(totals["rejected"].items())),
        "sections": sorted({s for _, s in all_sources + status_sources}),
        "rows": rows,
        "complete": all(f["complete"] for f in per_file),
    }


def _first_log_time(recordings: Sequence[Recording]) -> int | None:
    for r in recordings:
        t = r.recovery.first_log_time_ns
        if t is not None:
            return int(t)
    return None


def mcap_to_rrd(
    mcap_path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    rrd_path: str | os.PathLike[str],
    *,
    application_id: str = APPLICATION_ID,
    recording_name: str | None = None,
    prefixes: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Convert one MCAP recording (or several, side by side) to one ``.rrd`` file.

    Deterministic: the recording id comes from the files' bytes, the start time from the
    first message's log_time, every time column from the file. Returns the stats of
    :func:`log_recordings` plus ``recording_id``, ``rrd`` and ``wall_s``.
    """
    t0 = time.perf_counter()
    paths = [mcap_path] if isinstance(mcap_path, str | os.PathLike) else list(mcap_path)
    if not paths:
        raise ViewerError("no MCAP file given")
    recordings = [read_mcap(p) for p in paths]  # clear errors before anything is written
    rid = deterministic_recording_id(paths)
    name = recording_name or " + ".join(Path(p).stem for p in paths)
    stream = open_stream(
        "save",
        application_id=application_id,
        recording_id=rid,
        recording_name=name,
        start_time_ns=_first_log_time(recordings),
        path=rrd_path,
    )
    try:
        stats = log_recordings(stream.rec, recordings, prefixes=prefixes)
    finally:
        stream.close()
    stats.update(recording_id=rid, rrd=str(rrd_path), wall_s=time.perf_counter() - t0)
    return stats


# ---------------------------------------------------------------------- live

DISPLAY_FLUSH_S = 0.5  # a live viewer: data shows up within half a second
FILE_FLUSH_S = 30.0  # a live .rrd: chunks of ~30 s, not one per step (~1.4 kB each)


class LiveView:
    """The live outputs of ``hqm view --live`` (and ``hqm run``): a viewer and/or a .rrd.

    A viewer wants data within ``display_flush_s``; a file wants big chunks (a chunk per
    series per flush costs ~1.4 kB of overhead, so flushing a 1 Hz stream every 0.5 s would
    write ~225 MB for two hours instead of ~5 MB). So with both, there are two streams
    (same recording id) and two :class:`RerunSink` s fed the same payloads; a live rate of
    messages makes decoding twice negligible. ``mode`` is an :func:`open_stream` mode;
    ``save`` a .rrd path (alone with ``mode="save"``, else beside the viewer). The file's
    sink also sends once ``file_flush_rows`` messages are pending (``hqm run``: every 2,048,
    so that the run's end does not wait for one big conversion of the last 30 s).
    """

    def __init__(
        self,
        mode: str,
        *,
        save: str | os.PathLike[str] | None = None,
        recording_id: str | None = None,
        display_flush_s: float = DISPLAY_FLUSH_S,
        file_flush_s: float = FILE_FLUSH_S,
        file_flush_rows: int = 65536,
        **stream_kwargs: Any,
    ) -> None:
        rid = recording_id or str(uuid.uuid4())
        self._final: dict[str, Any] = {}
        self.streams: list[ViewerStream] = []
        self.sinks: list[RerunSink] = []
        try:
            if mode != "save":
                self.viewer = open_stream(mode, recording_id=rid, **stream_kwargs)
                self.streams.append(self.viewer)
                self.sinks.append(RerunSink(self.viewer.rec, flush_interval_s=display_flush_s))
            if save is not None:
                kw = {k: v for k, v in stream_kwargs.items() if k in _FILE_KWARGS}
                f = open_stream("save", recording_id=rid, path=save, **kw)
                self.streams.append(f)
                self.sinks.append(
                    RerunSink(f.rec, flush_rows=file_flush_rows, flush_interval_s=file_flush_s)
                )
        except BaseException:
            self.close()
            raise
        if not self.sinks:
            raise ViewerError("save mode needs a path (.rrd)")

    @property
    def where(self) -> str:
        return ", ".join(
            str(s.path) if s.mode == "save" else (s.web_url or s.url) for s in self.streams
        )

    def log_payload(
        self, key: str, payload: bytes | bytearray | memoryview, log_time_ns: int
    ) -> bool:
        ok = True
        for sink in self.sinks:
            ok = sink.log_payload(key, payload, log_time_ns) and ok
        return ok

    def count_rejected(self, reason: str, n: int = 1) -> None:
        for sink in self.sinks:
            sink.count_rejected(reason, n)

    def tick(self) -> None:
        for sink in self.sinks:
            sink.tick()

    def stats(self) -> dict[str, Any]:
        return self.sinks[0].stats() if self.sinks else dict(self._final)

    def close(self) -> None:
        """Flush and close every sink and stream (idempotent; ``stats()`` stays valid)."""
        try:
            for sink in self.sinks:
                sink.close()
            if self.sinks:
                self._final = self.sinks[0].stats()
        finally:
            for st in self.streams:
                st.close()
            self.sinks, self.streams = [], []


_FILE_KWARGS = ("application_id", "recording_name", "start_time_ns")


class LiveFeed:
    """The one live loop: samples of ``key_expr`` from a zenoh session into a sink
    (``hqm view --live`` and the viewer role of ``hqm run``).

    Zenoh's callback only appends to a bounded queue (``queue_size``) and never blocks, so a
    slow viewer never stalls zenoh's receive thread; past the bound a sample is dropped and
    counted as ``overflow`` (reported in the stats and as a rejection in the viewer).
    :meth:`run` drains the queue into the sink until told to stop; :meth:`close` undeclares
    the subscriber and logs what had already arrived."""

    def __init__(
        self,
        session: Any,
        sink: PayloadSink,
        *,
        key_expr: str = "hqm/**",
        queue_size: int = 100_000,
    ) -> None:
        self.sink = sink
        self.queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=queue_size)
        self.overflow = 0
        self.received = 0
        self._closed = False
        self.sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self.overflow += 1

    def run(self, done: Callable[[], bool], max_messages: int | None = None) -> None:
        """Log samples as they arrive until ``done()`` or ``max_messages`` were logged."""
        while not done() and (max_messages is None or self.received < max_messages):
            try:
                item = self.queue.get(timeout=0.05)
            except queue.Empty:
                self.sink.tick()
                continue
            if item is None:  # wake(): look at done() now
                continue
            key, payload, t_ns = item
            self.received += 1
            self.sink.log_payload(key, payload, t_ns)

    def wake(self) -> None:
        """Make :meth:`run` look at its ``done()`` at once instead of at its next 50-ms
        timeout (call it after making ``done()`` true)."""
        try:
            self.queue.put_nowait(None)
        except queue.Full:  # it is busy: it looks at done() after each sample anyway
            pass

    def close(self, max_messages: int | None = None) -> dict[str, Any]:
        """Stop receiving; log what already arrived (up to ``max_messages``) and count the
        overflow into the sink. Idempotent. Returns ``received`` and ``overflow``."""
        if not self._closed:
            self._closed = True
            self.sub.undeclare()
            while max_messages is None or self.received < max_messages:
                try:
                    item = self.queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:  # a wake()
                    continue
                key, payload, t_ns = item
                self.received += 1
                self.sink.log_payload(key, payload, t_ns)
            self.sink.count_rejected("overflow", self.overflow)
        return {"received": self.received, "overflow": self.overflow}


def run_live(
    sink: PayloadSink,
    opts: bus.BusOptions,
    *,
    key_expr: str = "hqm/**",
    duration_s: float | None = None,
    max_messages: int | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    queue_size: int = 100_000,
) -> dict[str, Any]:
    """A :class:`LiveFeed` in the foreground, on a session of its own, until ``duration_s``
    has passed, ``max_messages`` samples were handled, ``stop`` is set or Ctrl-C; samples
    already received by then are still logged. ``ready`` is set once the subscriber is
    declared. Returns the sink's stats plus ``received`` and ``overflow``."""
    deadline = None if duration_s is None else time.monotonic() + duration_s

    def done() -> bool:
        if stop is not None and stop.is_set():
            return True
        return deadline is not None and time.monotonic() >= deadline

    with bus.open_session(opts) as session:
        feed = LiveFeed(session, sink, key_expr=key_expr, queue_size=queue_size)
        if ready is not None:
            ready.set()
        try:
            feed.run(done, max_messages)
        except KeyboardInterrupt:
            pass
        finally:
            counts = feed.close(max_messages)
    sink.close()
    st = sink.stats()
    st.update(counts)
    return st


# ---------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="*", metavar="FILE.mcap", help="recordings to show")
    parser.add_argument("--live", action="store_true", help="subscribe to hqm/** on zenoh")
    parser.add_argument(
        "--save",
        metavar="OUT.rrd",
        help="write a .rrd file (alone: headless; with a viewer flag: both)",
    )
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--spawn", action="store_true", help="spawn a native viewer (default)")
    out.add_argument(
        "--connect-viewer",
        nargs="?",
        const=f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy",
        metavar="URL",
        help="log to a running viewer (default rerun+http://127.0.0.1:9876/proxy)",
    )
    out.add_argument(
        "--serve-web", action="store_true", help="serve the web viewer on 127.0.0.1 until Ctrl-C"
    )
    parser.add_argument(
        "--port",
        type=int,
        default=None,
        help="viewer / gRPC port (spawn: 9876; serve-web: a free one)",
    )
    parser.add_argument(
        "--web-port",
        type=int,
        default=None,
        help="web viewer HTTP port (serve-web; default a free one)",
    )
    parser.add_argument(
        "--memory-limit",
        default="50%",
        help="spawned viewer's memory limit; oldest data dropped beyond it",
    )
    parser.add_argument(
        "--server-memory-limit",
        default="1GiB",
        help="serve-web buffer limit; oldest data dropped beyond it",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing --save file")
    parser.add_argument("--application-id", default=APPLICATION_ID)
    parser.add_argument("--name", default=None, help="recording name")
    live = parser.add_argument_group("live")
    bus.add_wall_duration_args(live, "the live view")
    live.add_argument(
        "--max-messages",
        type=int,
        default=None,
        metavar="N",
        help="stop the live view after N samples",
    )
    live.add_argument(
        "--key", dest="key_expr", default="hqm/**", metavar="KEYEXPR", help="what to show live"
    )
    live.add_argument("--key-expr", dest="key_expr", help=argparse.SUPPRESS)
    live.add_argument(
        "--file-flush",
        type=float,
        default=FILE_FLUSH_S,
        metavar="S",
        help=f"live .rrd: write a chunk every S seconds (default {FILE_FLUSH_S:g})",
    )
    bus.add_zenoh_args(parser)


def _mode(args: argparse.Namespace) -> str:
    if args.connect_viewer:
        return "connect"
    if args.serve_web:
        return "serve-web"
    if args.save and not args.spawn:
        return "save"
    return "spawn"


def _summary(stats: dict[str, Any]) -> str:
    logged = ", ".join(f"{k} {v}" for k, v in stats.get("logged", {}).items()) or "nothing"
    rej = stats.get("rejected", {})
    rej_s = ", ".join(f"{k} {v}" for k, v in rej.items()) if rej else "none"
    secs = ", ".join(stats.get("sections", [])) or "-"
    return f"sections {secs}; logged {logged}; rejected {rej_s}"


def main(args: argparse.Namespace) -> int:
    mode = _mode(args)
    if args.live and args.files:
        raise UsageError("give recordings or --live, not both")
    if not args.live and not args.files:
        raise UsageError("give one or more FILE.mcap, or --live")
    if args.save:  # never over an input, nor over an existing .rrd without --force
        check_output(args.save, inputs=args.files, force=args.force, flag="--save")
    if args.files:
        return _main_files(args, mode)
    return _main_live(args, mode)


def _main_files(args: argparse.Namespace, mode: str) -> int:
    if mode == "save":
        with replacing_file(args.save) as tmp:  # the old .rrd stays until the new one is done
            st = mcap_to_rrd(
                args.files, tmp, application_id=args.application_id, recording_name=args.name
            )
        print(
            f"hqm view: {st['messages']} messages -> {args.save} in {st['wall_s']:.2f} s; "
            + _summary(st)
        )
        _warn_incomplete(st)
        return 0
    paths = list(args.files)
    recordings = [read_mcap(p) for p in paths]
    stream = open_stream(
        mode,
        application_id=args.application_id,
        recording_id=deterministic_recording_id(paths),
        recording_name=args.name or " + ".join(Path(p).stem for p in paths),
        start_time_ns=_first_log_time(recordings),
        path=args.save,
        url=args.connect_viewer,
        port=args.port,
        web_port=args.web_port,
        memory_limit=args.memory_limit,
        server_memory_limit=args.server_memory_limit,
    )
    try:
        st = log_recordings(stream.rec, recordings)
        stream.rec.flush(timeout_sec=10.0)
        print(f"hqm view: {st['messages']} messages -> {stream.url}; " + _summary(st))
        _warn_incomplete(st)
        if mode == "serve-web":
            print(f"hqm view: web viewer at {stream.web_url} (Ctrl-C to stop)")
            stream.wait()
    finally:
        stream.close()
    return 0


def _warn_incomplete(st: dict[str, Any]) -> None:
    for f in st["files"]:
        for line in f.get("skipped", []):
            print(f"hqm view: {f['path']}: {line}", file=sys.stderr)
        if not f["complete"] and not f.get("skipped"):
            print(f"hqm view: {f['path']}: {f['recovery']}", file=sys.stderr)


def _main_live(args: argparse.Namespace, mode: str) -> int:
    opts = bus.options_from_args(args)
    view = LiveView(
        mode,
        save=args.save,
        file_flush_s=args.file_flush,
        application_id=args.application_id,
        recording_name=args.name or "live",
        url=args.connect_viewer,
        port=args.port,
        web_port=args.web_port,
        memory_limit=args.memory_limit,
        server_memory_limit=args.server_memory_limit,
    )
    print(
        f"hqm view: live {args.key_expr} on zenoh ({bus.describe(opts)}) -> {view.where}",
        file=sys.stderr,
    )
    stop = threading.Event()
    # SIGTERM ends the view like Ctrl-C: the .rrd gets its footer
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        st = run_live(
            view,
            opts,
            key_expr=args.key_expr,
            duration_s=args.duration,
            max_messages=args.max_messages,
            stop=stop,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        view.close()
    print(f"hqm view: {st['received']} samples received; " + _summary(st))
    return 0
