"""Overload that degrades (issue 14): shed levels in the core, their record in params (schema
5), the live twin shedding under a burst on real zenoh with a real recorder, and replay of such
a recording byte for byte with the recorded levels."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService, parse_shed_lag, shed_level
from hqm_twin.publishers.synthetic import make_corridor, publish_corridor
from hqm_twin.recorder.service import Recorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.resume import Catchup
from hqm_twin.replay.shed import shed_of
from hqm_twin.replay.verb import obs_source, verify, verify_from
from hqm_twin.twin.core import TwinConfig, TwinCore, drive
from hqm_twin.twin.messages import Params, Status, decode, key_of
from zenoh_util import Collector, loopback_pair, wait_matching, wait_until


def _samples(sections: int, steps: int, seed: int = 5) -> list[tuple[str, bytes]]:
    cor = make_corridor(sections, steps, seed)
    return [(key_of(c.name, "obs"), c.obs(t, "r-shed").encode()) for t in range(steps) for c in cor]


def _run(core: TwinCore, samples, levels) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    for (k, p), lv in zip(samples, levels, strict=True):
        out += core.handle(k, p, lv)
    return out


def _applied(outputs: list[tuple[str, bytes]]) -> dict[tuple[str, int], int]:
    got = {}
    for k, p in outputs:
        if k.endswith("/params"):
            m = decode(p)
            assert isinstance(m, Params)
            got[(m.section, m.obs_seq)] = m.shed
    return got


def test_level_0_is_the_stream_of_today() -> None:
    """shed=0 (the default) gives the same bytes as a call without it, and no v5 field."""
    s = _samples(3, 80)
    a = TwinCore(TwinConfig(snapshot_s=30.0)).handle_batch(s)
    b = _run(TwinCore(TwinConfig(snapshot_s=30.0)), s, [0] * len(s))
    assert a == b
    assert not any(b'"shed"' in p for _, p in a)
    assert all(json.loads(p)["v"] in (3, 4) for _, p in a)  # outputs 3, states 4


def test_levels_shed_what_they_say_and_answer_every_obs() -> None:
    s = _samples(4, 60)
    for level in (1, 2, 3):
        core = TwinCore(TwinConfig(snapshot_s=0.0))
        out = _run(core, s, [level] * len(s))
        params = [decode(p) for k, p in out if k.endswith("/params")]
        assert sum(k.endswith("/pred") for k, _ in out) == len(s) == len(params)
        assert sum(k.endswith("/policy") for k, _ in out) == len(s)
        assert all(isinstance(m, Params) and m.v == 5 for m in params)
        assert sum(core.shed_counts.values()) == len(s)
        if level == 1:
            assert all(m.shed == 1 and m.iterations <= 1 for m in params)
            assert any(m.evaluations == 1 + core.cfg.trainer.candidates for m in params)
        if level == 3:  # θ held: only θ*(t−1) evaluated, θ never moves from θ₀
            assert all(m.shed == 3 and m.evaluations == 1 and m.iterations == 0 for m in params)
            assert len({(m.section, m.rho, m.F_veh_per_h, m.gamma) for m in params}) == 4
        if level == 2:  # quiet sections held, each searches at least every 4th of its steps
            assert {m.shed for m in params} == {1, 2}
            by_sec: dict[str, list[int]] = {}
            for m in params:
                by_sec.setdefault(m.section, []).append(m.shed)
            for levels in by_sec.values():
                run = 0
                for lv in levels:
                    run = run + 1 if lv == 2 else 0
                    assert run < 4


def test_recorded_levels_replay_byte_for_byte_also_from_a_snapshot() -> None:
    """Pressure drawn at random per obs; the levels applied (read back from params) replayed
    on a fresh core give the same bytes — and a core restored from a mid-run snapshot too."""
    s = _samples(3, 120)
    rng = np.random.default_rng(3)
    pressure = [int(x) for x in rng.integers(0, 4, len(s))]
    cfg = TwinConfig(snapshot_s=30.0)
    live = _run(TwinCore(cfg), s, pressure)
    applied = _applied(live)
    assert set(applied.values()) == {0, 1, 2, 3}
    seqs = [json.loads(p)["seq"] for _, p in s]
    secs = [json.loads(p)["section"] for _, p in s]
    levels = [applied[(sec, q)] for sec, q in zip(secs, seqs, strict=True)]
    assert _run(TwinCore(cfg), s, levels) == live
    # the levels matter: the same obs without them give other bytes
    assert TwinCore(cfg).handle_batch(s) != live
    # from the first snapshot of a section: the rest of its stream, byte for byte
    sec = secs[0]
    state = next(p for k, p in live if k == key_of(sec, "state"))
    snap_t = json.loads(state)["t"]
    core = TwinCore(cfg)
    core.restore(state)
    rest = [(i, x) for i, x in enumerate(s) if secs[i] == sec and seqs[i] > snap_t]
    again = _run(core, [x for _, x in rest], [levels[i] for i, _ in rest])
    after = [
        (k, p) for k, p in live if k.split("/")[1] == sec and json.loads(p).get("t", -1) > snap_t
    ]
    assert again == after


def test_a_level_out_of_range_is_the_callers_error_and_a_bad_record_feeds_none() -> None:
    core = TwinCore(TwinConfig())
    k, p = _samples(1, 1)[0]
    with pytest.raises(ValueError, match="shed=4"):
        core.handle(k, p, 4)
    assert core.received == 0 and not core.sections  # nothing looked at
    good = b'{"v":5,"type":"params","run_id":"r","section":"s","obs_seq":3,"shed":2}'
    assert shed_of(good) == (("r", "s", 3), 2)
    for bad in (b'"shed":7', b'"shed":true', b'"shed":1.0'):
        assert shed_of(good.replace(b'"shed":2', bad)) is None
    assert shed_of(good.replace(b',"shed":2', b"")) is None  # level 0: nothing recorded


def test_shed_level_from_lag_and_flag() -> None:
    assert [shed_level(x) for x in (0.0, 0.19, 0.2, 0.49, 0.5, 0.99, 1.0, 30.0)] == [
        0, 0, 1, 1, 2, 2, 3, 3,
    ]  # fmt: skip
    assert parse_shed_lag("off") == (float("inf"),) * 3
    assert parse_shed_lag("0.1,0.2,0.4") == (0.1, 0.2, 0.4)
    for bad in ("0.3,0.2,0.4", "0.1,0.2", "0,1,2", "a,b,c"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_shed_lag(bad)


def test_live_twin_sheds_under_a_burst_and_the_recording_verifies(tmp_path: Path) -> None:
    """A burst far beyond real time (the corridor at full speed, paced only by the flow
    window) into a live twin whose lag bounds are low: it sheds at every level, answers every
    obs, says so in status and its summary, and the recording verifies byte for byte."""
    sections, steps = 24, 70
    listen, connect = loopback_pair()
    mcap = tmp_path / "shed.mcap"
    with (
        zenoh.open(bus.make_config(listen)) as s_rec,
        zenoh.open(bus.make_config(connect)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_pub,
    ):
        rec = Recorder(s_rec, mcap).start()
        status = Collector(s_pub, "hqm/_twin/status")
        probe = Collector(s_pub, "hqm-probe/pub")
        wait_matching(s_twin.declare_publisher("hqm-probe/pub"))
        probe.close()
        cfg = TwinConfig(snapshot_s=20.0)
        svc = TwinService(
            s_twin, cfg, status_interval_s=0.2, shed_lag_s=(0.005, 0.02, 0.05)
        ).start()
        assert status.wait(lambda x: len(x) > 0, timeout=30)
        cor = make_corridor(sections, steps, 9)
        publish_corridor(s_pub, cor, run_id="burst", realtime=None)
        n = sections * steps
        want = {key_of(c.name, "policy"): steps for c in cor}
        assert rec.wait_for(want, timeout=60)
        summary = svc.stop()
        # the last status (at stop) counts every obs trained, per level
        assert status.wait(lambda x: sum(decode(x[-1][1]).load["shed"].values()) == n, 10)
        rec.stop()
        last = decode(status.of("/status")[-1])
        status.close()
    assert summary["accepted"] == n and summary["dropped"] == 0
    shed = summary["load"]["shed"]
    assert sum(shed.values()) == n
    assert shed["1"] + shed["2"] + shed["3"] > 0, shed  # it shed (how deep: the wall clock's)
    assert summary["load"]["lag_max_s"] >= 0.05
    assert isinstance(last, Status) and last.v == 5 and last.load["shed"] == shed
    r = open_recording(mcap)
    preds = sum(1 for m in r.messages() if m.kind == "pred")
    obs = sum(1 for m in r.messages() if m.kind == "obs")
    assert preds == obs == n  # every obs answered
    res = verify(mcap)
    assert res.identical, res.difference and res.difference.describe()
    assert res.compared >= 3 * n
    # the recorded levels are what makes it verify: without them, another stream
    core, plain = TwinCore(cfg), []
    drive(core, obs_source(r), lambda k, p: plain.append(p))
    recorded = [m.data for m in r.messages() if m.kind in ("pred", "params", "policy", "state")]
    assert sorted(plain) != sorted(recorded)
    # and from a snapshot on (--verify --from)
    fr = verify_from(mcap, 40)
    assert fr.identical, fr.difference and fr.difference.describe()
    assert fr.compared > 0
    # --resume from it: catch-up re-handles the obs after the last snapshots with the levels
    # the dead twin recorded, so every recomputed output is the recorded one
    catch = Catchup(mcap, settle_s=0.1, timeout_s=5.0)
    with zenoh.open(bus.make_config(loopback_pair()[0])) as s_again:
        again = TwinService(s_again, cfg).start(catch)
        assert wait_until(lambda: catch.report.published + catch.report.already_recorded, 30)
        again.stop()
    rep = catch.report
    assert rep.replayed_obs > 0 and rep.already_recorded >= 3 * rep.replayed_obs
    assert rep.mismatched == 0 and rep.published == 0, rep.describe()
