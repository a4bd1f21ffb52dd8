"""The obs a live twin dropped at its full inbox, in the stream: ``status.drops`` (schema 6).

A twin whose inbox is full drops the sample and counts it (``overflow``, bus/twin_service.py).
A recording made meanwhile holds every obs (the recorder has its own inbox), also those the
twin never handled, so a replay that fed them all would not give the live outputs. So the twin
says which obs it dropped: :class:`DropLog` keeps them as ranges per section (``[run_id, first
seq, last seq]``, consecutive seqs of one run merge into one range), and each status takes
what came since the last one (``status.drops``, absent when nothing was dropped, so a twin that
never drops publishes what it did before):

``{"ranges": {section: [[run_id, lo, hi], ...]}, "obs": N, "unlisted": U}``

``obs`` is the number of obs listed in the ranges of every status so far (this one included),
``unlisted`` the drops it could not list (a sample that is not an obs with a readable run_id and
seq, or one beyond ``MAX_PENDING`` ranges waiting for a status); ``obs`` + ``unlisted`` is
status' ``rejected.overflow``. A status carries at most ``MAX_PER_STATUS`` ranges; the twin
publishes the next status at once while more wait. The twin holds only the ranges not yet
published (at most ``MAX_PENDING``): bounded memory however long it runs.

Replay (:class:`DropSet`, replay/verb.py) reads every status of the recording, skips exactly the
listed obs, and says how many it skipped and whether the ranges it read add up to the last
``obs`` each twin reported (a status missing from the recording: the replay cannot know which
obs that twin dropped, and says so). Both sides identify an obs the same way, from the key's
section and a scan of the payload's bytes for ``"run_id"`` and ``"seq"`` (:func:`obs_id`), so
what the twin saw and what the recorder wrote are the same bytes, read alike. Two copies of one
obs (a duplicate) of which the twin dropped one: replay skips both (the second copy is a
duplicate the twin rejects anyway, and outputs are unchanged by a rejection).
"""

from __future__ import annotations

import bisect
import json
import re
from typing import Any

MAX_PENDING = 1 << 16  # ranges the twin holds before a status takes them; beyond, unlisted
MAX_PER_STATUS = 4096  # ranges one status carries (4 tree entries each: within its budget)

_SEQ_RE = re.compile(rb'"seq"\s*:\s*(\d+)\s*[,}]')
_RUN_RE = re.compile(rb'"run_id"\s*:\s*"((?:[^"\\]|\\.)*)"')

ObsId = tuple[str, str, int]  # (section, run_id, seq)


def obs_id(key: str, payload: bytes) -> ObsId | None:
    """(section, run_id, seq) of an obs sample on ``<prefix>/<section>/obs``, from the key and
    a scan of the payload's bytes (no JSON decode); None when it is not one."""
    head, sep, kind = key.rpartition("/")
    if not sep or kind != "obs":
        return None
    section = head.rpartition("/")[2]
    m = _SEQ_RE.search(payload)
    r = _RUN_RE.search(payload)
    if m is None or r is None or not section:
        return None
    return section, r.group(1).decode("utf-8", "replace"), int(m.group(1))


class DropLog:
    """The twin's side: the dropped obs not yet reported, as ranges per section."""

    def __init__(self) -> None:
        self._pending: dict[str, list[list[Any]]] = {}  # section -> [[run_id, lo, hi], ...]
        self._n = 0  # ranges pending
        self.listed = 0  # obs in the ranges reported so far
        self.unlisted = 0
        self.dropped = 0  # every drop, listed or not

    def add(self, key: str, payload: bytes) -> None:
        """One sample dropped (call under the lock that guards the inbox)."""
        self.dropped += 1
        got = obs_id(key, payload)
        if got is None:
            self.unlisted += 1
            return
        section, run_id, seq = got
        ranges = self._pending.get(section)
        if ranges:
            last = ranges[-1]
            if last[0] == run_id and last[2] + 1 == seq:
                last[2] = seq
                return
        if self._n >= MAX_PENDING:
            self.unlisted += 1
            return
        self._pending.setdefault(section, []).append([run_id, seq, seq])
        self._n += 1

    @property
    def pending(self) -> int:
        """Ranges waiting for a status."""
        return self._n

    def take(self, max_ranges: int = MAX_PER_STATUS) -> dict[str, Any]:
        """What the next status carries (``{}`` when nothing was ever dropped): up to
        ``max_ranges`` of the pending ranges (taken off), the obs listed so far, the unlisted."""
        if not self.dropped:
            return {}
        out: dict[str, list[list[Any]]] = {}
        room = max_ranges
        for section in list(self._pending):
            if room <= 0:
                break
            ranges = self._pending[section]
            part, rest = ranges[:room], ranges[room:]
            out[section] = part
            room -= len(part)
            self._n -= len(part)
            self.listed += sum(hi - lo + 1 for _run, lo, hi in part)
            if rest:
                self._pending[section] = rest
            else:
                del self._pending[section]
        return {"ranges": out, "obs": self.listed, "unlisted": self.unlisted}


class DropSet:
    """The replay side: every obs the recording's statuses list as dropped."""

    def __init__(self) -> None:
        self._raw: dict[tuple[str, str], list[tuple[int, int]]] = {}
        self._lo: dict[tuple[str, str], list[int]] = {}
        self._hi: dict[tuple[str, str], list[int]] = {}
        self.read = 0  # obs in the ranges read
        self.reported: dict[str, int] = {}  # twin -> the last ``obs`` it reported
        self.unlisted: dict[str, int] = {}  # twin -> the last ``unlisted`` it reported
        self.overflow: dict[str, int] = {}  # twin -> the last ``rejected.overflow`` it reported
        self.skipped = 0  # obs the replay skipped
        self._frozen = False

    def add_status(self, payload: bytes) -> None:
        """A recorded status payload (one without ``drops`` or ``overflow`` costs two
        substring tests)."""
        if b'"drops":' not in payload and b'"overflow":' not in payload:
            return
        try:
            d = json.loads(payload)
            name = str(d.get("section", ""))
            over = d.get("rejected", {}).get("overflow", 0)
            if type(over) is int:
                self.overflow[name] = max(self.overflow.get(name, 0), over)
            drops = d.get("drops", {})
            ranges = drops.get("ranges", {})
            obs = int(drops.get("obs", 0))
            unlisted = int(drops.get("unlisted", 0))
        except (ValueError, KeyError, TypeError, AttributeError):
            return  # a damaged status: the totals then do not add up, and verify says so
        if not isinstance(ranges, dict):
            return
        for section, rs in ranges.items():
            if not isinstance(rs, list):
                continue
            for r in rs:
                if (
                    isinstance(r, list)
                    and len(r) == 3
                    and isinstance(r[0], str)
                    and all(type(x) is int for x in r[1:])
                    and 0 <= r[1] <= r[2]
                ):
                    self._raw.setdefault((section, r[0]), []).append((r[1], r[2]))
                    self.read += r[2] - r[1] + 1
        self.reported[name] = max(self.reported.get(name, 0), obs)
        self.unlisted[name] = max(self.unlisted.get(name, 0), unlisted)
        self._frozen = False

    def _freeze(self) -> None:
        self._lo.clear()
        self._hi.clear()
        for k, rs in self._raw.items():
            rs.sort()
            lo: list[int] = []
            hi: list[int] = []
            for a, b in rs:
                if hi and a <= hi[-1] + 1:
                    hi[-1] = max(hi[-1], b)
                else:
                    lo.append(a)
                    hi.append(b)
            self._lo[k], self._hi[k] = lo, hi
        self._frozen = True

    def __bool__(self) -> bool:
        return bool(self._raw)

    def covers(self, section: str, lo: int, hi: int) -> bool:
        """Whether every seq in [lo, hi] of ``section`` (of one run) is listed as dropped."""
        if not self._frozen:
            self._freeze()
        for (sec, _run), los in self._lo.items():
            if sec != section:
                continue
            i = bisect.bisect_right(los, lo) - 1
            if i >= 0 and self._hi[(sec, _run)][i] >= hi:
                return True
        return False

    def dropped(self, key: str, payload: bytes) -> bool:
        """Whether the live twin dropped this recorded obs (counted in ``skipped``)."""
        if not self._raw:
            return False
        if not self._frozen:
            self._freeze()
        got = obs_id(key, payload)
        if got is None:
            return False
        section, run_id, seq = got
        lo = self._lo.get((section, run_id))
        if lo is None:
            return False
        i = bisect.bisect_right(lo, seq) - 1
        if i >= 0 and seq <= self._hi[(section, run_id)][i]:
            self.skipped += 1
            return True
        return False

    def describe(self) -> list[str]:
        """What the replay says about the drops (nothing for a recording without any)."""
        if not self.reported and not self.overflow:
            return []
        listed = sum(self.reported.values())
        out = [
            f"skipped {self.skipped} obs the live twin dropped at its full inbox "
            f"(status.drops lists {self.read})"
        ]
        over = sum(self.overflow.values())
        unl = sum(self.unlisted.values())
        if over > listed + unl:
            out.append(
                f"the twins' status counts {over} samples dropped at their full inbox, "
                f"{over - listed - unl} of them listed in no recorded status (a twin older "
                "than schema 6, or its status after them not recorded): the replay fed them"
            )
        if self.read != listed:
            out.append(
                f"the twins reported {listed} dropped obs but the recorded statuses list "
                f"{self.read}: a status is missing, the replay fed obs the twin may not have "
                "handled"
            )
        if unl:
            out.append(f"{unl} dropped samples the twin could not list (not obs, or too many)")
        return out

    @property
    def complete(self) -> bool:
        """Every drop the twins reported is listed in the recording."""
        listed = sum(self.reported.values())
        return (
            self.read == listed
            and not sum(self.unlisted.values())
            and sum(self.overflow.values()) <= listed
        )
