"""Replay from any time: ``hqm replay FILE --from T`` (``--verify``, ``--out``, ``--publish``).

A section starts at its last snapshot (``state``) at or before step T. The file is not read
from the start: a binary search over the chunk list (one chunk decompressed per probe, by the
step ``t`` of its first message) finds the chunk where T begins, and a walk back from there,
chunk by chunk, finds each section's snapshot and the obs of the snapshot's step (what comes
after it, in file order, is what the snapshot's twin went on with). Reading forward from the
earliest of those chunks then needs only the minutes after the snapshots.

A recording without snapshots (made before they existed, or with ``snapshot_s = 0``) has
nothing to start from: replay then runs from the beginning, and ``--verify`` compares the
outputs from T on; the note says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hqm_twin.replay.reader import Recording, _t_of


@dataclass
class StartPlan:
    T: int
    start: int  # index of the first chunk (segment) to read
    segments: int  # how many the recording has
    states: dict[str, bytes] = field(default_factory=dict)  # section -> state payload
    snap_t: dict[str, int] = field(default_factory=dict)  # section -> t of its snapshot
    fresh: list[str] = field(default_factory=list)  # sections that start from nothing
    probes: int = 0  # chunks decompressed to find the start
    note: str = ""

    def describe(self) -> str:
        if self.note:
            return self.note
        ts = sorted(self.snap_t.values())
        return (
            f"from t={self.T}: {len(self.states)} sections from their snapshots at "
            f"t={ts[0]}..{ts[-1]}, reading {self.segments - self.start} of {self.segments} chunks"
            if ts
            else f"from t={self.T}: no section has a snapshot at or before it"
        )


def _first_t(rec: Recording, i: int) -> int | None:
    for m in rec._read(rec._segments[i : i + 1]):
        t = _t_of(m.data)
        if t is not None:
            return t
    return None


def plan(rec: Recording, T: int) -> StartPlan:
    """Where to start reading for step T, and the snapshots to restore."""
    segs = rec._segments
    n = len(segs)
    p = StartPlan(T=T, start=0, segments=n)
    obs_sections = {c.section for c in rec.channels.values() if c.kind == "obs" and c.section}
    if not any(c.kind == "state" for c in rec.channels.values()):
        p.note = (
            f"no snapshots in {rec.path} (recorded with snapshots off): replaying from the "
            f"start, comparing from t={T}"
        )
        p.fresh = sorted(obs_sections)
        return p
    # binary search: the first chunk whose first t is > T
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        t = _first_t(rec, mid)
        p.probes += 1
        if t is not None and t > T:
            hi = mid
        else:
            lo = mid + 1
    # walk back from there (that chunk included: sections interleave) until every section
    # has its snapshot at or before T and the obs of the snapshot's step
    want_obs: dict[str, int] = {}
    found_obs: set[str] = set()
    seen: set[str] = set()
    i = min(lo, n - 1)
    while i >= 0:
        msgs = list(rec._read(segs[i : i + 1]))
        p.probes += 1
        for m in reversed(msgs):
            sec = m.section
            if not sec:
                continue
            if m.kind == "state" and sec not in p.states:
                t = _t_of(m.data)
                if t is not None and t <= T:
                    p.states[sec] = m.data
                    p.snap_t[sec] = t
                    want_obs[sec] = t
            elif m.kind == "obs":
                seen.add(sec)
                if sec in want_obs and sec not in found_obs:
                    t = _t_of(m.data)
                    if t is not None and t <= want_obs[sec]:
                        found_obs.add(sec)
        p.start = i
        if obs_sections <= found_obs:
            break
        i -= 1
    missing = sorted(obs_sections - found_obs)
    if p.start == 0 and missing:
        p.fresh = missing  # no snapshot at or before T: these start from the empty road
    return p


def _t(payload: bytes) -> int | None:
    return _t_of(payload)


def stream_from(rec: Recording, p: StartPlan) -> Any:
    """The recorded messages from the plan's start chunk on."""
    return rec._read(rec._segments[p.start :])


def obs_after(rec: Recording, p: StartPlan):
    """(topic, payload) of the obs to hand a core restored from the plan's snapshots."""
    for m in stream_from(rec, p):
        if m.kind != "obs":
            continue
        st = p.snap_t.get(m.section or "")
        if st is not None:
            t = _t(m.data)
            if t is not None and t <= st:
                continue
        yield m.topic, m.data


def is_after(p: StartPlan, section: str | None, payload: bytes) -> bool:
    """Whether a recorded output belongs to what a replay from the plan recomputes."""
    st = p.snap_t.get(section or "")
    t = _t(payload)
    if st is None:
        return p.note == "" or t is None or t >= p.T
    return t is not None and t > st
