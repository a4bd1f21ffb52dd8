"""Snapshots (``state`` messages): a core restored from any snapshot goes on byte for byte."""

from __future__ import annotations

import base64
import json
import zlib
from dataclasses import replace

import numpy as np
import pytest
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import PHASE_STEPS, TwinConfig, TwinCore
from hqm_twin.twin.forecast import ForecastState
from hqm_twin.twin.messages import State, decode, key_of
from hqm_twin.twin.snapshot import SnapshotError, config_digest
from hqm_twin.twin.trainer import TrainerConfig

forecast_state_from = ForecastState.from_dict

STEPS = 700


def _stream(n_sections: int = 2, steps: int = STEPS, *, jump_at: int | None = None):
    cor = make_corridor(n_sections, steps, 5)
    out = []
    for t in range(steps):
        tt = t if jump_at is None or t < jump_at else t + 400  # a gap > max_gap_s: reanchor
        for s in cor:
            o = s.obs(t, "r1")
            out.append((key_of(s.name, "obs"), replace(o, t=tt).encode()))
    return out


def _run(core: TwinCore, stream):
    out = []
    for k, p in stream:
        out.extend(core.handle(k, p))
    return out


CONFIGS = {
    "default": TwinConfig(),
    "J1-paper-exact": TwinConfig(trainer=TrainerConfig.paper(), snapshot_s=120.0),
    "J1-fast-close-loop": TwinConfig(
        trainer=TrainerConfig(objective="J1", window_s=300.0), close_loop=True, snapshot_s=45.0
    ),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_resume_from_every_snapshot_is_byte_identical(name: str) -> None:
    cfg = CONFIGS[name]
    stream = _stream(jump_at=500 if name == "default" else None)
    ref = _run(TwinCore(cfg), stream)
    states = [(k, p) for k, p in ref if k.endswith("/state")]
    assert states, "no snapshots"
    step = cfg.snapshot_s
    by_section: dict[str, list[State]] = {}
    for _, p in states:
        s = decode(p)
        assert isinstance(s, State)
        by_section.setdefault(s.section, []).append(s)
    for sec, ss in by_section.items():  # one per snapshot_s of simulated time (its phase)
        off = step * (zlib.crc32(sec.encode()) % PHASE_STEPS) / PHASE_STEPS
        periods = [int((s.t * s.dt_s - off) // step) for s in ss]
        assert periods == sorted(set(periods)) and len(ss) >= 2, sec
    n_snap = min(len(v) for v in by_section.values())
    for i in range(n_snap):
        core = TwinCore(cfg)
        t_of = {}
        for sec, ss in by_section.items():
            core.restore(ss[i].encode())
            t_of[sec] = ss[i].t
        tail_in = [(k, p) for k, p in stream if decode(p).t > t_of[decode(p).section]]
        got = _run(core, tail_in)
        want = [(k, p) for k, p in ref if decode(p).t > t_of[decode(p).section]]
        assert got == want, f"{name}: resumed from snapshot #{i}"


@pytest.mark.parametrize("v", [4, 7])
def test_state_floats_round_trip_exactly(v: int) -> None:
    core = TwinCore()
    core.write_states_as(v)
    out = _run(core, _stream(1, 200))
    p = next(p for k, p in out if k.endswith("/state"))
    s = decode(p)
    assert s.v == v and s.encode() == p
    tr = TwinCore()
    tr.write_states_as(v)
    tr.restore(p)
    st = tr.sections[s.section]
    c4 = TwinCore()  # the same state written at 4 (JSON numbers)
    c4.write_states_as(4)
    p4 = next(p for k, p in _run(c4, _stream(1, 200)) if k.endswith("/state"))
    s4 = decode(p4)
    assert s4.v == 4 and s4.t == s.t
    for name, vals in s.ring.items():
        back = json.loads(p)["ring"][name]
        if v == 4:  # JSON numbers, Python's repr
            assert np.array_equal(np.array(back), np.array(vals))
            assert all(float(repr(x)) == x for x in vals)
        else:  # base64 of little-endian float64: the same doubles, bit for bit
            assert isinstance(back, str) and back == vals
            got = np.frombuffer(base64.b64decode(back), dtype="<f8")
            want = np.array(s4.ring[name], dtype=np.float64)
            assert 0 < len(got) and got.tobytes() == want.tobytes()
    # restoring and snapshotting again is the identity (but for the seq: the next snapshot's)
    assert st.snap_seq == s.seq + 1
    assert replace(tr.snapshot(st), seq=s.seq).encode() == p


def test_snapshot_of_another_config_or_version_is_refused() -> None:
    out = _run(TwinCore(), _stream(1, 200))
    p = next(p for k, p in out if k.endswith("/state"))
    with pytest.raises(SnapshotError, match="another twin config"):
        TwinCore(TwinConfig(seed=2)).restore(p)
    with pytest.raises(SnapshotError, match="another twin config"):
        TwinCore(TwinConfig(trainer=TrainerConfig(candidates=3))).restore(p)
    d = json.loads(p)
    d["v"] = 99
    with pytest.raises(SnapshotError, match="unknown version"):
        TwinCore().restore(json.dumps(d).encode())
    d["v"] = 1  # a state of version 1 never existed
    with pytest.raises(SnapshotError, match="unknown version 1 of state"):
        TwinCore().restore(json.dumps(d).encode())


def test_old_stored_configs_have_snapshots_off() -> None:
    d = TwinConfig().to_dict()
    assert d["snapshot_s"] == 60.0
    del d["snapshot_s"]
    assert TwinConfig.from_dict(d).snapshot_s == 0.0
    out = _run(TwinCore(TwinConfig.from_dict(d)), _stream(1, 200))
    assert not [k for k, _ in out if k.endswith("/state")]


def test_snapshot_carries_the_forecast_state() -> None:
    """hqm_ewa: the forecast's EWMAs, rings, ACI levels and sorted score ring are state (its
    future pred payloads depend on them): a snapshot holds them as ForecastState.to_dict()."""
    core = TwinCore()
    out = _run(core, _stream(1, 1000))  # 300-s scores from issues ≥ 599 on: resolved from 899
    p = [p for k, p in out if k.endswith("/state")][-1]
    s = decode(p)
    assert isinstance(s, State)
    st = core.sections[s.section]
    fd = s.forecast
    assert [h["H"] for h in fd["hs"]] == list(st.trainer.H)
    # schema 7: the filled part of each score ring (base64 of float64), its length, no
    # sorted copy
    assert s.v == 7 and all(
        0 < len(base64.b64decode(h["Z"])) == 8 * min(h["nz"], 7200) for h in fd["hs"]
    )
    assert all(h["window"] == 7200 and "ZS" not in h for h in fd["hs"])
    back = TwinCore()
    back.restore(p)
    fc = back.sections[s.section].trainer.fc_state
    assert fc.to_dict(compact=True, b64=True) == fd
    # schema 4 (a twin replaying a recording of them): JSON numbers, the same state
    assert forecast_state_from(fc.to_dict(compact=True)).to_dict(True, True) == fd
    # the sorted copy it rebuilt is the live one, bit for bit (and so is the whole ring):
    # a snapshot of the live section now, restored, against the live section
    now = TwinCore()
    fc = now.restore(core.snapshot(st).encode()).trainer.fc_state
    live = st.trainer.fc_state
    for a, b in zip(fc.hs, live.hs, strict=True):
        assert a.ZS.tobytes() == b.ZS.tobytes() and a.Z.tobytes() == b.Z.tobytes()
    assert fc.to_dict() == live.to_dict()  # the full encoding (schemas before 4) too
    d = json.loads(p)
    d["forecast"] = {}
    with pytest.raises(SnapshotError, match="no forecast state"):
        TwinCore().restore(json.dumps(d).encode())


def test_hold_mean_snapshots_resume_too() -> None:
    """A config stored before forecast_method (hold_mean, v1 outputs): no forecast state to
    carry; resume is byte-identical all the same."""
    d = TwinConfig().to_dict()
    del d["trainer"]["forecast_method"]
    cfg = TwinConfig.from_dict({**d, "snapshot_s": 60.0})
    assert cfg.trainer.forecast_method == "hold_mean"
    stream = _stream(1, 300)
    ref = _run(TwinCore(cfg), stream)
    p = [p for k, p in ref if k.endswith("/state")][1]
    s = decode(p)
    # schema 7 (base64 arrays); replaying a recording of older states writes them at the
    # version of the twin's other outputs (3 with the guarded decision), at least 2
    assert isinstance(s, State) and s.forecast == {} and s.v == 7
    old = TwinCore(cfg)
    old.write_states_as(3)
    p_old = [p for k, p in _run(old, stream) if k.endswith("/state")][1]
    assert decode(p_old).v == max(2, old.out_version) and decode(p_old).t == s.t
    core = TwinCore(cfg)
    core.restore(p)
    tail = [(k, q) for k, q in stream if decode(q).t > s.t]
    assert _run(core, tail) == [(k, q) for k, q in ref if decode(q).t > s.t]


def test_a_state_of_schema_3_still_restores_into_a_schema_4_twin() -> None:
    """An older (full) state, sorted copy of the score rings included, restores into this
    build; from there on the outputs are those of the twin that wrote it and never stopped —
    its states too, in the form it wrote them (a core writes its states as the snapshot it
    was restored from; every other output is also this build's own)."""
    stream = _stream(1, 300)
    cfg = TwinConfig(decision="guarded")  # a schema-3 twin's (the model decision is new in 5)
    ref = _run(TwinCore(cfg), stream)
    old = TwinCore(cfg)
    old.write_states_as(3)
    old_out = _run(old, stream)
    p3 = [p for k, p in old_out if k.endswith("/state")][1]
    s3 = decode(p3)
    assert s3.v == 3 and all("ZS" in h for h in s3.forecast["hs"])
    core = TwinCore(cfg)
    core.restore(p3)
    tail = [(k, q) for k, q in stream if decode(q).t > s3.t]
    got = _run(core, tail)
    want = [(k, q) for k, q in old_out if decode(q).t > s3.t]
    assert got == want and any(k.endswith("/state") for k, _ in got)
    assert all(decode(q).v == 3 for k, q in got if k.endswith("/state"))
    outputs = [(k, q) for k, q in ref if not k.endswith("/state") and decode(q).t > s3.t]
    assert [(k, q) for k, q in got if not k.endswith("/state")] == outputs


def test_a_config_stored_before_a_key_existed_keeps_its_digest() -> None:
    """A recording made before ``T_free_band`` existed stores a trainer config without it;
    read back, the key gets its "absent" value (off), to_dict() now names it — but the states
    of that recording carry the digest its live twin computed of the dict as stored, and a
    replay must give that digest, not one of the dict with the key filled in."""
    cfg = TwinConfig(trainer=TrainerConfig(T_free_band=0.0))
    old = cfg.to_dict()
    del old["trainer"]["T_free_band"]  # what a build before the key wrote
    live_digest = config_digest(old)
    assert live_digest != cfg.digest()  # the key changes the dict's digest...
    back = TwinConfig.from_dict(json.loads(json.dumps(old)))
    assert back == cfg and back.to_dict()["trainer"]["T_free_band"] == 0.0
    assert back.digest() == live_digest  # ...but not the one of the stored config
    out = _run(TwinCore(back), _stream(1, 200))
    states = [decode(p) for k, p in out if k.endswith("/state")]
    assert states and all(s.config_sha256 == live_digest for s in states)
    # a config built in code (or changed by --set) has the digest of its own to_dict()
    assert TwinConfig(trainer=TrainerConfig(T_free_band=0.0)).digest() == cfg.digest()
