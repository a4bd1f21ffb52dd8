"""Zenoh helpers for tests: loopback peers on a free port, receive with timeouts."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.messages import key_of


def loopback_pair() -> tuple[bus.BusOptions, bus.BusOptions]:
    """(listen, connect) options on a fresh 127.0.0.1 port, multicast scouting off."""
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    return bus.BusOptions(listen=(ep,)), bus.BusOptions(connect=(ep,))


class Collector:
    """Collects every sample of a key expression (key, payload bytes) in arrival order."""

    def __init__(self, session: Any, key_expr: str) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._cv = threading.Condition()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self._cv:
            self.samples.append((str(s.key_expr), s.payload.to_bytes()))
            self._cv.notify_all()

    def wait(self, pred: Callable[[list[tuple[str, bytes]]], bool], timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cv:
            while not pred(self.samples):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def of(self, suffix: str) -> list[bytes]:
        with self._cv:
            return [p for k, p in self.samples if k.endswith(suffix)]

    def close(self) -> None:
        self.sub.undeclare()


def wait_until(predicate: Callable[[], Any], timeout: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` every ``poll_s`` until it holds or ``timeout`` s pass; its last value."""
    ev = threading.Event()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        ev.wait(poll_s)
    return bool(predicate())


def wait_matching(pub: Any, timeout: float = 10.0) -> None:
    """Wait until zenoh reports a subscriber matching the publisher."""
    if not wait_until(lambda: pub.matching_status.matching, timeout, poll_s=0.002):
        raise TimeoutError("no matching subscriber")


class PacedCorridor(threading.Thread):
    """A synthetic corridor published at ``rate`` steps per second (real zenoh publishers, one
    per section); ``t`` is the last step put, ``stop`` ends it early."""

    def __init__(
        self, session: Any, sections: int, steps: int, seed: int, rate: float, run_id: str
    ) -> None:
        super().__init__(daemon=True)
        self.cor = make_corridor(sections, steps, seed)
        self.steps, self.rate, self.run_id = steps, rate, run_id
        self.pubs = [
            session.declare_publisher(
                key_of(s.name, "obs"),
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for s in self.cor
        ]
        self.t = -1
        self.stop = threading.Event()

    def run(self) -> None:
        for t in range(self.steps):
            if self.stop.wait(1.0 / self.rate):
                return
            for s, p in zip(self.cor, self.pubs, strict=True):
                p.put(s.obs(t, self.run_id).encode())
            self.t = t
