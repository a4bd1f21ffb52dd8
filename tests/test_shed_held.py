"""Shed level 4 holds the model decision's verdict (twin/core.py): where the twin is sure, the
verdict of the section's last model run since its last snapshot is applied again, and the model
runs only when there is none; a due snapshot waits for the next obs below level 4. Past the
300-s window (so that the twin is sure and the model decision is consulted), with snapshots:
the model runs at most once per section and snapshot period at level 4, the held verdict is
published as the model's, and a core restored from a mid-run snapshot goes on byte for byte
(what ``replay --from`` relies on)."""

from __future__ import annotations

import json

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import Policy, decode, key_of
from hqm_twin.twin.trainer import Trainer

STEPS, WARM, SNAP_S = 760, 420, 60.0


def _samples() -> list[tuple[str, bytes]]:
    cor = make_corridor(2, STEPS, seed=11)
    return [(key_of(c.name, "obs"), c.obs(t, "r-held").encode()) for t in range(STEPS) for c in cor]


def _level(i: int, payload: bytes) -> int:
    # level 0 through the warm-up, then mostly 4 with a level-0 step now and then
    t = json.loads(payload)["t"]
    return 0 if t < WARM or t % 97 == 0 else 4


def test_level_4_holds_the_model_verdict_and_replays_from_a_snapshot(monkeypatch) -> None:
    s = _samples()
    levels = [_level(i, p) for i, (_, p) in enumerate(s)]
    runs: list[int] = []
    real = Trainer.headway_delays

    def counted(self, *a, **kw):  # a spy (labelled): counts the model runs, changes nothing
        runs.append(self.t)
        return real(self, *a, **kw)

    monkeypatch.setattr(Trainer, "headway_delays", counted)
    cfg = TwinConfig(snapshot_s=SNAP_S)
    core = TwinCore(cfg)
    live: list[tuple[str, bytes]] = []
    at4 = 0
    for (k, p), lv in zip(s, levels, strict=True):
        before = len(runs)
        out = core.handle(k, p, lv)
        live += out
        if lv == 4 and t_of(p) >= WARM:
            at4 += len(runs) - before
    held = [
        m
        for k, p in live
        if k.endswith("/policy")
        for m in [decode(p)]
        if isinstance(m, Policy) and m.method == "model" and m.t >= WARM
    ]
    sure4 = [m for m in held if levels[2 * m.t] == 4]
    assert len(sure4) > 50, len(sure4)  # the twin is sure and consults the model at level 4
    # at most one model run per section and snapshot period at level 4 (none held before)
    periods = (STEPS - WARM) / SNAP_S + 2
    assert at4 <= 2 * periods, (at4, len(sure4))
    # at level 4 a due snapshot waits for the section's next obs below 4 (one every 97 steps
    # here, well within the 4 periods it may wait): every state past the warm-up is written
    # at a level-0 obs, and still at most one per period
    late = [t_of(p) for k, p in live if k.endswith("/state") and t_of(p) > WARM + SNAP_S]
    assert late and all(levels[2 * t] == 0 for t in late), late
    assert len(late) <= 2 * periods
    # the same stream and levels again: byte for byte
    assert _replay(TwinCore(cfg), s, levels) == live
    # from a snapshot taken past the warm-up: the rest of that section's stream, byte for byte
    sec = json.loads(s[0][1])["section"]
    state = next(p for k, p in live if k == key_of(sec, "state") and json.loads(p)["t"] > WARM + 30)
    snap_t = json.loads(state)["t"]
    again_core = TwinCore(cfg)
    again_core.restore(state)
    rest = [
        (x, lv)
        for x, lv in zip(s, levels, strict=True)
        if json.loads(x[1])["section"] == sec and t_of(x[1]) > snap_t
    ]
    again = _replay(again_core, [x for x, _ in rest], [lv for _, lv in rest])
    after = [(k, p) for k, p in live if k.split("/")[1] == sec and t_of(p) > snap_t]
    assert again == after
    assert any(k.endswith("/policy") and b'"method":"model"' in p for k, p in again)


def t_of(payload: bytes) -> int:
    return int(json.loads(payload).get("t", -1))


def _replay(core: TwinCore, samples, levels) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    for (k, p), lv in zip(samples, levels, strict=True):
        out += core.handle(k, p, lv)
    return out
