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

Never stalling zenoh: samples arrive through a callback that only appends to a bounded inbox
(``queue_size`` samples); the processing thread drains it. When the inbox is full the sample
is dropped and counted (``overflow`` in status' ``rejected`` and in the summary; the verb then
exits 1): zenoh's receive thread never waits on the twin, so zenoh never closes the link
("Unable to push non droppable network message ... Closing transport") behind our back.
Credit: the service acknowledges every sample it has handled on ``hqm-flow/<id>``
(:class:`~hqm_twin.bus.flow.AckPublisher`), so producers at full speed keep a bounded window
against it and the inbox does not overflow (bus/flow.py has the protocol). Outputs go out as
plain session puts: no zenoh publisher is kept per section.
If the processing loop itself dies (it should not: :meth:`TwinCore.handle` turns any exception
into a counted ``internal`` rejection), one last status carries ``events.loop_failed = 1``, the
ticker stops (no frozen counters) and ``hqm twin`` exits 1.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

from hqm_twin.bus import session as bus
from hqm_twin.bus.flow import AckPublisher
from hqm_twin.twin.config_file import load_trainer_config
from hqm_twin.twin.core import TwinConfig, TwinCore, drive
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.messages import Announce, key_of

log = logging.getLogger("hqm.twin")
ANNOUNCE_EVERY = 10  # status intervals between two announcements (also at start and on query)


def hqm_version() -> str:
    try:
        return importlib.metadata.version("hqm-twin")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a bare checkout
        return "unknown"


def _block() -> Any:
    import zenoh

    return zenoh.CongestionControl.BLOCK


class _Locked:
    """The core as drive() sees it: handle() under the service's lock (status reads it)."""

    def __init__(self, svc: TwinService) -> None:
        self.svc = svc

    def handle(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        with self.svc._lock:
            return self.svc.core.handle(key, payload)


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
    ) -> None:
        self.session = session
        self.core = TwinCore(config)
        self._locked = _Locked(self)
        self.key_expr = key_expr
        self.name = name
        self.status_interval_s = status_interval_s
        self.queue_size = queue_size
        self._pubs: dict[str, Any] = {}
        self._sub: Any = None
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
        self._block = _block()
        self._ack: AckPublisher | None = None
        self.dropped = 0  # samples refused because the inbox was full (overflow)
        self._inbox: deque[tuple[str, bytes]] = deque()
        self._cv = threading.Condition()
        self._closing = False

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
        # A plain session put: no declared publisher per section, so nothing per section
        # lives in zenoh (sections come and go; zenoh 1.10 mis-routes samples once a session
        # has declared and undeclared ~65k publishers). It costs ~0.5 µs more than a
        # declared publisher's put.
        self.session.put(key, payload, congestion_control=self._block)
        self.published += 1
        if self.core.retired:
            self.core.retired.clear()  # nothing to release: no per-section zenoh resources

    def _on_sample(self, sample: Any) -> None:
        """On zenoh's receive thread: append or drop, never wait."""
        item = (str(sample.key_expr), sample.payload.to_bytes())
        with self._cv:
            if len(self._inbox) >= self.queue_size:
                self.dropped += 1
                if self.dropped == 1:
                    log.warning(
                        "inbox full (%d samples): dropping and counting (overflow)",
                        self.queue_size,
                    )
                return
            self._inbox.append(item)
            self._cv.notify()

    def _source(self) -> Iterator[tuple[str, bytes]]:
        while True:
            with self._cv:
                while not self._inbox and not self._closing:
                    self._cv.wait(0.5)
                if not self._inbox:
                    return  # closing and drained
                item = self._inbox.popleft()
            yield item

    def status_message(self) -> Any:
        with self._lock:
            st = self.core.status(self.name, self._status_seq)
            self._status_seq += 1
        if self.dropped:
            st.rejected["overflow"] = self.dropped
        if self.error is not None:
            st.events["loop_failed"] = 1
        return st

    def publish_status(self) -> None:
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
        while not self._stop_ticker.wait(self.status_interval_s):
            self.publish_status()
            if self.error is not None:
                return  # said so once; never go on publishing frozen counters
            ticks += 1
            if ticks % ANNOUNCE_EVERY == 0:
                self.publish_announcement()

    def start(self) -> TwinService:
        prefix = self.core.cfg.prefix
        self._status_pub = self._publisher(key_of(self.name, "status", prefix))
        self._announce_key = key_of(self.name, "announce", prefix)
        self._announce_pub = self._publisher(self._announce_key)
        self._queryable = self.session.declare_queryable(self._announce_key, self._on_query)
        self._ack = AckPublisher(self.session, "twin")  # credit for producers at full speed
        self._sub = self.session.declare_subscriber(self.key_expr, self._on_sample)
        self.publish_announcement()  # config, seed and version, for the recorders
        self.publish_status()  # a status with nothing received says "I am up"
        self._thread = threading.Thread(target=self._run, name="hqm-twin", daemon=True)
        self._thread.start()
        self._ticker = threading.Thread(target=self._tick_loop, name="hqm-twin-status", daemon=True)
        self._ticker.start()
        return self

    def _run(self) -> None:
        try:
            drive(self._locked, self._source(), self._sink, self._acked)
        except BaseException as e:  # reported by status, stop() and the exit status
            self.error = e
            log.exception("twin loop failed")
            self.publish_status()

    def _acked(self) -> None:
        self._ack.processed += 1
        self._ack.dropped = self.dropped

    @property
    def failed(self) -> bool:
        return self.error is not None

    def stop(self) -> dict[str, Any]:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)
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
        }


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
    parser.add_argument("--name", default="_twin", help="status key hqm/<name>/status")
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S")
    parser.add_argument(
        "--for",
        dest="duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S wall-clock seconds (default: until SIGINT/SIGTERM)",
    )
    # the old spelling; --duration means simulated seconds everywhere else
    parser.add_argument("--duration", dest="duration", type=float, help=argparse.SUPPRESS)
    bus.add_zenoh_args(parser)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    bus.key_expr(args.key, "--key")
    if not 1 <= args.inbox <= 1 << 24:
        raise UsageError(f"--inbox: expected 1..{1 << 24}, got {args.inbox}")
    tcfg = load_trainer_config(args.config, args.set)
    try:
        cfg = TwinConfig(
            trainer=tcfg,
            seed=args.seed,
            close_loop=args.close_loop,
            max_sections=args.max_sections,
            idle_rounds=args.idle_rounds,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    opts = bus.options_from_args(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with bus.open_session(opts) as session:
        svc = TwinService(
            session,
            cfg,
            key_expr=args.key,
            name=args.name,
            status_interval_s=args.status_interval,
            queue_size=args.inbox,
        ).start()
        print(
            f"hqm twin: serving {args.key} on zenoh ({bus.describe(opts)}); Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        t0 = time.monotonic()
        last = -1
        while not stop.wait(1.0):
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
    if s["failed"]:
        print(f"hqm twin: the processing loop failed: {s['failed']}", file=sys.stderr)
        return 1
    if s["dropped"]:
        print(f"hqm twin: {s['dropped']} samples dropped (inbox full)", file=sys.stderr)
        return 1
    return 0
