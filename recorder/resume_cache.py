"""What a twin needs to resume from the bus: per section, the latest snapshot (``state``) the
recorder saw and everything recorded for that section since (obs and the twin's outputs).

The recorder serves it on a zenoh queryable, ``hqm/_resume/**``: a ``get`` on
``hqm/_resume/**`` (or ``hqm/_resume/<section>/**``) gets, per section, the state (if any)
then the later messages, as replies on ``hqm/_resume/<section>/<kind>``. A section with no
snapshot yet keeps everything from its start, up to ``max_per_section`` messages (then its
replies say it is ``truncated`` and a twin can only resume it with a gap).
"""

from __future__ import annotations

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
                self._sections[section] = [(kind, payload)]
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
