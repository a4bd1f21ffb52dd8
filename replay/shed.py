"""The shed levels a recording holds (``params.shed``, schema 5), fed back to a core.

A live twin under overload sheds work per obs (bus/twin_service.py) and records the level it
applied in the obs' params. Whatever re-handles recorded obs and must give the recorded outputs
byte for byte (``hqm replay --verify``, ``--verify --from``, ``hqm twin --resume`` catch-up)
hands each obs its recorded level; an obs without one (level 0, or never answered) gets 0.
"""

from __future__ import annotations

import json

from hqm_twin.twin.core import TwinCore
from hqm_twin.twin.trainer import SHED_LEVELS

Levels = dict[tuple[str, str, int], int]  # (run_id, section, obs seq) -> shed level


def shed_of(params: bytes) -> tuple[tuple[str, str, int], int] | None:
    """(run_id, section, obs_seq) -> the shed level of a recorded params, None at level 0."""
    if b'"shed":' not in params:
        return None
    try:
        d = json.loads(params)
        level = d["shed"]
        key = (d["run_id"], d["section"], int(d["obs_seq"]))
    except (ValueError, KeyError, TypeError):
        return None
    # a level no twin writes (a damaged file): none fed back, so the replay differs and says so
    return (key, level) if level in SHED_LEVELS and type(level) is int else None


class ShedFeed:
    """The core as replay drives it, with the recorded shed level of each obs (absent: 0)."""

    def __init__(self, core: TwinCore, levels: Levels) -> None:
        self.core = core
        self.levels = levels

    def handle(self, key: str, payload: bytes) -> list[tuple[str, bytes]]:
        return self.core.handle(key, payload, obs_level(self.levels, payload))


def obs_level(levels: Levels, payload: bytes) -> int:
    """The recorded level of an obs payload (0 when none is recorded or it does not parse)."""
    if not levels:
        return 0
    try:
        d = json.loads(payload)
        return levels.get((d["run_id"], d["section"], d["seq"]), 0)
    except (ValueError, KeyError, TypeError):
        return 0  # the core rejects what it cannot read, and counts it
