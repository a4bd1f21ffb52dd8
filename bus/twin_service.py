"""The live twin service (``hqm twin``): zenoh obs in, pred/params/policy(/control) out.

One process serves any number of sections (each with its own trainer state inside one
:class:`~hqm_twin.twin.core.TwinCore`); several processes split the sections by key expression
(``--key 'hqm/corridor-a-*/obs'``). The loop is :func:`~hqm_twin.twin.core.drive`, the same one
replay uses; only the source (a zenoh subscriber) and the sink (zenoh publishers) are live here.

A periodic ``status`` message (``hqm/<name>/status``, default name ``_twin``) reports samples
received and accepted, rejections per reason and stream events. Status is the one place a
wall clock enters (when to send it), and it is never part of replay's comparison.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

from hqm_twin.bus import session as bus
from hqm_twin.twin.config_file import load_trainer_config
from hqm_twin.twin.core import TwinConfig, TwinCore, drive
from hqm_twin.twin.errors import HqmError, UsageError
from hqm_twin.twin.messages import MessageError, Obs, decode, key_of, parse_key

log = logging.getLogger("hqm.twin")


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
        queue_size: int = 1 << 14,  # a full queue back-pressures the publishers (BLOCK)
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
        self._lock = threading.Lock()  # the loop's handle() and the status ticker
        self._stop_ticker = threading.Event()
        self._ticker: threading.Thread | None = None
        self.published = 0
        self.error: BaseException | None = None
        # resume (--resume): samples buffered while catching up, and what catch-up handled
        self._catch_up: Callable[[TwinService], dict[str, tuple[str, int]]] | None = None
        self._pending: deque[tuple[str, bytes]] = deque()
        self.skipped = 0  # live obs dropped because catch-up had handled them already
        # the latest snapshot of each section served, answered on <prefix>/*/state queries
        self._latest_state: dict[str, bytes] = {}
        self._state_queryable: Any = None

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
        self._publisher(key).put(payload)
        self.published += 1

    def _answer_state(self, query: Any) -> None:
        """A ``get`` on ``hqm/<section>/state`` (wildcards allowed): the latest snapshot of
        every matching section this twin serves."""
        import zenoh

        want = zenoh.KeyExpr(str(query.key_expr))
        for key, payload in list(self._latest_state.items()):
            if want.intersects(zenoh.KeyExpr(key)):
                query.reply(key, payload)

    def _source(self) -> Iterator[tuple[str, bytes]]:
        for sample in self._sub:
            yield str(sample.key_expr), sample.payload.to_bytes()

    def publish_status(self) -> None:
        with self._lock:
            st = self.core.status(self.name, self._status_seq)
            self._status_seq += 1
        self._status_pub.put(st.encode())

    def _tick_loop(self) -> None:
        while not self._stop_ticker.wait(self.status_interval_s):
            self.publish_status()

    # ------------------------------------------------------------------ resume
    @property
    def lock(self) -> threading.Lock:
        return self._lock

    def sink(self, key: str, payload: bytes) -> None:
        self._sink(key, payload)

    def pull_pending(self) -> int:
        """Move what the subscriber holds into the pending buffer (catch-up peeks at it)."""
        n = 0
        while self._sub is not None:
            sample = self._sub.try_recv()
            if sample is None:
                break
            self._pending.append((str(sample.key_expr), sample.payload.to_bytes()))
            n += 1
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
        import zenoh

        self._catch_up = catch_up
        self._state_queryable = self.session.declare_queryable(
            key_of("*", "state", self.core.cfg.prefix), self._answer_state
        )

        self._status_pub = self._publisher(key_of(self.name, "status", self.core.cfg.prefix))
        self._sub = self.session.declare_subscriber(
            self.key_expr, zenoh.handlers.FifoChannel(self.queue_size)
        )
        self.publish_status()  # announce: a status with nothing received says "I am up"
        self._thread = threading.Thread(target=self._run, name="hqm-twin", daemon=True)
        self._thread.start()
        self._ticker = threading.Thread(target=self._tick_loop, name="hqm-twin-status", daemon=True)
        self._ticker.start()
        return self

    def _run(self) -> None:
        try:
            if self._catch_up is not None:
                done = self._catch_up(self)
                drive(self._locked, self._resumed_source(done), self._sink)
                return
            drive(self._locked, self._source(), self._sink)
        except BaseException as e:  # pragma: no cover - reported by stop()
            self.error = e
            log.exception("twin loop failed")

    def stop(self) -> dict[str, Any]:
        if self._state_queryable is not None:
            self._state_queryable.undeclare()
            self._state_queryable = None
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._stop_ticker.set()
        if self._ticker is not None:
            self._ticker.join(timeout=30)
        if self.error is None:
            self.publish_status()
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
        }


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
        metavar="TRAINER.toml",
        help="trainer config (examples: twin/configs/default.toml, paper.toml)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one trainer knob (repeatable)",
    )
    parser.add_argument(seed_flag, type=int, default=1, help="seed of the trainer's draws")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--key", default="hqm/*/obs", help="obs key expression to serve")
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
    parser.add_argument("--name", default="_twin", help="status key hqm/<name>/status")
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S wall seconds (default: until SIGINT/SIGTERM)",
    )
    bus.add_zenoh_args(parser)


def config_from_args(args: argparse.Namespace) -> TwinConfig:
    """The TwinConfig ``hqm twin`` runs with these flags."""
    tcfg = load_trainer_config(args.config, args.set)
    snap = getattr(args, "snapshot_s", 60.0)
    if not (snap >= 0 and snap < float("inf")):
        raise UsageError(f"--snapshot-s: expected S >= 0, got {snap}")
    return TwinConfig(trainer=tcfg, seed=args.seed, close_loop=args.close_loop, snapshot_s=snap)


def main(
    args: argparse.Namespace,
    catch_up: Callable[[TwinService], dict[str, tuple[str, int]]] | None = None,
) -> int:
    """``hqm twin``; ``catch_up`` is what ``--resume`` passes (see hqm_twin.twin_verb)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    bus.key_expr(args.key, "--key")
    cfg = config_from_args(args)
    opts = bus.options_from_args(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with bus.open_session(opts) as session:
        svc = TwinService(
            session, cfg, key_expr=args.key, name=args.name, status_interval_s=args.status_interval
        ).start(catch_up)
        print(f"hqm twin: serving {args.key} on zenoh ({bus.describe(opts)}); Ctrl-C to stop")
        t0 = time.monotonic()
        last = -1
        while not stop.wait(1.0):
            if isinstance(svc.error, HqmError):  # e.g. a snapshot --resume cannot use
                svc.stop()
                raise svc.error
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
            if svc.core.accepted != last:
                last = svc.core.accepted
                print(
                    f"  sections {len(svc.core.sections)}  obs {svc.core.accepted}  "
                    f"rejected {sum(svc.core.rejected.values())}",
                    flush=True,
                )
        s = svc.stop()
    print(
        f"hqm twin: {s['accepted']} obs from {s['sections']} sections, "
        f"{s['published']} messages out, rejected {s['rejected'] or 'none'}, "
        f"events {s['events'] or 'none'}, {time.monotonic() - t0:.1f} s"
    )
    return 0
