"""What a twin needs to resume from the bus: per section, the latest snapshot (``state``) the
recorder saw and everything recorded for that section since (obs and the twin's outputs).

The recorder serves it on a zenoh queryable, ``hqm/_resume/**``: a ``get`` on
``hqm/_resume/**`` (or ``hqm/_resume/<section>/**``) gets, per section, the state (if any)
then the later messages, as replies on ``hqm/_resume/<section>/<kind>``. A section with no
snapshot yet keeps everything from its start, up to ``max_per_section`` messages (then its
replies say it is ``truncated`` and a twin can only resume it with a gap).

A snapshot does not empty the section's list blindly: the twin publishes its ``state`` after it
handled the obs at ``obs_seq``, but the publisher sends the next obs to the recorder directly,
so a twin that lags (a batch, a loaded machine) lets obs ``obs_seq + 1 ...`` reach the recorder
*before* the snapshot that precedes them. Those obs (and any output numbered from the
snapshot's ``out_seq`` on) are after the snapshot and are kept behind it; dropping them made a
resumed twin skip an obs without noticing, and publish the next step's outputs under the
dropped step's seq numbers (two different payloads under one (topic, seq)).
"""

from __future__ import annotations

import json
import threading
from typing import Any

from hqm_twin.twin.messages import parse_key

RESUME_KEY = "_resume"
KINDS = ("state", "obs", "pred", "params", "policy", "control")


class ResumeCache:
    def __init__(self, prefix: str = "hqm", max_per_section: int = 50_000) -> None:
        self.prefix = prefix
        self.max_per_section = max_per_section
        self._sections: dict[str, list[tuple[str, bytes]]] = {}
        self._truncated: set[str] = set()
        self._lock = threading.Lock()
        self.queries = 0

    def observe(self, key: str, payload: bytes) -> None:
        parsed = parse_key(key, self.prefix)
        if parsed is None or parsed[1] not in KINDS:
            return
        section, kind = parsed
        with self._lock:
            if kind == "state":
                old = self._sections.get(section, [])
                self._sections[section] = [(kind, payload), *_after(old, payload)]
                self._truncated.discard(section)
                return
            msgs = self._sections.setdefault(section, [])
            if len(msgs) >= self.max_per_section:
                self._truncated.add(section)
                del msgs[1 if msgs and msgs[0][0] == "state" else 0]
            msgs.append((kind, payload))

    def key_expr(self) -> str:
        return f"{self.prefix}/{RESUME_KEY}/**"

    def answer(self, query: Any) -> None:
        """The queryable's callback: every matching section's state and what came after."""
        import zenoh

        self.queries += 1
        want = zenoh.KeyExpr(str(query.key_expr))
        with self._lock:
            items = [(s, list(m)) for s, m in self._sections.items()]
            truncated = set(self._truncated)
        for section, msgs in items:
            base = f"{self.prefix}/{RESUME_KEY}/{section}"
            if not want.intersects(zenoh.KeyExpr(f"{base}/x")):
                continue
            if section in truncated:
                query.reply(f"{base}/truncated", b"")
            for kind, payload in msgs:
                query.reply(f"{base}/{kind}", payload)


def _ident(payload: bytes) -> tuple[str, int] | None:
    """(run_id, seq) of a message, or None when it has none (not one of ours)."""
    try:
        d = json.loads(payload)
        run_id, seq = d["run_id"], d["seq"]
    except (ValueError, KeyError, TypeError):
        return None
    if not isinstance(run_id, str) or not isinstance(seq, int) or isinstance(seq, bool):
        return None
    return run_id, seq


def _after(msgs: list[tuple[str, bytes]], state: bytes) -> list[tuple[str, bytes]]:
    """The messages of ``msgs`` (what was cached before ``state`` arrived) that come after the
    snapshot: its run's obs past ``obs_seq`` and outputs from ``out_seq`` on, in arrival order.
    A snapshot that does not parse keeps nothing (the twin refuses it anyway)."""
    try:
        d = json.loads(state)
        run_id, obs_seq, out_seq = d["run_id"], int(d["obs_seq"]), int(d["out_seq"])
    except (ValueError, KeyError, TypeError):
        return []
    keep = []
    for kind, payload in msgs:
        if kind == "state":
            continue
        ident = _ident(payload)
        if ident is None or ident[0] != run_id:
            continue
        if ident[1] > obs_seq if kind == "obs" else ident[1] >= out_seq:
            keep.append((kind, payload))
    return keep
