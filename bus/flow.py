"""End-to-end flow control over zenoh: consumers acknowledge, producers keep a bounded window.

Zenoh has none end to end (a reliable put only waits for the local queue; a consumer that
falls behind either stalls zenoh's receive thread or drops). This module is the protocol the
producers that run as fast as possible use (``hqm publish`` at max speed, the synthetic
corridor, ``hqm replay --publish --rate max``) against the consumers that must see everything
(``hqm twin``, ``hqm record``).

Protocol
--------
- **Ack key**: ``hqm-flow/<consumer-id>`` (outside ``hqm/**``, so recordings do not hold
  it). Payload: compact JSON ``{"consumer": ID, "role": "twin"|"recorder", "processed": N,
  "dropped": D, "backlog": B}``: N samples of its key expression taken off its inbox and
  handled since it started, D refused because its inbox was full, B waiting in its inbox now
  (optional). A consumer publishes it every
  ``interval_s`` (default 20 ms) while N moves and every 0.2 s while idle (a heartbeat), and
  once more when it stops (``"closing": true``).
- **Window**: a producer waits (bounded, ``wait_consumers_s``) for the first ack of at least
  one consumer and then until no new one is heard for ``SETTLE_S`` (0.5 s; consumers declare
  their subscriber before their first ack, so an ack heard means the puts reach them; a
  producer told how many consumers to expect, as ``hqm run``'s publisher is, waits for that
  many instead of settling),
  remembers each consumer's N at first sight (its base), and before each put blocks while
  ``sent − (N − base) ≥ window`` for the slowest live consumer. ``window``
  (default 2,048 samples) must stay below every consumer's inbox (the twin's: 16,384, the
  recorder's: 262,144), so a paced consumer never drops. A consumer that also takes other
  traffic (the recorder takes the twin's outputs as well as the obs) has an N that runs ahead
  of this producer's share; its backlog B bounds it too: the producer also waits while
  ``B + (sent since that ack came) ≥ window``, so its inbox stays below the window plus
  what others put in it between two acks.
- **Liveness**: a consumer whose acks stop for ``stale_s`` (default 5 s) or that says
  ``closing`` leaves the set; the producer goes on and counts it (``consumers_lost``). A
  producer with no consumer at all runs unpaced and says so (``paced: false``).
- **Limits**: N counts the consumer's whole stream, not one producer's share; with several
  producers at full speed each may run ahead by the others' traffic (their windows add up).
  One producer per consumer set is what the verbs do.

Wall time lives only here (ack timing, staleness): never in a data payload, so determinism
and replay are untouched.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from typing import Any

ACK_PREFIX = "hqm-flow"
DEFAULT_WINDOW = 2048
SETTLE_S = 0.5  # after the first ack, wait until no new consumer is heard for this long


def consumer_id(role: str) -> str:
    return f"{role}-{os.getpid()}-{os.urandom(3).hex()}"


class AckPublisher:
    """Consumer side: publish ``processed``/``dropped`` on ``hqm-flow/<id>`` as they move."""

    def __init__(
        self,
        session: Any,
        role: str,
        *,
        interval_s: float = 0.02,
        heartbeat_s: float = 0.2,
        backlog: Callable[[], int] | None = None,
        poked: bool = False,
    ) -> None:
        self.id = consumer_id(role)
        self.role = role
        self.key = f"{ACK_PREFIX}/{self.id}"
        self._pub = session.declare_publisher(self.key)
        self.processed = 0
        self.dropped = 0
        self._backlog = backlog  # samples waiting in the consumer's inbox now
        self._sent = (-1, -1, -1)
        self._interval = interval_s
        self._heartbeat = heartbeat_s
        self._stop = threading.Event()
        # poked: the consumer calls poke() whenever processed, dropped or its backlog moves,
        # so that an idle thread sleeps until then (or its next heartbeat) instead of waking
        # every interval_s to find nothing moved: a timed wake-up costs ~50 µs of CPU here
        # (a VM), 50 a second ~2.5 ms/s. The acks say the same; after an idle spell the first
        # one leaves at the poke instead of up to interval_s later.
        self._poked = poked
        self._idle = False
        self._wake = threading.Event()
        self._put()  # at once: a producer waiting for consumers need not wait a heartbeat
        self._thread = threading.Thread(target=self._loop, name=f"hqm-ack-{role}", daemon=True)
        self._thread.start()

    def _put(self, closing: bool = False) -> None:
        d: dict[str, Any] = {
            "consumer": self.id,
            "role": self.role,
            "processed": self.processed,
            "dropped": self.dropped,
        }
        if self._backlog is not None:
            d["backlog"] = int(self._backlog())
        if closing:
            d["closing"] = True
        self._pub.put(json.dumps(d, separators=(",", ":")).encode())

    def poke(self) -> None:
        """(``poked``) processed, dropped or the backlog moved: an idle thread wakes now."""
        if self._idle:
            self._idle = False
            self._wake.set()

    def _now(self) -> tuple[int, int, int]:
        return (self.processed, self.dropped, self._backlog() if self._backlog else 0)

    def _loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self._interval):
            while True:
                now = time.monotonic()
                cur = self._now()
                if cur != self._sent or now - last >= self._heartbeat:
                    self._sent = cur
                    last = now
                    self._put()
                    break
                if not self._poked:
                    break
                # idle: nothing moved for interval_s; sleep until a poke or the heartbeat
                self._wake.clear()
                self._idle = True
                if self._now() == self._sent:  # (a poke before _idle was set: seen here)
                    self._wake.wait(last + self._heartbeat - now)
                self._idle = False
                if self._stop.is_set():
                    return

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        self._put(closing=True)
        self._pub.undeclare()


class CreditGate:
    """Producer side: ``acquire()`` before each put blocks while the window is full."""

    def __init__(
        self,
        session: Any,
        *,
        window: int = DEFAULT_WINDOW,
        stale_s: float = 5.0,
    ) -> None:
        self.window = int(window)
        self.stale_s = stale_s
        self.sent = 0
        self.waits = 0  # times a put had to wait for credit
        self.consumers_lost: list[str] = []
        self._cv = threading.Condition()
        self._cons: dict[str, dict[str, Any]] = {}  # id -> base, processed, seen, dropped
        self._sub = session.declare_subscriber(f"{ACK_PREFIX}/*", self._on_ack)

    def _on_ack(self, sample: Any) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
            cid, n = str(d["consumer"]), int(d["processed"])
        except (ValueError, KeyError, TypeError):
            return
        with self._cv:
            c = self._cons.get(cid)
            if d.get("closing"):
                if c is not None and not c.get("gone"):
                    c["gone"] = True
                    self.consumers_lost.append(cid)
                self._cv.notify_all()
                return
            if c is None:
                # base: what it had processed before this producer's first put
                c = self._cons[cid] = {"base": n if self.sent == 0 else 0, "processed": n}
            c["processed"] = max(c["processed"], n)
            c["dropped"] = int(d.get("dropped", 0))
            b = d.get("backlog")
            # what waits in its inbox, plus what this producer sent since: its inbox now
            c["backlog"] = (int(b), self.sent) if isinstance(b, int) and b >= 0 else None
            c["seen"] = time.monotonic()
            self._cv.notify_all()

    def wait_consumers(
        self, timeout_s: float, settle_s: float = SETTLE_S, expect: int | None = None
    ) -> int:
        """Wait (bounded) until at least one consumer acknowledged, then until no new one has
        appeared for ``settle_s`` (every live consumer heartbeats within 0.2 s, so the others
        already running are heard too, not just the first); how many are known.

        ``expect``: the caller knows how many consumers there are (``hqm run`` starts its
        twin and recorder before the publisher's barrier): return as soon as that many are
        live, no settling (still bounded by ``timeout_s``; if fewer come, the settle rule
        above applies to those heard); 0 returns at once."""
        if expect is not None and expect <= 0:
            return len(self._live_locked())
        deadline = time.monotonic() + timeout_s
        with self._cv:
            if expect is not None:
                if self._cv.wait_for(lambda: len(self._live()) >= expect, timeout=timeout_s):
                    return len(self._live())
            else:
                self._cv.wait_for(lambda: bool(self._live()), timeout=timeout_s)
            n = len(self._live())
            quiet_until = time.monotonic() + settle_s
            while n:
                now = time.monotonic()
                if now >= quiet_until:
                    break
                self._cv.wait(timeout=quiet_until - now)
                m = len(self._live())
                if m != n:  # one more: the consumers have not all been heard yet
                    n = m
                    quiet_until = min(time.monotonic() + settle_s, deadline + settle_s)
            return len(self._live())

    def _live_locked(self) -> list[dict[str, Any]]:
        with self._cv:
            return self._live()

    def _live(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        out = []
        for cid, c in self._cons.items():
            if c.get("gone"):
                continue
            if now - c["seen"] > self.stale_s:
                c["gone"] = True
                self.consumers_lost.append(cid)
                continue
            out.append(c)
        return out

    def _outstanding(self) -> int:
        live = self._live()
        if not live:
            return 0
        return max(self._one_outstanding(c) for c in live)

    def _one_outstanding(self, c: dict[str, Any]) -> int:
        n = self.sent - (c["processed"] - c["base"])
        b = c.get("backlog")
        if b is not None:  # its inbox holds other traffic too: bounded by what it reports
            n = max(n, b[0] + self.sent - b[1])
        return n

    def acquire(self, n: int = 1) -> None:
        """Block until ``n`` more samples fit in the window of the slowest live consumer."""
        with self._cv:
            if self._outstanding() + n > self.window:
                self.waits += 1
                while self._outstanding() + n > self.window:
                    self._cv.wait(0.1)
            self.sent += n

    def drain(self, timeout_s: float = 60.0) -> bool:
        """Wait until every live consumer has processed all that was sent (bounded)."""
        with self._cv:
            return self._cv.wait_for(lambda: self._outstanding() <= 0, timeout=timeout_s)

    def summary(self) -> dict[str, Any]:
        with self._cv:
            return {
                "paced": bool(self._cons),
                "window": self.window,
                "consumers": len(self._cons),
                "consumers_lost": len(self.consumers_lost),
                "waits": self.waits,
                "outstanding": self._outstanding(),
                "consumer_dropped": sum(c.get("dropped", 0) for c in self._cons.values()),
            }

    def close(self) -> None:
        self._sub.undeclare()
