"""The recorder service: every sample on ``hqm/**`` into an MCAP file, verbatim.

``Recorder(session, path, ...)`` declares one subscriber whose zenoh callback only appends
to a bounded inbox (``inbox`` samples, default 2¹⁸) and never waits: a slow disk must not
stall zenoh's receive thread (that would stall every other subscriber of the session and,
through zenoh's queues, close the link). A sample that finds the inbox full is dropped and
counted (``overflow`` in the summary; ``hqm record`` then exits 1: recording everything is
its job). A background thread drains the inbox into
:class:`hqm_twin.recorder.writer.McapRecorder` and acknowledges what it took off the inbox
on ``hqm-flow/<id>`` (bus/flow.py, with its backlog), so producers at full speed stay a
bounded window ahead and never overflow it. A second thread ticks the
writer so a quiet stream still gets its last chunk to disk within ``flush_interval_s``.

It never decodes-and-rejects: every sample is written as it came. It only scans each
payload for ``"seq"`` and ``"run_id"`` (a regular expression over the bytes, not a JSON
decode) to tell, per key, a gap, a duplicate, a reordering or a restart (``run_id``
changed) from the normal case. The first of each kind of event on a key is logged
(``hqm.recorder`` logger, WARNING), later ones are counted; :meth:`Recorder.stop` returns
the figures. A payload without a readable seq counts as ``no_seq`` and is recorded anyway.

A twin's announcement (``hqm/<name>/announce``: its config, seed and version) is recorded like
any sample and also stored as the ``hqm.twin`` metadata record; at start the recorder asks
the twins already up for theirs (a zenoh query), since zenoh keeps no retained samples.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hqm_twin.bus.flow import AckPublisher
from hqm_twin.recorder.resume_cache import ResumeCache
from hqm_twin.recorder.writer import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_FLUSH_INTERVAL_S,
    MAX_CHANNELS,
    McapRecorder,
    RecorderError,
)
from hqm_twin.twin.messages import Announce, MessageError, decode

log = logging.getLogger("hqm.recorder")

INBOX_CAPACITY = 1 << 18  # samples; beyond, dropped and counted (overflow), zenoh never waits
MAX_MISSING_TRACKED = 100_000  # per key: seqs remembered to tell a late arrival from a dup

_SEQ_RE = re.compile(rb'"seq"\s*:\s*(\d+)\s*[,}]')
_RUN_RE = re.compile(rb'"run_id"\s*:\s*"((?:[^"\\]|\\.)*)"')


def scan_seq(payload: bytes) -> tuple[bytes | None, int | None]:
    """(run_id, seq) found in a payload, each None when absent or unreadable."""
    m = _SEQ_RE.search(payload)
    r = _RUN_RE.search(payload)
    return (r.group(1) if r else None, int(m.group(1)) if m else None)


@dataclass
class _Stream:
    """One publisher run on one key: the highest seq so far and the seqs it skipped."""

    max_seq: int
    missing: set[int] = field(default_factory=set)


@dataclass
class KeyStats:
    """What arrived on one key, and what the seq numbers say about it."""

    messages: int = 0
    bytes: int = 0
    gaps: int = 0  # events: seq jumped forward
    missing: int = 0  # seqs skipped by those jumps and never seen since
    duplicates: int = 0  # a seq seen before
    reorders: int = 0  # a skipped seq that arrived late
    restarts: int = 0  # a new run_id, or seq back to 0: numbering restarts, not a gap
    no_seq: int = 0  # payloads without a readable seq
    first_seq: int | None = None
    last_seq: int | None = None
    run_id: str | None = None  # of the latest payload
    runs: int = 0  # distinct run_ids seen
    _streams: dict[str | None, _Stream] = field(default_factory=dict, repr=False)
    _logged: set[str] = field(default_factory=set, repr=False)

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("_streams", "_logged"):
            d.pop(k)
        return d


class SeqTracker:
    """Per-key gap/duplicate/reorder/restart detection from payload seq numbers.

    Each (key, run_id) is its own stream, so two publishers' runs interleaving on one key
    (a replay beside a live run) are not mistaken for gaps: the first payload of a new
    run_id on a key counts as a restart. Within a stream, seq n+1 is normal, a jump forward
    a gap, a skipped seq arriving later a reorder, seq 0 after more a restart (a publisher
    that restarted with the same run_id), anything else seen before a duplicate.
    """

    MAX_STREAMS_PER_KEY = 64

    def __init__(self) -> None:
        self.keys: dict[str, KeyStats] = {}

    def observe(self, key: str, payload: bytes) -> str | None:
        """Account one payload; returns the event it showed (gap, duplicate ...) or None."""
        st = self.keys.get(key)
        if st is None:
            st = self.keys[key] = KeyStats()
        st.messages += 1
        st.bytes += len(payload)
        run_b, seq = scan_seq(payload)
        if seq is None:
            st.no_seq += 1
            return None
        run = run_b.decode("utf-8", "replace") if run_b is not None else None
        if st.first_seq is None:
            st.first_seq = seq
        st.last_seq = seq
        st.run_id = run
        stream = st._streams.get(run)
        if stream is None:
            new_run = bool(st._streams)
            if len(st._streams) >= self.MAX_STREAMS_PER_KEY:
                st._streams.pop(next(iter(st._streams)))
            st._streams[run] = _Stream(seq)
            st.runs += 1
            if new_run:
                st.restarts += 1
                self._log_once(key, st, "restart", f"new run_id {run!r}, seq starts at {seq}")
                return "restart"
            return None
        top = stream.max_seq
        if seq == top + 1:
            stream.max_seq = seq
            return None
        if seq > top + 1:
            skipped = seq - top - 1
            st.gaps += 1
            st.missing += skipped
            if len(stream.missing) + skipped <= MAX_MISSING_TRACKED:
                stream.missing.update(range(top + 1, seq))
            stream.max_seq = seq
            self._log_once(key, st, "gap", f"seq {top} -> {seq} ({skipped} missing)")
            return "gap"
        if seq in stream.missing:
            stream.missing.discard(seq)
            st.missing -= 1
            st.reorders += 1
            self._log_once(key, st, "reorder", f"seq {seq} arrived after {top}")
            return "reorder"
        if seq == 0:
            st._streams[run] = _Stream(0)
            st.restarts += 1
            self._log_once(key, st, "restart", f"seq back to 0 after {top} (run_id {run!r})")
            return "restart"
        st.duplicates += 1
        self._log_once(key, st, "duplicate", f"seq {seq} again (latest {top})")
        return "duplicate"

    @staticmethod
    def _log_once(key: str, st: KeyStats, event: str, detail: str) -> None:
        if event in st._logged:
            return
        st._logged.add(event)
        log.log(
            logging.INFO if event == "restart" else logging.WARNING,
            "%s: %s: %s; further %ss on this key are counted, not logged",
            key,
            event,
            detail,
            event,
        )


_T_RE = re.compile(rb'"t"\s*:\s*(\d+)\s*[,}]')
_DT_RE = re.compile(rb'"dt_s"\s*:\s*([0-9.eE+-]+)\s*[,}]')


def sim_time_ns(payload: bytes) -> int | None:
    """t · dt_s of a payload in ns (its simulated time), or None when it has no step."""
    mt, md = _T_RE.search(payload), _DT_RE.search(payload)
    if mt is None or md is None:
        return None
    try:
        return round(int(mt.group(1)) * float(md.group(1)) * 1e9)
    except (ValueError, OverflowError):
        return None


def _sample_times(sample: Any, now_ns: int) -> int:
    ts = sample.timestamp
    if ts is None:
        return now_ns
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except (AttributeError, ValueError, OverflowError):
        return now_ns


class Recorder:
    """Subscribe to ``key_expr`` on ``session`` and record every sample to ``path``."""

    def __init__(
        self,
        session: Any,
        path: str | os.PathLike[str],
        *,
        key_expr: str = "hqm/**",
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
        attachments: Iterable[tuple[str, bytes] | tuple[str, bytes, str]] = (),
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        inbox: int = INBOX_CAPACITY,
        sim_publish_time: bool = False,
        max_channels: int = MAX_CHANNELS,
    ) -> None:
        self.session = session
        # publish_time = the simulated time t·dt_s of the payload (ns from the simulation's
        # start) instead of zenoh's timestamp: MCAP tools that order or plot by publish time
        # (Foxglove's "publish time" ordering, mcap cat) then show the simulated timeline
        self.sim_publish_time = sim_publish_time
        self.path = Path(path)
        self.key_expr = key_expr
        if not 1 <= inbox <= 1 << 24:
            raise ValueError(f"inbox: expected 1..{1 << 24} samples, got {inbox}")
        self.inbox_capacity = inbox
        self.writer = McapRecorder(
            path,
            metadata=metadata,
            attachments=attachments,
            chunk_size=chunk_size,
            flush_interval_s=flush_interval_s,
            max_channels=max_channels,
        )
        self.tracker = SeqTracker()
        self._twin_meta_given = "hqm.twin" in (metadata or {})
        self._announced_configs: dict[str, str] = {}
        self.error: str | None = None
        self.received = 0
        self.unwritten = 0  # samples received but not in the file (after a write error)
        self.sample_errors = 0  # samples that failed on their own (the recording goes on)
        self._write_failed = False
        self.receiving = False  # subscribed: between start() and stop()
        self._subscriber: Any = None
        self._drain: threading.Thread | None = None
        self._ticker: threading.Thread | None = None
        self._stopping = threading.Event()
        self._t0 = time.monotonic()
        self._wall_s: float | None = None
        self._summary: dict[str, Any] | None = None
        self._lock = threading.Lock()
        # twins resume from the bus through it (hqm twin --resume-bus)
        self.resume_cache = ResumeCache()
        self._queryable: Any = None
        self._ack: AckPublisher | None = None
        self._inbox: deque[Any] = deque()  # zenoh samples, taken off by the drain thread
        self._idle = False  # the drain thread waits for a sample (the callback wakes it)
        self._cv = threading.Condition()
        self._closing = False
        self.overflow = 0  # samples dropped because the inbox was full

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Recorder:
        self._t0 = time.monotonic()
        # the subscriber first: its declaration then travels ahead of the first ack on the same
        # link, so a producer that saw an ack knows its puts reach this subscriber
        self._subscriber = self.session.declare_subscriber(self.key_expr, self._on_sample)
        # credit for full-speed producers: what the drain took, what waits, what was dropped
        self._ack = AckPublisher(self.session, "recorder", backlog=self._inbox.__len__)
        self._drain = threading.Thread(target=self._drain_loop, name="hqm-recorder", daemon=True)
        self._ticker = threading.Thread(
            target=self._tick_loop, name="hqm-recorder-flush", daemon=True
        )
        self._drain.start()
        self._ticker.start()
        self._queryable = self.session.declare_queryable(
            self.resume_cache.key_expr(), self.resume_cache.answer
        )
        threading.Thread(
            target=self._ask_for_announcements, name="hqm-recorder-ask", daemon=True
        ).start()
        self.receiving = True
        return self

    def __enter__(self) -> Recorder:
        return self.start() if self._subscriber is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _on_sample(self, sample: Any) -> None:
        """On zenoh's receive thread: append or drop (counted), never wait. The sample
        itself is queued (no conversion here) and the drain is woken only when it sleeps."""
        inbox = self._inbox
        if len(inbox) >= self.inbox_capacity:
            with self._cv:
                self.overflow += 1
                if self._ack is not None:
                    self._ack.dropped = self.overflow
            if self.overflow == 1:
                log.error(
                    "recorder inbox full (%d samples): dropping and counting (overflow)",
                    self.inbox_capacity,
                )
            return
        inbox.append(sample)  # deque.append: atomic, one producer (zenoh's callback)
        if self._idle:
            with self._cv:
                self._cv.notify()

    def _source(self) -> Iterator[tuple[str, bytes, int | None]]:
        """The inbox, until stop() closed it and it is empty."""
        inbox = self._inbox
        while True:
            try:
                sample = inbox.popleft()
            except IndexError:
                with self._cv:
                    self._idle = True  # set before the re-check: an append after it notifies
                    while not inbox and not self._closing:
                        self._cv.wait(0.05)
                    self._idle = False
                    if not inbox:
                        return  # closing and drained
                continue
            try:
                ts = None if sample.timestamp is None else _sample_times(sample, -1)
                item = (str(sample.key_expr), sample.payload.to_bytes(), None if ts == -1 else ts)
            except Exception as e:  # an unreadable sample: counted (and taken), goes on
                self.sample_errors += 1
                self.unwritten += 1
                if self._ack is not None:
                    self._ack.processed += 1
                log.debug("unreadable sample: %s", e)
                continue
            yield item

    def _drain_loop(self) -> None:
        # Once the file cannot be written (disk full ...), samples are still drained and
        # counted as ``unwritten``, so the inbox does not fill and drop what others need.
        try:
            self._drain_from(self._source(), self.writer.write, self.tracker.observe)
        except Exception as e:  # pragma: no cover - the drain itself failed: say so
            self.error = self.error or f"recorder drain failed: {type(e).__name__}: {e}"
            log.exception("recorder drain failed")

    def _drain_from(self, source: Any, write: Any, observe: Any) -> None:
        ack = self._ack
        for key, payload, ts in source:
            if ack is not None:
                ack.processed += 1  # counted as taken: a sample that fails is counted too
            try:
                now = time.time_ns()
                with self._lock:
                    observe(key, payload)
                    self.received += 1
                self.resume_cache.observe(key, payload)
                if self._write_failed:
                    self.unwritten += 1
                    continue
                publish = sim_time_ns(payload) if self.sim_publish_time else None
                if publish is None:
                    publish = now if ts is None else ts
                write(key, payload, now, publish)
                if key.endswith("/announce"):
                    self._announced(key, payload)
            except RecorderError as e:
                self.unwritten += 1
                if not self._write_failed:
                    self.error = str(e)
                    self._write_failed = True
                    log.error("recorder cannot write any more, still draining: %s", e)
            except Exception as e:  # one odd sample: count it, say it once, go on
                self.unwritten += 1
                self.sample_errors += 1
                if self.sample_errors == 1:
                    log.error("recorder could not write a sample: %s: %s", type(e).__name__, e)

    def _announced(self, key: str, payload: bytes) -> None:
        """A twin's announcement (config, seed, version) becomes the recording's ``hqm.twin``
        metadata, unless the caller gave one (``hqm run``); a second twin with another
        config gets ``hqm.twin/<name>``. Written as soon as it is heard, so a recording cut
        by kill -9 keeps it too."""
        try:
            a = decode(payload, expected="announce")
        except MessageError as e:
            log.warning("%s: unreadable announcement: %s", key, e)
            return
        assert isinstance(a, Announce)
        values = {
            "config": a.config,
            "seed": str(a.seed),
            "hqm_version": a.hqm_version,
            "key_expr": a.key_expr,
            "announced_on": key,
        }
        with self._lock:
            if self._announced_configs.get(key) == a.config:
                return
            first = not self._announced_configs
            self._announced_configs[key] = a.config
        if first and self._twin_meta_given:
            return
        name = "hqm.twin" if first else f"hqm.twin/{a.section}"
        if self.writer.closed:
            return
        try:
            self.writer.add_metadata(name, values)
        except RecorderError as e:
            log.error("cannot store the twin's announcement: %s", e)
        else:
            log.info("%s: twin config stored as %s metadata", key, name)

    def _ask_for_announcements(self) -> None:
        """Zenoh keeps no retained samples: ask the twins that are up already."""
        import zenoh

        first = self.key_expr.split("/", 1)[0]
        selector = f"{first if '*' not in first else '*'}/*/announce"
        try:
            if not zenoh.KeyExpr(selector).intersects(zenoh.KeyExpr(self.key_expr)):
                return
            for reply in self.session.get(selector, timeout=5.0):
                if reply.ok is not None:
                    s = reply.ok
                    self._announced(str(s.key_expr), s.payload.to_bytes())
        except Exception as e:  # the session closed under us, a zenoh error: not fatal
            log.debug("announce query: %s", e)

    def _tick_loop(self) -> None:
        period = self.writer.flush_interval_s / 10
        while not self._stopping.wait(period):
            try:
                self.writer.tick()
            except RecorderError as e:
                if not self._write_failed:
                    self.error = str(e)
                    self._write_failed = True
                    log.error("recorder cannot write any more, still draining: %s", e)
                return

    # ------------------------------------------------------------------ queries
    def counts(self) -> dict[str, int]:
        """Samples received so far, per key."""
        with self._lock:
            return {k: s.messages for k, s in self.tracker.keys.items()}

    def wait_for(
        self,
        counts: Mapping[str, int] | None = None,
        *,
        total: int | None = None,
        timeout: float = 10.0,
    ) -> bool:
        """Block until each key in ``counts`` has that many samples (and ``total`` overall).

        Returns False when ``timeout`` seconds pass first (or the recorder stops).
        """
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                keys = self.tracker.keys
                ok = all(
                    (keys[k].messages if k in keys else 0) >= n for k, n in (counts or {}).items()
                ) and (total is None or self.received >= total)
            if ok:
                return True
            left = deadline - time.monotonic()
            if left <= 0 or self._drain is None or not self._drain.is_alive():
                return False
            self._stopping.wait(min(0.005, left))

    # ------------------------------------------------------------------ stopping
    def stop(self) -> dict[str, Any]:
        """Stop receiving, drain what arrived, close the file; the summary (also kept)."""
        if self._summary is not None:
            return self._summary
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception as e:  # an already-closed session
                log.debug("undeclare queryable: %s", e)
            self._queryable = None
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception as e:  # an already-closed session: nothing more will come
                log.debug("undeclare: %s", e)
        with self._cv:  # the drain loop ends once the inbox is empty
            self._closing = True
            self._cv.notify_all()
        self.receiving = False
        if self._drain is not None:
            self._drain.join()
        if self._ack is not None:
            try:
                self._ack.close()
            except Exception as e:  # the session went away: producers see it go stale
                log.debug("ack close: %s", e)
            self._ack = None
        self._stopping.set()
        if self._ticker is not None:
            self._ticker.join()
        self._wall_s = time.monotonic() - self._t0
        summary = self._make_summary()
        try:
            self.writer.add_metadata(
                "hqm.recorder",
                {
                    "key_expr": self.key_expr,
                    "messages": summary["messages"],
                    "gaps": summary["gaps"],
                    "missing": summary["missing"],
                    "duplicates": summary["duplicates"],
                    "reorders": summary["reorders"],
                    "restarts": summary["restarts"],
                    **({"overflow": self.overflow} if self.overflow else {}),
                    "wall_s": f"{self._wall_s:.3f}",
                },
            )
        except RecorderError as e:
            self.error = self.error or str(e)
        try:
            self.writer.close()
        except RecorderError as e:
            self.error = self.error or str(e)
        summary["chunks"] = self.writer.chunks
        summary["messages_in_file"] = self.writer.messages_on_disk
        summary["file_bytes"] = self.path.stat().st_size if self.path.exists() else 0
        refused = self.writer.refused
        if refused and not self.error:
            self.error = (
                f"channel limit of {self.writer.max_channels} keys reached: {refused} samples "
                f"on {self.writer.refused_keys} more keys not recorded"
            )
        summary["error"] = self.error
        summary["refused"] = refused
        summary["refused_keys"] = self.writer.refused_keys
        summary["unwritten"] = self.unwritten + refused
        summary["sample_errors"] = self.sample_errors
        summary["overflow"] = self.overflow
        summary["inbox"] = self.inbox_capacity
        if self.overflow and not self.error:
            self.error = (
                f"inbox full ({self.inbox_capacity} samples): {self.overflow} samples dropped, "
                "not recorded (overflow)"
            )
            summary["error"] = self.error
        if self.sample_errors and not self.error:  # lost too: the verb exits 1
            self.error = f"{self.sample_errors} samples could not be written (not recorded)"
            summary["error"] = self.error
        self._summary = summary
        return summary

    def _make_summary(self) -> dict[str, Any]:
        with self._lock:
            keys = {k: s.summary() for k, s in sorted(self.tracker.keys.items())}
        totals = {
            name: sum(k[name] for k in keys.values())
            for name in ("messages", "bytes", "gaps", "missing", "duplicates", "reorders")
        }
        totals["restarts"] = sum(k["restarts"] for k in keys.values())
        totals["no_seq"] = sum(k["no_seq"] for k in keys.values())
        return {
            "path": str(self.path),
            "key_expr": self.key_expr,
            **totals,
            "keys": keys,
            "chunks": self.writer.chunks,
            "wall_s": self._wall_s if self._wall_s is not None else time.monotonic() - self._t0,
        }
