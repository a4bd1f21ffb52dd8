"""Shards with failover (``hqm twin --shard``): several twins share the sections, no static split.

Ownership is rendezvous (highest-random-weight) hashing of each section over the twins that are
alive: the owner of a section is the member with the largest ``weight(member, section)``. A
twin is alive while its zenoh liveliness token ``<prefix>-shard/member/<name>`` is; zenoh drops
the token of a process that dies (kill -9 included) as soon as its link closes, so every twin
sees the same set of members, and so the same owner per section, without talking to the others.
A member that joins or leaves moves only the sections whose top weight it holds.

Every twin sees every obs and every twin output on the bus. For a section it does not own it
keeps a *standby*: the latest snapshot of the section seen on the bus (``state``, published by
the owner every ``snapshot_s`` of stream time, or a handoff) and the obs after it (bounded:
``standby_obs`` per section; more is counted as ``standby_overflow``). It also remembers, per
section and output kind, the last output t any twin published.

- **Takeover** (the owner's token disappears): each survivor that now owns one of its sections
  restores the standby snapshot and re-handles the buffered obs after it. The outputs that the
  dead owner already published (t at or below the last one seen, same run) are computed but not
  sent (``suppressed``); the rest go out late (``late``), not lost. The takeover waits
  ``TAKEOVER_GRACE_S`` (0.5 s, wall clock) after the token went, buffering the section's obs:
  zenoh can deliver the token's deletion ahead of the dead owner's last outputs, and one not yet
  seen would go out twice (seen once in CI: a policy published by the dead owner and again by
  its survivor). The grace moves outputs between ``suppressed`` and ``late``, never their bytes.
  A section with no snapshot whose buffer holds its obs from seq 0 is simply re-run from the
  start; one without either is started cold (``cold``: its outputs then differ from an
  uninterrupted run, and it is counted).
- **Handoff** (a twin joins and tops some sections): their old owner, in stream order, publishes
  each one's current snapshot on ``<prefix>-shard/handoff/<section>`` and stops serving it, then
  says so on ``<prefix>-shard/done/<name>`` (the members it saw and the sections it handed).
  The new owner buffers the section's obs until the handoff arrives, then resumes from it; a
  section the old owner did not serve (``done`` does not list it) starts from the buffer. The
  owners also publish a snapshot of every section they keep on ``<prefix>-shard/sync/<section>``
  (``syncs_out``), so the newcomer holds a standby of every section at once, not only after
  the next periodic snapshot (a newcomer has seen none of them). A handoff or sync snapshot
  does not count as one of the section's periodic snapshots (its seq is the
  next periodic one's), so the ``state`` stream stays that of an uninterrupted run.

From the takeover or handoff on, the section's outputs are byte for byte those of one twin that
never stopped (the resume contract of :mod:`hqm_twin.twin.snapshot`). Limits: the stream clock
of idle retirement is each twin's own (it counts the obs the twin handles), so a sharded twin
retires idle sections after its own obs count, not the whole corridor's.

This module holds the logic with no zenoh in it (:class:`ShardRouter`); the service
(:mod:`hqm_twin.bus.twin_service`) feeds it samples and membership changes in one thread.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from hqm_twin.twin.core import TwinCore
from hqm_twin.twin.messages import MessageError, Obs, State, decode, parse_key
from hqm_twin.twin.snapshot import SnapshotError

log = logging.getLogger("hqm.twin")
OUT_KINDS = ("pred", "params", "policy", "control", "state")
# the outputs a twin watches on the bus, each kind on its own: an owner killed between its pred
# and its policy of one step has published the pred and not the policy, so a policy seen cannot
# stand for the pred (a survivor that inferred it published that pred a second time)
TRACKED = OUT_KINDS
HANDOFF_WAIT_S = 5.0  # a handoff the old owner never sends: start from the standby after this
# a takeover waits this long (wall clock) after the owner's token went: zenoh may deliver the
# token's deletion ahead of the dead owner's last outputs (declarations overtake queued data),
# and an output not yet seen would be published a second time. Only what is suppressed and what
# goes out late depends on it, never an output's bytes.
TAKEOVER_GRACE_S = 0.5


def shard_prefix(prefix: str) -> str:
    """Shard traffic lives outside ``<prefix>/**`` (recordings do not hold it)."""
    return f"{prefix}-shard"


def member_key(prefix: str, name: str) -> str:
    return f"{shard_prefix(prefix)}/member/{name}"


def handoff_key(prefix: str, section: str) -> str:
    return f"{shard_prefix(prefix)}/handoff/{section}"


def sync_key(prefix: str, section: str) -> str:
    return f"{shard_prefix(prefix)}/sync/{section}"


def done_key(prefix: str, name: str) -> str:
    return f"{shard_prefix(prefix)}/done/{name}"


def weight(member: str, section: str) -> int:
    """The rendezvous weight of a member for a section (the same in every process)."""
    h = hashlib.blake2b(f"{member}\x00{section}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big")


def owner(members: Iterable[str], section: str) -> str | None:
    """The member with the top weight for the section (None with no member)."""
    best: tuple[int, str] | None = None
    for m in members:
        w = (weight(m, section), m)
        if best is None or w > best:
            best = w
    return None if best is None else best[1]


_HEAD = re.compile(
    rb'"run_id":"([^"\\]{0,256})","section":"[^"]*","seq":\d+,"t":(\d+),"dt_s":[^,]*'
    rb'(?:,"obs_seq":(\d+))?'
)


def _head(payload: bytes) -> tuple[str, int, int | None] | None:
    """(run_id, t, obs_seq) of a twin output as :meth:`Message.encode` writes it (fixed field
    order), read off its first bytes: the standby looks at every output of every twin, and a
    500 kB state need not be parsed for three numbers. None for anything else."""
    m = _HEAD.search(payload, 0, 512)
    if m is None:
        return None
    obs_seq = m.group(3)
    return m.group(1).decode(), int(m.group(2)), None if obs_seq is None else int(obs_seq)


@dataclass
class Standby:
    """What a twin keeps of a section it does not serve: the latest snapshot and the obs after."""

    state: bytes | None = None
    state_seq: int = -1  # obs_seq of the snapshot (-1: none)
    run_id: str = ""
    handoff: bool = False  # the snapshot is a handoff (not one of the periodic ones)
    obs: deque[tuple[str, bytes, Obs]] = field(default_factory=deque)
    overflow: int = 0

    def set_state(self, payload: bytes, run_id: str, obs_seq: int, handoff: bool) -> bool:
        if self.state is not None and run_id == self.run_id and obs_seq < self.state_seq:
            return False  # older than the one held (a late periodic one after a handoff)
        self.state, self.run_id, self.state_seq, self.handoff = payload, run_id, obs_seq, handoff
        while self.obs and (self.obs[0][2].run_id != run_id or self.obs[0][2].seq <= obs_seq):
            self.obs.popleft()
        return True

    def add_obs(self, key: str, payload: bytes, o: Obs, bound: int) -> None:
        if self.state is not None and o.run_id == self.run_id and o.seq <= self.state_seq:
            return  # the snapshot already holds it
        if self.obs and o.run_id != self.obs[-1][2].run_id and o.seq == 0:
            self.obs.clear()  # the publisher restarted: the old run's obs are of no use
        self.obs.append((key, payload, o))
        while len(self.obs) > bound:
            self.obs.popleft()
            self.overflow += 1


class ShardRouter:
    """Owned sections go through the core; the others are kept on standby.

    ``sink(key, payload)`` publishes; ``announce(key, payload)`` publishes shard traffic
    (handoffs, done). Everything runs on the caller's one thread, in the order samples arrive.
    """

    def __init__(
        self,
        core: TwinCore,
        me: str,
        sink: Callable[[str, bytes], None],
        announce: Callable[[str, bytes], None],
        *,
        standby_obs: int = 4096,
        handoff_wait_s: float = HANDOFF_WAIT_S,
        takeover_grace_s: float = TAKEOVER_GRACE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = core
        self.me = me
        self.prefix = core.cfg.prefix
        self.sink = sink
        self.announce = announce
        self.standby_obs = standby_obs
        self.handoff_wait_s = handoff_wait_s
        self.takeover_grace_s = takeover_grace_s
        self.clock = clock
        self.members: frozenset[str] = frozenset({me})
        self.standby: dict[str, Standby] = {}
        self.pending: dict[str, tuple[str, float]] = {}  # section -> (old owner, since)
        self.grace: dict[str, float] = {}  # section -> since: a takeover waiting its grace
        self.last_out: dict[tuple[str, str], tuple[str, int]] = {}  # (section, kind) -> run, t
        self.counts: Counter[str] = Counter()
        self.done_from: dict[str, set[str]] = {}  # member -> sections it said it handed
        self.bad = 0

    # ------------------------------------------------------------------ ownership
    def owns(self, section: str) -> bool:
        return owner(self.members, section) == self.me

    def set_members(self, members: Iterable[str]) -> None:
        """A new view of the live twins (always holding this one)."""
        new = frozenset(members) | {self.me}
        old = self.members
        if new == old:
            return
        self.members = new
        self.counts["views"] += 1
        log.info("shard members %s (was %s)", sorted(new), sorted(old))
        handed = []
        joined = bool(new - old - {self.me})
        for section in list(self.core.sections):
            if owner(new, section) != self.me:
                self._hand_off(section)
                handed.append(section)
            elif joined:  # the newcomer gets a standby of what it would take over
                snap = self.core.snapshot(self.core.sections[section]).encode()
                self.announce(sync_key(self.prefix, section), snap)
                self.counts["syncs_out"] += 1
        payload = json.dumps({"from": self.me, "members": sorted(new), "handed": handed})
        self.announce(done_key(self.prefix, self.me), payload.encode())
        for section in list(self.standby):
            if owner(new, section) != self.me or owner(old, section) == self.me:
                continue
            prev = owner(old, section)
            if prev is not None and prev in new:  # it lives: it hands the section over
                self.pending[section] = (prev, self.clock())
            else:  # it died: take over from the standby (after the grace)
                self.pending.pop(section, None)
                self._take_over(section)
        for section, (prev, _) in list(self.pending.items()):
            if not self.owns(section):  # it moved on again: keep the standby
                del self.pending[section]
            elif prev not in new:  # the old owner died before handing over
                del self.pending[section]
                self._take_over(section)
        for section in list(self.grace):
            if not self.owns(section):  # it moved on again before the grace ran out
                del self.grace[section]
        self._expire_grace()

    def _take_over(self, section: str) -> None:
        """Take a dead owner's section over once its last outputs had time to arrive: until
        ``takeover_grace_s`` has passed its obs are buffered in the standby (as for a handoff)."""
        if self.takeover_grace_s <= 0:
            self._activate(section, "takeover")
        else:
            self.grace.setdefault(section, self.clock())

    def _expire_grace(self) -> None:
        now = self.clock()
        for section, since in list(self.grace.items()):
            if now - since >= self.takeover_grace_s:
                del self.grace[section]
                self._activate(section, "takeover")

    def _hand_off(self, section: str) -> None:
        st = self.core.sections.pop(section)
        snap = self.core.snapshot(st)  # seq = the next periodic snapshot's: not one of them
        payload = snap.encode()
        self.announce(handoff_key(self.prefix, section), payload)
        sb = self.standby.setdefault(section, Standby())
        sb.obs.clear()
        sb.set_state(payload, st.run_id, st.last_seq, handoff=True)
        self.counts["handoffs_out"] += 1

    def leave(self) -> None:
        """This twin stops: hand every section it serves over (to whoever owns it without
        this twin; the snapshot goes to everyone, as standby). A takeover still in its grace
        is made first, so that what it buffered is answered before the section is handed on."""
        for section in list(self.grace):
            self._activate(section, "takeover")
        for section in list(self.core.sections):
            self._hand_off(section)

    def _activate(self, section: str, how: str) -> None:
        """Serve a section from its standby: restore the snapshot, re-handle the obs after it,
        publish only what no twin published yet."""
        sb = self.standby.pop(section, None)
        self.pending.pop(section, None)
        self.grace.pop(section, None)
        if sb is None:
            return
        if sb.state is not None:
            try:
                snap = decode(sb.state, expected="state")
                assert isinstance(snap, State)
                st = self.core.restore(snap)
            except (MessageError, SnapshotError, ValueError) as e:
                log.error("%s of %s: its snapshot is unusable (%s); starting cold", how, section, e)
                self.counts["cold"] += 1
            else:
                if sb.handoff:
                    st.snap_seq = snap.seq  # a handoff is not one of the periodic snapshots
        elif sb.obs and sb.obs[0][2].seq > 0:
            self.counts["cold"] += 1  # no snapshot and not the run's start: joined late
            log.warning("%s of %s without a snapshot: starting cold", how, section)
        if sb.overflow:
            self.counts["standby_overflow"] += sb.overflow
        self.counts["handoffs_in" if how == "handoff" else how] += 1
        for key, payload, _o in sb.obs:
            self._serve(key, payload, catch_up=True)

    def _expire_pending(self) -> None:
        now = self.clock()
        for section, (prev, since) in list(self.pending.items()):
            if now - since >= self.handoff_wait_s:
                log.warning("no handoff of %s from %s in %.1f s", section, prev, now - since)
                self.counts["handoff_timeout"] += 1
                self._activate(section, "takeover")

    # ------------------------------------------------------------------ samples
    def _serve(self, key: str, payload: bytes, *, catch_up: bool = False) -> None:
        for k, p in self.core.handle(key, payload):
            parsed = parse_key(k, self.prefix)
            if parsed is not None and parsed[1] in OUT_KINDS:
                sec, kind = parsed
                seen = self.last_out.get((sec, kind))
                head = None if seen is None else _head(p)
                if head is not None and seen is not None:
                    if head[0] == seen[0] and head[1] <= seen[1]:
                        self.counts["suppressed"] += 1  # the owner before published it
                        continue
                if catch_up:
                    self.counts["late"] += 1
            self.sink(k, p)

    def tick(self) -> None:
        """Called when idle and between samples: handoffs that never came, takeovers whose
        grace ran out."""
        if self.pending:
            self._expire_pending()
        if self.grace:
            self._expire_grace()

    def handle(self, key: str, payload: bytes) -> bool:
        """One sample (obs, a twin output, a handoff or a done). True for an obs (flow
        control counts those)."""
        sp = shard_prefix(self.prefix) + "/"
        if key.startswith(sp):
            self._shard_msg(key[len(sp) :], payload)
            return False
        parsed = parse_key(key, self.prefix)
        if parsed is None:
            self.core.handle(key, payload)  # counted as bad_key by the core
            return False
        section, kind = parsed
        if kind == "obs":
            self._obs(section, key, payload)
            return True
        if kind in TRACKED:
            self._output(section, kind, payload)
        return False

    def _obs(self, section: str, key: str, payload: bytes) -> None:
        if self.pending:
            self._expire_pending()
        if self.grace:
            self._expire_grace()
        mine = self.owns(section)
        if mine and section in self.core.sections:
            self._serve(key, payload)
            return
        try:
            o = decode(payload, expected="obs")
        except MessageError:
            self.core.handle(key, payload)  # rejected and counted by the core
            return
        assert isinstance(o, Obs)
        if o.section != section:
            self.core.handle(key, payload)  # key_mismatch, counted
            return
        if mine and section not in self.pending and section not in self.grace:
            sb = self.standby.get(section)
            if sb is None and o.seq > 0:
                # a run under way that this twin never saw: its owner before this twin
                # joined (if it lives) hands it over; until then, buffer
                prev = owner(self.members - {self.me}, section)
                if prev is not None and section not in self.done_from.get(prev, {section}):
                    prev = None  # it said it had nothing of it to hand over
                if prev is not None:
                    self.pending[section] = (prev, self.clock())
            elif sb is not None:
                sb.add_obs(key, payload, o, self.standby_obs)
                self._activate(section, "handoff" if sb.handoff else "takeover")
                return
            if section not in self.pending:
                self._serve(key, payload)
                return
        self.standby.setdefault(section, Standby()).add_obs(key, payload, o, self.standby_obs)

    def _output(self, section: str, kind: str, payload: bytes) -> None:
        head = _head(payload)
        if head is None:
            self.bad += 1
            return
        run_id, t, obs_seq = head
        seen = self.last_out.get((section, kind))
        if seen is None or seen[0] != run_id or t > seen[1]:
            self.last_out[(section, kind)] = (run_id, t)
        if kind == "state" and section not in self.core.sections and obs_seq is not None:
            self.standby.setdefault(section, Standby()).set_state(payload, run_id, obs_seq, False)

    def _keep_state(self, section: str, payload: bytes, handoff: bool) -> bool:
        head = _head(payload)
        if head is None or head[2] is None:
            self.bad += 1
            return False
        run_id, _t, obs_seq = head
        sb = self.standby.setdefault(section, Standby())
        return sb.set_state(payload, run_id, obs_seq, handoff)

    def _shard_msg(self, rest: str, payload: bytes) -> None:
        kind, _, name = rest.partition("/")
        if kind == "sync":  # a standby snapshot (a twin joined): its owner goes on serving
            if name not in self.core.sections:
                self._keep_state(name, payload, handoff=True)
        elif kind == "handoff":
            if name in self.core.sections:
                return  # our own, echoed back (we no longer serve it: cannot happen) or stale
            self._keep_state(name, payload, handoff=True)
            if name in self.pending and self.owns(name):
                self._activate(name, "handoff")
        elif kind == "done":
            try:
                d = json.loads(payload)
                sender, handed = d["from"], set(d["handed"])
            except (ValueError, KeyError, TypeError):
                self.bad += 1
                return
            if sender == self.me:
                return
            self.done_from[sender] = handed
            for section, (prev, _) in list(self.pending.items()):
                if prev == sender and section not in handed and self.owns(section):
                    self._activate(section, "handoff_none")  # it did not serve it

    # ------------------------------------------------------------------ status
    def status(self, backlog: int) -> dict[str, Any]:
        """``backlog``: samples waiting in the twin's inbox (how far it lags the bus)."""
        owned = sorted(self.core.sections)
        return {
            "members": sorted(self.members),
            "me": self.me,
            "owned": len(owned),
            "owned_sections": owned[:200],
            "pending": len(self.pending) + len(self.grace),  # handoffs awaited, takeovers in grace
            "standby": len(self.standby),
            "backlog": backlog,
            **{k: int(v) for k, v in sorted(self.counts.items())},
        }
