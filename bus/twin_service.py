"""The live twin service (``hqm twin``): zenoh obs in, pred/params/policy(/control) out.

One process serves any number of sections (each with its own trainer state inside one
:class:`~hqm_twin.twin.core.TwinCore`); several processes split the sections by key expression
(``--key 'hqm/corridor-a-*/obs'``). The loop is :func:`~hqm_twin.twin.core.drive`, the same one
replay uses; only the source (a zenoh subscriber) and the sink (zenoh publishers) are live here.

A periodic ``status`` message (``hqm/<name>/status``, default name ``_twin``) reports samples
received and accepted, rejections per reason and stream events. ``hqm/<name>/announce`` carries
the twin's config, seed and hqm version: published at start and every ``ANNOUNCE_EVERY`` status
intervals, and answered to any query on that key (zenoh has no retained messages: a recorder
started later asks). ``hqm record`` stores it as the recording's ``hqm.twin`` metadata, so a
recording made in separate terminals replays with ``--verify`` and nothing but the file.
Status and announce are the one place a wall clock enters (when to send them), and they are
never part of replay's comparison.

Never stalling zenoh: zenoh's receive thread hands the obs to a channel (``TAKE_CHANNEL``)
that the service's reader thread drains a burst at a time into a bounded inbox (``queue_size``
samples), one lock and one hand-off of the GIL per burst (a Python callback costs one per
sample); the processing thread drains the inbox. The reader does nothing else, so the channel
stays near empty (zenoh's own callback path sits behind a channel of 256 the same way; only a
reader starved of the GIL for the time 4,096 samples take to arrive would make zenoh wait).
When the inbox is full the sample is dropped and counted (``overflow`` in status'
``rejected`` and in the summary; the verb then exits 1: its job is to answer every obs):
zenoh's receive thread never waits on the twin's processing, so zenoh never closes the link
("Unable to push non droppable network message ... Closing transport") behind our back.
Which obs it dropped goes into the stream: the next status lists them as ranges per section
(``status.drops``, schema 6, bus/drops.py), and replay skips exactly those, so a recording
made while the inbox overflowed still verifies byte for byte.
Credit: the service acknowledges every sample it has handled on ``hqm-flow/<id>``
(:class:`~hqm_twin.bus.flow.AckPublisher`), so producers at full speed keep a bounded window
against it and the inbox does not overflow (bus/flow.py has the protocol). Outputs go out as
plain session puts: no zenoh publisher is kept per section. The batched loop puts them
``FLUSH_OUTPUTS`` at a time and at each batch's end, in order, and zenoh's transmission threads
run under SCHED_BATCH (:func:`~hqm_twin.bus.session.batch_tx_threads`), so that the puts of a
run leave in one batch: on a twin pinned to one core each put used to wake zenoh's tx thread,
which preempted the loop to write that one message (benchmarks/bench_bus.py measures it).
Overload that degrades (``load`` in status, schema 5): each batch taken from the inbox gets a
shed level from the lag of its oldest sample (how long it waited in the inbox, wall clock):

=====  ===============  =================================================================
level  lag of the batch  what the trainer sheds on each obs of the batch (twin/trainer.py)
=====  ===============  =================================================================
0      < 0.2 s          nothing: the full search (up to max_iter moves of K candidates)
1      0.2 s .. 0.5 s   one move at most (K + 1 cost evaluations instead of up to 20 K + 1)
2      0.5 s .. 1 s     θ held on the sections that moved least (θ unchanged at their last
                        step; each still searches, at level 1, every 4th step), level 1 on
                        the others
3      1 s .. 1.5 s     θ held on every section (only θ*(t−1) evaluated, for the nowcast)
4      >= 1.5 s         θ held, the forecast is persistence (y(t) at every horizon with the
                        last interval's widths; the forecast's EWA, inflow, conformal and
                        ACI state not updated by that step, its forecast never scored), the
                        guarded decision's θ-moving test from its window's two ends only
=====  ===============  =================================================================

At every level every obs is answered: nowcast, forecast and policy are computed and pred,
params and policy published. The level applied to an obs is its params' ``shed`` (absent at 0,
so a twin that never sheds publishes exactly what it did before), and replay feeds it back
(``replay/verb.py``): the wall clock picks the level, the stream records it, replay verifies
byte for byte. ``status.load`` reports the lag (now and the largest), the backlog, the level now
and the obs trained per level; so does the summary at exit. Nothing is dropped by shedding.
Only the batched loop sheds (``--resume`` catch-up and ``--shard`` run at level 0). ``hqm twin``
sheds at these bounds by default (``--shed-lag A,B,C,D``, ``off``); a :class:`TwinService` built in
code (``hqm run``'s own twin) only when given ``shed_lag_s``, so that its outputs never depend
on the machine's load.
If the processing loop itself dies (it should not: :meth:`TwinCore.handle` turns any exception
into a counted ``internal`` rejection), one last status carries ``events.loop_failed = 1``, the
ticker stops (no frozen counters) and ``hqm twin`` exits 1.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

from hqm_twin.bus import session as bus
from hqm_twin.bus.drops import DropLog
from hqm_twin.bus.flow import AckPublisher
from hqm_twin.bus.shards import TRACKED, ShardRouter, member_key, shard_prefix
from hqm_twin.twin.config_file import load_trainer_config
from hqm_twin.twin.core import (
    SNAPSHOT_PHASES,
    TwinConfig,
    TwinCore,
    drive,
    drive_batches,
    warm_kernels,
)
from hqm_twin.twin.errors import HqmError, UsageError
from hqm_twin.twin.messages import (
    DROPS_VERSION,
    SECTION_RE,
    SHED_VERSION,
    Announce,
    MessageError,
    Obs,
    decode,
    key_of,
    parse_key,
)
from hqm_twin.twin.trainer import SHED_LEVELS

log = logging.getLogger("hqm.twin")
ANNOUNCE_EVERY = 10  # status intervals between two announcements (also at start and on query)
BATCH = 256  # samples drained from the inbox and handled per lock (and per acknowledgement)
# The batched loop puts its outputs this many at a time (and at the end of each batch): a put
# right after a step costs the worker ~18 µs of CPU (zenoh's transmission thread is woken for
# each), one of a run of puts ~3 µs (benchmarks/bench_bus.py). Each run still wakes zenoh's tx
# thread once (~50 µs of CPU on this VM: at 24 outputs, 62 wake-ups a second for 500 obs/s;
# schedstat of the live twin), so 96 outputs, 32 obs: at most ~3 ms (level 4) to ~7 ms (level
# 0, ~210 µs an obs) before a batch's first outputs leave; the same bytes in the same order.
FLUSH_OUTPUTS = 96
# The obs subscriber's channel (zenoh's receive thread -> our reader, bus: _take) and the most
# samples the reader takes from it per lock. The reader only moves samples into the inbox (or
# drops and counts them), so the channel stays near empty; zenoh's own callback path holds a
# channel of 256 the same way.
TAKE_CHANNEL = 4096
TAKE_MAX = 1024
# the shed level of a batch: the first level whose lag bound the batch's oldest sample is below
SHED_LAG_S = (0.2, 0.5, 1.0, 1.5)  # level 0 below 0.2 s, 1 below 0.5, 2 below 1, 3 below 1.5, 4
# ``hqm twin`` sheds at SHED_LAG_S by default; a TwinService built in code (``hqm run``'s twin,
# the tests) does not unless asked: its outputs then never depend on the machine's load
SHED_OFF = (math.inf,) * 4
# The status ticker gives the C heap's free pages back this often (bus.release_free_heap): a
# twin's freed snapshots leave ~25 kB per section of them resident after 10 min (glibc keeps
# them); a trim costs ~1 ms per 200 MB of heap, the outputs are the same bytes.
TRIM_EVERY_S = 10.0


def check_shed_lag(bounds: tuple[float, ...]) -> tuple[float, ...]:
    """Four lag bounds [s] (levels 1-4), positive and not decreasing (inf: that level never
    starts)."""
    b = tuple(float(x) for x in bounds)
    if len(b) != 4 or not all(x > 0 for x in b) or list(b) != sorted(b):
        raise ValueError(f"shed lag bounds: expected four rising numbers > 0, got {bounds!r}")
    return b  # type: ignore[return-value]


def parse_shed_lag(text: str) -> tuple[float, ...]:
    """``--shed-lag A,B,C,D`` (``off``: never shed)."""
    if text.strip() == "off":
        return SHED_OFF
    try:
        return check_shed_lag(tuple(float(x) for x in text.split(",")))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def shed_level(lag_s: float, bounds: tuple[float, ...] = SHED_LAG_S) -> int:
    """The shed level for a batch whose oldest sample waited ``lag_s`` in the inbox."""
    for level, bound in enumerate(bounds):
        if lag_s < bound:
            return level
    return len(bounds)


def hqm_version() -> str:
    try:
        return importlib.metadata.version("hqm-twin")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a bare checkout
        return "unknown"


def _block() -> Any:
    import zenoh

    return zenoh.CongestionControl.BLOCK


def _key_expr_type() -> Any:
    import zenoh

    return zenoh.KeyExpr


# output keys kept as zenoh KeyExpr objects (a put through one skips parsing and checking the
# key's string each time: ~0.3 µs of ~3 in a run of puts, putbench); at most this many per
# section served (pred, params, policy, control, state: 5), then the cache starts afresh
KEYEXPRS_PER_SECTION = 8


class _Locked:
    """The core as drive() sees it: handle() under the service's lock (status reads it)."""

    def __init__(self, svc: TwinService) -> None:
        self.svc = svc

    def handle(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        with self.svc._lock:
            return self.svc.core.handle(key, payload, self.svc.level)


class TwinService:
    """A TwinCore on a zenoh session, draining its own subscriber on a thread."""

    def __init__(
        self,
        session: Any,
        config: TwinConfig,
        *,
        key_expr: str = "hqm/*/obs",
        name: str = "_twin",
        status_interval_s: float = 1.0,
        queue_size: int = 1 << 14,  # inbox bound: beyond it samples are dropped and counted
        shard: bool = False,  # share the sections with the other --shard twins (bus/shards.py)
        shed_lag_s: tuple[float, ...] = SHED_OFF,  # the levels' lag bounds
    ) -> None:
        self.session = session
        self.core = TwinCore(config)
        self._locked = _Locked(self)
        self.key_expr = key_expr
        self.name = name
        self.status_interval_s = status_interval_s
        self.queue_size = queue_size
        self._pubs: dict[str, Any] = {}
        self._held: list[tuple[str, bytes]] = []  # the batched loop's outputs not yet put
        self._sub: Any = None
        self._reader: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self._status_seq = 0
        self._status_pub: Any = None
        self._announce_pub: Any = None
        self._announce_key = ""
        self._announce_seq = 0
        self._queryable: Any = None
        self._lock = threading.Lock()  # the loop's handle() and the status ticker
        self._stop_ticker = threading.Event()
        self._ticker: threading.Thread | None = None
        self.published = 0
        self.error: BaseException | None = None
        # resume (--resume): samples buffered while catching up, and what catch-up handled
        self._catch_up: Callable[[TwinService], dict[str, tuple[str, int]]] | None = None
        self._pending: deque[tuple[str, bytes]] = deque()
        self.skipped = 0  # live obs dropped because catch-up had handled them already
        # the latest snapshot of each section served, answered on <prefix>/*/state queries:
        # the published bytes themselves (the put's own object, no copy), one per section,
        # dropped when the section retires. At schema 7 (base64 arrays) that is 296 kB for a
        # section 2 h in (score rings full), 477 kB at 4; zstd would take it to 0.61 but costs
        # more than building and encoding the snapshot (level 1: ~1.2x), and a negative level
        # saves 17 % (benchmarks/bench_snapshot.py, versions.rss)
        self._latest_state: dict[str, bytes] = {}
        self._state_queryable: Any = None
        self._block = _block()
        # output key -> its zenoh KeyExpr (client-side objects: nothing declared in zenoh, so
        # nothing per section lives there), bounded (KEYEXPRS_PER_SECTION)
        self._key_exprs: dict[str, Any] = {}
        self._key_expr_type = _key_expr_type()
        self._ack: AckPublisher | None = None
        self.dropped = 0  # samples refused because the inbox was full (overflow)
        self._drops = DropLog()  # which obs, as ranges, until a status reports them (drops)
        self._inbox: deque[tuple[str, bytes]] = deque()
        self._arrived: deque[float] = deque()  # monotonic arrival time of each inbox item
        # overload (status.load): the shed level of the batch in hand, the lag of its oldest
        # sample, the largest lag and backlog seen, batches per level
        self.shed_lag_s = check_shed_lag(shed_lag_s)
        self.level = 0
        self.lag_s = 0.0
        self.lag_max_s = 0.0
        self.backlog_max = 0
        self.batches: list[int] = [0] * len(SHED_LEVELS)
        self._cv = threading.Condition()
        self._closing = False
        self._status_once = threading.Lock()
        self._failure_said = False  # the one loop_failed status went out
        # --shard (bus/shards.py): the router, the live members, the liveliness entities
        self.shard = shard
        self.router: ShardRouter | None = None
        self._members: set[str] = set()
        self._shard_entities: list[Any] = []
        self._token: Any = None

    def _publisher(self, key: str) -> Any:
        import zenoh

        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._pubs[key] = pub
        return pub

    def _sink(self, key: str, payload: bytes) -> None:
        if key.endswith("/state"):  # before the put: whoever saw it can query it
            self._latest_state[key] = payload
        # A plain session put: no declared publisher per section, so nothing per section
        # lives in zenoh (sections come and go; zenoh 1.10 mis-routes samples once a session
        # has declared and undeclared ~65k publishers). It costs ~1 µs more than a declared
        # publisher's put. (The batched loop's _flush puts through cached KeyExprs; this
        # sink, of --shard and --resume, keeps the string: with a KeyExpr here
        # tests/test_shards.py's join did not hand the new twin its sections in time, 3 of 3
        # runs, a cause not found.)
        self.session.put(key, payload, congestion_control=self._block)
        self.published += 1
        if self.core.retired:
            # no per-section zenoh resources to release; a retired section's latest snapshot
            # goes (it is no longer served, and the held snapshots stay bounded)
            for name in self.core.retired:
                self._latest_state.pop(key_of(name, "state", self.core.cfg.prefix), None)
            self.core.retired.clear()

    def _key_expr(self, key: str) -> Any:
        """The zenoh KeyExpr of an output key, made once (bounded: KEYEXPRS_PER_SECTION)."""
        ke = self._key_exprs.get(key)
        if ke is None:
            if len(self._key_exprs) >= KEYEXPRS_PER_SECTION * self.core.cfg.max_sections:
                self._key_exprs.clear()
            ke = self._key_exprs[key] = self._key_expr_type(key)
        return ke

    def _held_sink(self, key: str, payload: bytes) -> None:
        """The batched loop's sink: outputs are held and put ``FLUSH_OUTPUTS`` at a time (and
        at the end of each inbox batch, before its acknowledgement), in the order they came."""
        out = self._held
        out.append((key, payload))
        if len(out) >= FLUSH_OUTPUTS:
            self._flush()

    def _flush(self) -> None:
        """Put the held outputs, in order (see ``FLUSH_OUTPUTS``)."""
        out = self._held
        if not out:
            return
        put, block, latest = self.session.put, self._block, self._latest_state
        kes, key_expr = self._key_exprs, self._key_expr
        for key, payload in out:
            if key.endswith("/state"):  # before the put: whoever saw it can query it
                latest[key] = payload
            ke = kes.get(key)
            put(key_expr(key) if ke is None else ke, payload, congestion_control=block)
        self.published += len(out)
        out.clear()
        if self.core.retired:
            for name in self.core.retired:
                latest.pop(key_of(name, "state", self.core.cfg.prefix), None)
            self.core.retired.clear()

    def _answer_state(self, query: Any) -> None:
        """A ``get`` on ``hqm/<section>/state`` (wildcards allowed): the latest snapshot of
        every matching section this twin serves."""
        import zenoh

        want = zenoh.KeyExpr(str(query.key_expr))
        for key, payload in list(self._latest_state.items()):
            if want.intersects(zenoh.KeyExpr(key)):
                query.reply(key, payload)

    def _on_sample(self, sample: Any) -> None:
        """On zenoh's receive thread: append or drop, never wait."""
        item = (str(sample.key_expr), sample.payload.to_bytes())
        with self._cv:
            if len(self._inbox) >= self.queue_size:
                self._drop(item)
            else:
                self._inbox.append(item)
                self._arrived.append(time.monotonic())
                self._cv.notify()
        self._ack.poke()  # its backlog (or dropped) moved

    def _drop(self, item: tuple[str, bytes]) -> None:
        """A sample the full inbox has no room for (the lock held): counted, listed in the
        next status (status.drops: replay skips the same obs), the first one logged."""
        self.dropped += 1
        self._drops.add(*item)
        if self.dropped == 1:
            log.warning(
                "inbox full (%d samples): dropping and counting (overflow)", self.queue_size
            )

    def _take(self, handler: Any) -> None:
        """The obs subscriber's reader (its own thread): zenoh's channel drained a burst at a
        time into the inbox, one lock and one wake-up of the loop per burst; what the inbox
        has no room for is dropped and counted (:meth:`_drop`). Until the channel
        closes (the subscriber undeclared)."""
        import zenoh

        recv, try_recv = handler.recv, handler.try_recv
        box, arrived, cv = self._inbox, self._arrived, self._cv
        ack = self._ack
        while True:
            try:
                first = recv()
            except zenoh.ZError:
                return  # undeclared: the channel is closed
            items = [(str(first.key_expr), first.payload.to_bytes())]
            while len(items) < TAKE_MAX:
                s = try_recv()
                if s is None:
                    break
                items.append((str(s.key_expr), s.payload.to_bytes()))
            now = time.monotonic()
            with cv:
                room = self.queue_size - len(box)
                if room >= len(items):
                    box.extend(items)
                    arrived.extend([now] * len(items))
                else:
                    room = max(room, 0)
                    box.extend(items[:room])
                    arrived.extend([now] * room)
                    for item in items[room:]:
                        self._drop(item)
                cv.notify()
            ack.poke()  # its backlog (or dropped) moved

    def _batches(self) -> Iterator[list[tuple[str, bytes]]]:
        """What the inbox holds, up to ``BATCH`` samples at a time, taken under one lock."""
        while True:
            with self._cv:
                while not self._inbox and not self._closing:
                    self._cv.wait(0.5)
                if not self._inbox:
                    return  # closing and drained
                box, arr = self._inbox, self._arrived
                k = min(BATCH, len(box))
                batch = [box.popleft() for _ in range(k)]
                lag = time.monotonic() - arr[0]
                for _ in range(k):
                    arr.popleft()
                backlog = len(box)
            self._ack.poke()  # its backlog moved
            # the level for this batch (drive_batches handles it before asking for the next)
            self.level = shed_level(lag, self.shed_lag_s)
            self.batches[self.level] += 1
            self.lag_s = lag
            self.lag_max_s = max(self.lag_max_s, lag)
            self.backlog_max = max(self.backlog_max, backlog + k)
            yield batch

    def _source(self) -> Iterator[tuple[str, bytes]]:
        while True:
            with self._cv:
                while not self._inbox and not self._closing:
                    self._cv.wait(0.5)
                if not self._inbox:
                    return  # closing and drained
                item = self._inbox.popleft()
                self._arrived.popleft()
            yield item

    def status_message(self) -> Any:
        with self._lock:
            st = self.core.status(self.name, self._status_seq)
            self._status_seq += 1
            if self.router is not None:  # a sharded twin's status is schema 4 (5: load)
                st = replace(st, shard=self.router.status(backlog=len(self._inbox)))
            st = replace(st, v=SHED_VERSION, load=self.load())
            with self._cv:  # the drops since the last status (schema 6; absent: none)
                drops = self._drops.take()
                dropped = self.dropped  # = drops' obs + unlisted + what is still pending
            if drops:
                st = replace(st, v=DROPS_VERSION, drops=drops)
        if dropped:
            st.rejected["overflow"] = dropped
        if self.error is not None:
            st.events["loop_failed"] = 1
        return st

    def load(self) -> dict[str, Any]:
        """What ``status.load`` says: lag [s] of the oldest sample waiting now and the
        largest lag of a batch so far, the backlog now and its largest, the shed level of the
        batch in hand, obs trained per level applied and batches per level picked."""
        with self._cv:
            backlog = len(self._inbox)
            lag = time.monotonic() - self._arrived[0] if self._arrived else 0.0
        shed = self.core.shed_counts
        return {
            "lag_s": round(lag, 4),
            "lag_max_s": round(max(self.lag_max_s, lag), 4),
            "backlog": backlog,
            "backlog_max": max(self.backlog_max, backlog),
            "level": self.level,
            "shed": {str(k): shed.get(k, 0) for k in SHED_LEVELS},
            "batches": {str(k): n for k, n in enumerate(self.batches)},
        }

    def publish_status(self) -> None:
        with self._status_once:
            if self._failure_said:
                return  # the loop died and status said so once: no frozen counters after it
            st = self.status_message()
            self._failure_said = "loop_failed" in st.events
            self._status_pub.put(st.encode())
            while self._drops.pending and not self._failure_said:
                # more dropped ranges than one status carries: the next status at once
                self._status_pub.put(self.status_message().encode())

    def announcement(self) -> Announce:
        """The twin's config, seed and version, as ``hqm/<name>/announce`` carries them."""
        cfg = self.core.cfg
        return Announce(
            run_id=self.name,
            section=self.name,
            seq=self._announce_seq,
            t=self.core.last_t,
            dt_s=1.0,
            role="twin",
            hqm_version=hqm_version(),
            key_expr=self.key_expr,
            seed=cfg.seed,
            config=json.dumps(cfg.to_dict(), sort_keys=True),
        )

    def publish_announcement(self) -> None:
        with self._lock:
            payload = self.announcement().encode()
            self._announce_seq += 1
        self._announce_pub.put(payload)

    def _on_query(self, query: Any) -> None:
        # retained-style: a recorder or viewer that starts after the twin asks for it
        with self._lock:
            payload = self.announcement().encode()
        query.reply(self._announce_key, payload)

    def _tick_loop(self) -> None:
        ticks = 0
        next_trim = time.monotonic() + TRIM_EVERY_S
        while not self._stop_ticker.wait(self.status_interval_s):
            self.publish_status()
            bus.batch_tx_threads()  # a link zenoh opened since: its threads too
            if time.monotonic() >= next_trim:  # the freed snapshots' pages (bus.session)
                bus.release_free_heap()
                next_trim = time.monotonic() + TRIM_EVERY_S
            if self.error is not None:
                return  # said so once (here or in _run); never go on with frozen counters
            ticks += 1
            if ticks % ANNOUNCE_EVERY == 0:
                self.publish_announcement()

    # ------------------------------------------------------------------ resume
    @property
    def lock(self) -> threading.Lock:
        return self._lock

    def sink(self, key: str, payload: bytes) -> None:
        self._sink(key, payload)

    def pull_pending(self) -> int:
        """Move what the inbox holds into the pending buffer (catch-up peeks at it, and the
        bounded inbox is emptied while catch-up runs, so live samples are not dropped)."""
        with self._cv:
            n = len(self._inbox)
            self._pending.extend(self._inbox)
            self._inbox.clear()
            self._arrived.clear()
        self._ack.poke()
        return n

    def first_pending_seq(self) -> dict[str, tuple[str, int]]:
        """section -> (run_id, seq) of its first buffered obs."""
        out: dict[str, tuple[str, int]] = {}
        for _key, payload in self._pending:
            o = _obs_or_none(payload)
            if o is not None and o.section not in out:
                out[o.section] = (o.run_id, o.seq)
        return out

    def _resumed_source(self, done: dict[str, tuple[str, int]]) -> Iterator[tuple[str, bytes]]:
        """Pending samples, then live ones; obs catch-up already handled are dropped."""
        skip = dict(done)

        def fresh(key: str, payload: bytes) -> bool:
            if not skip:
                return True
            parsed = parse_key(key)
            if parsed is None or parsed[0] not in skip:
                return True
            o = _obs_or_none(payload)
            if o is None:
                return True
            run_id, seq = skip[o.section]
            if o.run_id == run_id and o.seq <= seq:
                self.skipped += 1
                self._acked()  # handled by catch-up: processed, as flow control counts it
                return False
            del skip[o.section]
            return True

        while self._pending:
            k, p = self._pending.popleft()
            if fresh(k, p):
                yield k, p
        for k, p in self._source():
            if fresh(k, p):
                yield k, p

    def start(
        self, catch_up: Callable[[TwinService], dict[str, tuple[str, int]]] | None = None
    ) -> TwinService:
        """Subscribe and run the loop. With ``catch_up`` (resume), the loop first calls it
        (it restores sections and re-handles recorded obs while live ones are buffered)."""
        self._catch_up = catch_up
        prefix = self.core.cfg.prefix
        # the kernels loaded before the subscriber: not as a lag spike on the first obs
        warm_kernels(self.core.cfg)
        self._state_queryable = self.session.declare_queryable(
            key_of("*", "state", prefix), self._answer_state
        )
        self._status_pub = self._publisher(key_of(self.name, "status", prefix))
        self._announce_key = key_of(self.name, "announce", prefix)
        self._announce_pub = self._publisher(self._announce_key)
        self._queryable = self.session.declare_queryable(self._announce_key, self._on_query)
        # the subscriber before the first ack (see recorder.service): a producer that saw an
        # ack knows its puts reach this subscriber; the callback only fills the inbox
        import zenoh

        # zenoh's receive thread hands the obs to a channel that our reader (_take) drains a
        # burst at a time: one GIL hand-off per burst, not one per sample as a callback costs
        self._sub = self.session.declare_subscriber(
            self.key_expr, zenoh.handlers.FifoChannel(TAKE_CHANNEL)
        )
        # credit for producers at full speed: what the loop handled, what waits in the inbox
        # (the reader pokes it; what arrives before the reader starts waits in the channel)
        self._ack = AckPublisher(self.session, "twin", backlog=self._inbox.__len__, poked=True)
        self._reader = threading.Thread(
            target=self._take, args=(self._sub.handler,), name="hqm-twin-in", daemon=True
        )
        self._reader.start()
        if self.shard:
            if catch_up is not None:
                raise UsageError("--shard takes over from the other twins: no --resume with it")
            self._start_shard()
        self.publish_announcement()  # config, seed and version, for the recorders
        self.publish_status()  # a status with nothing received says "I am up"
        bus.batch_tx_threads()  # zenoh's tx threads batch our puts (again at each status)
        run = self._run_sharded if self.shard else self._run
        self._thread = threading.Thread(target=run, name="hqm-twin", daemon=True)
        self._thread.start()
        self._ticker = threading.Thread(target=self._tick_loop, name="hqm-twin-status", daemon=True)
        self._ticker.start()
        return self

    def _run(self) -> None:
        try:
            if self._catch_up is not None:
                done = self._catch_up(self)
                drive(self._locked, self._resumed_source(done), self._sink, self._acked)
                return
            drive_batches(self._locked, self._batches(), self._held_sink, self._acked_batch)
        except BaseException as e:  # reported by status, stop() and the exit status
            self.error = e
            log.exception("twin loop failed")
            self.publish_status()

    def _acked_batch(self, n: int) -> None:
        """After a batch: its held outputs go out, then it is acknowledged."""
        self._flush()
        self._acked(n)

    def _acked(self, n: int = 1) -> None:
        ack = self._ack
        ack.processed += n
        ack.dropped = self.dropped
        ack.poke()

    @property
    def failed(self) -> bool:
        return self.error is not None

    def stop(self) -> dict[str, Any]:
        for e in self._shard_entities:  # nothing more in: the inbox drains, then we leave
            e.undeclare()
        self._shard_entities.clear()
        if self._state_queryable is not None:
            self._state_queryable.undeclare()
            self._state_queryable = None
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._reader is not None:
            self._reader.join(timeout=30)
            self._reader = None
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._leave_shard()
        self._stop_ticker.set()
        if self._ticker is not None:
            self._ticker.join(timeout=30)
        if self.error is None:
            self.publish_status()
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        if self._ack is not None:
            self._ack.dropped = self.dropped
            self._ack.close()
            self._ack = None
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        c = self.core
        return {
            "sections": len(c.sections),
            "received": c.received,
            "accepted": c.accepted,
            "published": self.published,
            "rejected": dict(c.rejected),
            "events": dict(c.events),
            "dropped": self.dropped,
            "failed": None if self.error is None else f"{type(self.error).__name__}: {self.error}",
            "shard": None if self.router is None else self.router.status(backlog=len(self._inbox)),
            "load": self.load(),
        }

    # ------------------------------------------------------------------ shards (--shard)
    MEMBERS_ITEM = "\x00members"  # inbox item: the live members changed (payload: JSON)
    JOIN_WAIT_S = 1.0  # before the token: let the publishers route the obs to us first

    def _start_shard(self) -> None:
        """Subscribe to every twin's outputs and the shard traffic, learn the live members,
        then declare this twin's liveliness token (the others then hand sections over)."""
        prefix = self.core.cfg.prefix
        self.router = ShardRouter(self.core, self.name, self._sink, self._shard_put)
        subs = [key_of("*", k, prefix) for k in TRACKED] + [f"{shard_prefix(prefix)}/**"]
        for ke in subs:
            self._shard_entities.append(self.session.declare_subscriber(ke, self._on_sample))
        live = self.session.liveliness()
        everyone = member_key(prefix, "*")
        self._shard_entities.append(live.declare_subscriber(everyone, self._on_member))
        for r in live.get(everyone, timeout=5.0):
            if r.ok is not None:
                self._members.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        self.router.set_members(self._members)
        deadline = time.monotonic() + self.JOIN_WAIT_S
        while time.monotonic() < deadline and not self._inbox:
            time.sleep(0.02)
        self._token = live.declare_token(member_key(prefix, self.name))
        log.info("shard member %s; live members %s", self.name, sorted(self._members))

    def _leave_shard(self) -> None:
        """A twin that stops (not one that dies) hands every section it serves to the owner
        it gets without this twin, then drops its token: they resume from the handoff."""
        if self._token is None:
            return
        if self.router is not None and self.error is None:
            with self._lock:
                self.router.leave()
        self._token.undeclare()
        self._token = None

    def _shard_put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload, congestion_control=self._block)

    def _on_member(self, sample: Any) -> None:
        """On zenoh's thread: a token came or went; the loop sees it in stream order."""
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._members.discard(name)
            else:
                self._members.add(name)
            # never dropped (it is not a sample of the stream): membership must not be lost
            self._inbox.append((self.MEMBERS_ITEM, json.dumps(sorted(self._members)).encode()))
            self._arrived.append(time.monotonic())
            self._cv.notify()
        self._ack.poke()

    def _shard_source(self) -> Iterator[tuple[str, bytes]]:
        """The inbox, with an empty item when idle (the router's handoff timeouts)."""
        while True:
            with self._cv:
                if not self._inbox and not self._closing:
                    self._cv.wait(0.5)
                if not self._inbox:
                    if self._closing:
                        return
                    item = ("", b"")
                else:
                    item = self._inbox.popleft()
                    self._arrived.popleft()
            yield item

    def _run_sharded(self) -> None:
        router = self.router
        assert router is not None
        try:
            for key, payload in self._shard_source():
                with self._lock:
                    if key == self.MEMBERS_ITEM:
                        router.set_members(json.loads(payload))
                        continue
                    if not key:
                        router.tick()
                        continue
                    is_obs = router.handle(key, payload)
                if is_obs:
                    self._acked()
        except BaseException as e:  # reported by status, stop() and the exit status
            self.error = e
            log.exception("twin loop failed")
            self.publish_status()


def _obs_or_none(payload: bytes) -> Obs | None:
    try:
        o = decode(payload, expected="obs")
    except MessageError:
        return None
    return o if isinstance(o, Obs) else None


def add_trainer_args(parser: argparse.ArgumentParser, seed_flag: str) -> None:
    """--config TRAINER.toml, --set KEY=VALUE (repeatable) and the twin's seed flag."""
    parser.add_argument(
        "--config",
        default=None,
        metavar="NAME|FILE",
        help="trainer config: a shipped one by name (default, paper) or a TOML file",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one trainer knob (repeatable)",
    )
    parser.add_argument(
        seed_flag, type=twin_seed, default=1, help="seed of the trainer's draws (0 .. 2**63-1)"
    )


def twin_seed(text: str) -> int:
    """A twin seed flag: an integer in [0, 2**63) (what TwinConfig accepts)."""
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= x < 2**63:
        raise argparse.ArgumentTypeError(f"{x} is outside [0, 2**63)")
    return x


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--key", default="hqm/*/obs", metavar="KEYEXPR", help="obs key expression to serve"
    )
    parser.add_argument("--key-expr", dest="key", help=argparse.SUPPRESS)
    add_trainer_args(parser, seed_flag="--seed")
    parser.add_argument(
        "--close-loop",
        action="store_true",
        help="also publish control (the headway the publisher must apply)",
    )
    parser.add_argument(
        "--snapshot-s",
        type=float,
        default=60.0,
        metavar="S",
        help="a state snapshot per section every S simulated seconds (0: none)",
    )
    parser.add_argument(
        "--snapshot-phase",
        choices=SNAPSHOT_PHASES,
        default=TwinConfig.snapshot_phase,
        help="section (default): each section at its own phase of the period, spread over it; "
        "boundary: every section on the period's boundary at once (the older twins')",
    )
    parser.add_argument(
        "--max-sections",
        type=int,
        default=TwinConfig.max_sections,
        metavar="N",
        help="sections served at once; a new one beyond is refused and counted "
        f"(default {TwinConfig.max_sections})",
    )
    parser.add_argument(
        "--idle-rounds",
        type=int,
        default=TwinConfig.idle_rounds,
        metavar="R",
        help="retire a section silent for R rounds of the others (0: never; "
        f"default {TwinConfig.idle_rounds})",
    )
    parser.add_argument(
        "--inbox",
        type=int,
        default=1 << 14,
        metavar="N",
        help="samples queued for processing; beyond, dropped and counted (default 16384)",
    )
    parser.add_argument(
        "--shed-lag",
        type=parse_shed_lag,
        default=SHED_LAG_S,
        metavar="A,B,C,D",
        help="overload: shed level 1, 2, 3, 4 when a batch's oldest sample waited A, B, C, D s "
        f"(default {','.join(map(str, SHED_LAG_S))}; 'off': never shed); see README, Overload",
    )
    parser.add_argument(
        "--shard",
        action="store_true",
        help="share the sections with the other --shard twins on the bus (rendezvous hashing "
        "over the live ones; a twin that dies is taken over, one that joins is handed its "
        "sections): see bus/shards.py",
    )
    parser.add_argument(
        "--name",
        default="_twin",
        help="status key hqm/<name>/status (with --shard: the member name, unique per twin; "
        "default twin-<pid>)",
    )
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S")
    bus.add_wall_duration_args(parser, "the twin")
    bus.add_zenoh_args(parser)


def config_from_args(args: argparse.Namespace) -> TwinConfig:
    """The TwinConfig ``hqm twin`` runs with these flags (validated once, here)."""
    tcfg = load_trainer_config(args.config, args.set)
    snap = getattr(args, "snapshot_s", 60.0)
    if not (snap >= 0 and snap < float("inf")):
        raise UsageError(f"--snapshot-s: expected S >= 0, got {snap}")
    try:
        return TwinConfig(
            trainer=tcfg,
            seed=args.seed,
            close_loop=args.close_loop,
            max_sections=getattr(args, "max_sections", TwinConfig.max_sections),
            idle_rounds=getattr(args, "idle_rounds", TwinConfig.idle_rounds),
            snapshot_s=snap,
            snapshot_phase=getattr(args, "snapshot_phase", TwinConfig.snapshot_phase),
        )
    except ValueError as e:
        raise UsageError(str(e)) from None


def main(
    args: argparse.Namespace,
    catch_up: Callable[[TwinService], dict[str, tuple[str, int]]] | None = None,
) -> int:
    """``hqm twin``; ``catch_up`` is what ``--resume`` passes (see hqm_twin.twin_verb)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    bus.key_expr(args.key, "--key")
    if not 1 <= args.inbox <= 1 << 24:
        raise UsageError(f"--inbox: expected 1..{1 << 24}, got {args.inbox}")
    cfg = config_from_args(args)
    shard = getattr(args, "shard", False)
    name = args.name
    if shard and name == "_twin":
        name = f"twin-{os.getpid()}"
    if not SECTION_RE.match(name):
        raise UsageError(f"--name: {name!r} is not a key chunk (letters, digits, _ and -)")
    opts = bus.options_from_args(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with bus.open_session(opts) as session:
        svc = TwinService(
            session,
            cfg,
            key_expr=args.key,
            name=name,
            status_interval_s=args.status_interval,
            queue_size=args.inbox,
            shard=shard,
            shed_lag_s=getattr(args, "shed_lag", SHED_LAG_S),
        ).start(catch_up)
        print(
            f"hqm twin: serving {args.key} on zenoh ({bus.describe(opts)}); Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        t0 = time.monotonic()
        last = -1
        while not stop.wait(1.0):
            if isinstance(svc.error, HqmError):  # e.g. a snapshot --resume cannot use
                svc.stop()
                raise svc.error
            if svc.failed:
                break
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            if svc.core.accepted != last:
                last = svc.core.accepted
                print(
                    f"  sections {len(svc.core.sections)}  obs {svc.core.accepted}  "
                    f"rejected {sum(svc.core.rejected.values())}",
                    file=sys.stderr,  # progress: stderr; the summary: stdout
                    flush=True,
                )
        s = svc.stop()

    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"

    print(
        f"hqm twin: {s['accepted']} obs from {s['sections']} sections, "
        f"{s['published']} messages out, rejected: {counts(s['rejected'])}; "
        f"events: {counts(s['events'])}; dropped {s['dropped']}; "
        f"{time.monotonic() - t0:.1f} s"
    )
    if s["shard"] is not None:
        sh = s["shard"]
        print(
            f"hqm twin: shard {sh['me']} of {len(sh['members'])} live: owns {sh['owned']}, "
            + ", ".join(
                f"{k} {sh.get(k, 0)}"
                for k in (
                    "handoffs_out",
                    "handoffs_in",
                    "takeover",
                    "cold",
                    "late",
                    "suppressed",
                    "handoff_timeout",
                    "standby_overflow",
                )
            )
        )
    ld = s["load"]
    print(
        f"hqm twin: lag max {ld['lag_max_s']:.3f} s, backlog max {ld['backlog_max']}; "
        "obs per shed level: " + ", ".join(f"{k} {n}" for k, n in ld["shed"].items())
    )
    if s["failed"]:
        print(f"hqm twin: the processing loop failed: {s['failed']}", file=sys.stderr)
        return 1
    if s["dropped"]:
        print(f"hqm twin: {s['dropped']} samples dropped (inbox full)", file=sys.stderr)
        return 1
    return 0
