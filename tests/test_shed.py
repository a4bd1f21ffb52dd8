"""Overload that degrades (issue 14): shed levels in the core, their record in params (schema
5), the live twin shedding under a burst on real zenoh with a real recorder, and replay of such
a recording byte for byte with the recorded levels."""

from __future__ import annotations

import argparse
import json
import math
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
from hqm_twin.twin.trainer import TrainerConfig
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
    for decision, versions in (("guarded", (3, 7)), ("model", (5, 7))):  # outputs, states
        cfg = TwinConfig(snapshot_s=30.0, decision=decision)
        a = TwinCore(cfg).handle_batch(s)
        b = _run(TwinCore(cfg), s, [0] * len(s))
        assert a == b
        assert not any(b'"shed"' in p for _, p in a)
        assert all(json.loads(p)["v"] in versions for _, p in a)


def test_levels_shed_what_they_say_and_answer_every_obs() -> None:
    s = _samples(4, 60)
    for level in (1, 2, 3, 4):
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
        if level in (3, 4):  # θ held: only θ*(t−1) evaluated, θ never moves from θ₀
            assert all(m.shed == level and m.evaluations == 1 and m.iterations == 0 for m in params)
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


def test_level_4_forecasts_persistence_with_the_last_widths_and_learns_nothing() -> None:
    """Level 4: ŷ(t+H) = y(t) with the widths of the last interval issued (its fallback band
    y (1 ± fallback_rel) if that was one); the forecast's state (scores, expert losses, ACI,
    level, inflow) stays as the last full step left it, and the full step after it runs on."""
    s = _samples(2, 480)
    n_warm = 2 * 400  # past warm-up at H = 60 s (finite band), not at 600 s (fallback)
    cfg = TwinConfig(snapshot_s=0.0, trainer=TrainerConfig(horizons_s=(60, 600)))
    core = TwinCore(cfg)
    out = core.handle_batch(s[:n_warm])
    sec = json.loads(s[0][1])["section"]
    last = [decode(p) for k, p in out if k == key_of(sec, "pred")][-1]
    fs = core.sections[sec].trainer.fc_state
    before = json.dumps(fs.to_dict())
    assert [math.isfinite(hs.HI[fs.t % hs.H]) for hs in fs.hs] == [True, False]
    w_lo = [f - lo for f, lo in zip(last.forecast_total, last.forecast_lo, strict=True)]
    w_hi = [hi - f for f, hi in zip(last.forecast_total, last.forecast_hi, strict=True)]
    assert w_lo[0] > 0 and w_hi[0] > 0  # a real interval to carry on
    out4 = _run(core, s[n_warm : n_warm + 2 * 30], [4] * 60)
    preds = [decode(p) for k, p in out4 if k == key_of(sec, "pred")]
    assert len(preds) == 30
    for p in preds:
        y = p.m + p.n
        assert p.forecast_total == (y, y)  # persistence
        assert p.forecast_hi[0] == pytest.approx(y + w_hi[0])
        assert p.forecast_lo[0] == pytest.approx(max(0.0, y - w_lo[0]))
        assert (p.forecast_lo[1], p.forecast_hi[1]) == pytest.approx((0.5 * y, 1.5 * y))
    d0, d1 = json.loads(before), fs.to_dict()
    for key in ("lev", "lev_w", "ew_a", "ew_b", "ew_w"):
        assert d1[key] == d0[key]  # nothing learnt
    assert d1["t"] == d0["t"] + 30  # the forecast's clock still ticks with the trainer's
    for h0, h1 in zip(d0["hs"], d1["hs"], strict=True):
        assert [h1[x] for x in ("nz", "L", "a_lo", "a_hi")] == [
            h0[x] for x in ("nz", "L", "a_lo", "a_hi")
        ]
    # back at level 0: the full forecast again (not persistence), its band finite at 60 s
    back = [decode(p) for k, p in core.handle_batch(s[n_warm + 60 :]) if k == key_of(sec, "pred")]
    assert len(back) == 50 and all(math.isfinite(p.forecast_hi[0]) for p in back)
    assert any(p.forecast_total != (p.m + p.n,) * 2 for p in back)


def test_recorded_levels_replay_byte_for_byte_also_from_a_snapshot() -> None:
    """Pressure drawn at random per obs; the levels applied (read back from params) replayed
    on a fresh core give the same bytes — and a core restored from a mid-run snapshot too."""
    s = _samples(3, 120)
    rng = np.random.default_rng(3)
    pressure = [int(x) for x in rng.integers(0, 5, len(s))]
    cfg = TwinConfig(snapshot_s=30.0)
    live = _run(TwinCore(cfg), s, pressure)
    applied = _applied(live)
    assert set(applied.values()) == {0, 1, 2, 3, 4}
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
    with pytest.raises(ValueError, match="shed=5"):
        core.handle(k, p, 5)
    assert core.received == 0 and not core.sections  # nothing looked at
    good = b'{"v":5,"type":"params","run_id":"r","section":"s","obs_seq":3,"shed":2}'
    assert shed_of(good) == (("r", "s", 3), 2)
    for bad in (b'"shed":7', b'"shed":true', b'"shed":1.0'):
        assert shed_of(good.replace(b'"shed":2', bad)) is None
    assert shed_of(good.replace(b',"shed":2', b"")) is None  # level 0: nothing recorded


def test_shed_level_from_lag_and_flag() -> None:
    assert [shed_level(x) for x in (0.0, 0.19, 0.2, 0.49, 0.5, 0.99, 1.0, 1.49, 1.5, 30.0)] == [
        0, 0, 1, 1, 2, 2, 3, 3, 4, 4,
    ]  # fmt: skip
    assert parse_shed_lag("off") == (float("inf"),) * 4
    assert parse_shed_lag("0.1,0.2,0.4,0.8") == (0.1, 0.2, 0.4, 0.8)
    for bad in ("0.3,0.2,0.4,0.8", "0.1,0.2,0.4", "0,1,2,3", "a,b,c,d"):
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
            s_twin, cfg, status_interval_s=0.2, shed_lag_s=(0.005, 0.02, 0.05, 0.1)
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
    assert shed["1"] + shed["2"] + shed["3"] + shed["4"] > 0, (
        shed
    )  # it shed (how deep: the wall clock's)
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
