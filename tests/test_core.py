"""TwinCore stream rules: every rejection reason and event of the core's table, isolation of
rejected samples, restarts, gaps, determinism and the published messages."""

from __future__ import annotations

import itertools
import json
import math
import zlib
from dataclasses import replace

import numpy as np
import pytest
from core_data import hqm_series
from hqm_twin.twin.core import PHASE_STEPS, TwinConfig, TwinCore, section_rng
from hqm_twin.twin.messages import Obs, Params, Policy, Pred, Status, decode, json_schema
from hqm_twin.twin.trainer import Trainer, TrainerConfig
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

N = 400
SERIES = hqm_series(N, seed=11)
BASE = {"v_free_kmh": 100.0, "L_m": 860.0, "l": 10, "dt_s": 1.0}


def obs(
    i: int,
    *,
    seq: int | None = None,
    t: int | None = None,
    run_id: str = "r1",
    section: str = "s1",
    **over,
) -> Obs:
    a, b, m, n = (x[i % N] for x in SERIES)
    d = dict(BASE, a=int(a), b=int(b), m=int(m), n=int(n))
    d.update(over)
    return Obs(
        run_id=run_id, section=section, seq=i if seq is None else seq, t=i if t is None else t, **d
    )


def key(section: str = "s1", kind: str = "obs") -> str:
    return f"hqm/{section}/{kind}"


def clean_stream(n: int = N, **kw) -> list[tuple[str, bytes]]:
    return [(key(kw.get("section", "s1")), obs(i, **kw).encode()) for i in range(n)]


def feed(core: TwinCore, stream) -> list[tuple[str, bytes]]:
    out = []
    for k, p in stream:
        out.extend(core.handle(k, p))
    return out


@pytest.fixture(scope="module")
def clean_out() -> list[tuple[str, bytes]]:
    return feed(TwinCore(), clean_stream())


def no_state(out):
    """The outputs without the snapshots (``state``, every snapshot_s; tested on their own)."""
    return [(k, p) for k, p in out if not k.endswith("/state")]


def decoded(out, kind: str):
    return [decode(p) for k, p in out if k.endswith("/" + kind)]


# ----------------------------------------------------------------------------- outputs


def test_outputs_of_a_clean_stream(clean_out) -> None:
    # one per snapshot_s = 60 s, not at t = 0, at the section's own phase of the period
    states = decoded(clean_out, "state")
    off = 60.0 * (zlib.crc32(b"s1") % PHASE_STEPS) / PHASE_STEPS
    assert 0 < off < 60  # (a phase of 0 would look like the boundary's)
    assert [s.t for s in states] == [t for t in range(1, N) if 0 <= (t - off) % 60 < 1]
    assert [s.t for s in states] == [math.ceil(off) + 60 * k for k in range(len(states))]
    assert len(clean_out) == 3 * N + len(states)
    preds, params, pols = (
        decoded(clean_out, "pred"),
        decoded(clean_out, "params"),
        decoded(clean_out, "policy"),
    )
    assert len(preds) == len(params) == len(pols) == N
    for i, (pr, pa, po) in enumerate(zip(preds, params, pols, strict=True)):
        assert isinstance(pr, Pred) and isinstance(pa, Params) and isinstance(po, Policy)
        assert pr.seq == pa.seq == po.seq == i  # the twin's own seq
        assert pr.obs_seq == pa.obs_seq == po.obs_seq == i
        assert pr.t == i and pr.run_id == "r1" and pr.section == "s1"
        tot = pr.m + pr.n
        if tot:
            assert pr.error == pytest.approx(abs(pr.m_hat + pr.n_hat - tot) / tot)
        else:
            assert pr.error is None
        assert pa.T_steps == round(pa.T_s) and (pa.objective, pa.mode) == ("J2", "fast")
        assert po.finite and po.delta_star_s == pytest.approx(
            (10 / pa.gamma) / (pa.F_veh_per_h - po.b_veh_per_h) * 3600
        )
    for k, p in clean_out:
        kind = k.split("/")[2]
        Draft202012Validator(json_schema(kind)).validate(json.loads(p))


def test_same_stream_same_bytes_other_seed_differs(clean_out) -> None:
    assert feed(TwinCore(), clean_stream()) == clean_out
    other = feed(TwinCore(TwinConfig(seed=2)), clean_stream())
    assert decoded(other, "params") != decoded(clean_out, "params")


def test_core_equals_a_bare_trainer() -> None:
    # The core is the trainer plus framing: its params are the trainer's theta path.
    core = TwinCore()
    out = feed(core, clean_stream(200))
    tr = Trainer(TrainerConfig(), section_rng(1, "s1", "r1"), l=10)
    a, b, m, n = SERIES
    free_T = BASE["L_m"] / (BASE["v_free_kmh"] / 3.6)  # the obs' L/v_free (T_free_band)
    for i, pa in enumerate(decoded(out, "params")):
        r = tr.update(float(a[i]), int(b[i]), float(m[i]), float(n[i]), free_T)
        assert (pa.T_s, pa.rho, pa.F_veh_per_h, pa.gamma) == r.theta.as_tuple()


def test_sections_are_independent() -> None:
    s1 = clean_stream(150, section="s1")
    s2 = clean_stream(150, section="s2")
    mixed = [x for pair in zip(s1, s2, strict=True) for x in pair]
    out = feed(TwinCore(), mixed)
    assert [x for x in out if "/s1/" in x[0]] == feed(TwinCore(), s1)
    assert [x for x in out if "/s2/" in x[0]] == feed(TwinCore(), s2)


def test_close_loop_publishes_control() -> None:
    # the first build's decision: control carries the closed form (schema 2, no decision)
    out = feed(TwinCore(TwinConfig(close_loop=True, decision="closed_form")), clean_stream(20))
    ctl = [decode(p) for k, p in out if k == "hqm/s1/control"]
    pol = decoded(out, "policy")
    assert len(ctl) == 20
    assert [c.headway_s for c in ctl] == [p.delta_star_s for p in pol]
    assert all(c.source == "twin" for c in ctl)
    assert all(p.applied_s is None and p.encode().startswith(b'{"v":2,') for p in pol)


def test_guarded_close_loop_keeps_zero_while_unsure_and_says_why() -> None:
    # the guarded decision: 20 s of θ is a warm-up, so Δ = 0 applied, Δ* published beside it
    out = feed(TwinCore(TwinConfig(close_loop=True, decision="guarded")), clean_stream(20))
    ctl = [decode(p) for k, p in out if k == "hqm/s1/control"]
    pol = decoded(out, "policy")
    assert len(ctl) == len(pol) == 20
    assert [c.headway_s for c in ctl] == [p.applied_s for p in pol] == [0.0] * 20
    assert all(p.decision in ("warm_up", "F_le_b") and p.decision_reason for p in pol)
    assert any(p.delta_star_s is not None for p in pol)
    assert all(p.encode().startswith(b'{"v":3,') for p in pol)
    assert [decode(p.encode()) for p in pol] == pol  # v3 round trip


def test_default_decision_is_the_model_and_keeps_zero_while_unsure() -> None:
    # the default: the model decision, v5 policy; 20 s of θ is a warm-up, so Δ = 0 applied
    out = feed(TwinCore(TwinConfig(close_loop=True)), clean_stream(20))
    ctl = [decode(p) for k, p in out if k == "hqm/s1/control"]
    pol = decoded(out, "policy")
    assert TwinConfig().decision == "model" and len(ctl) == len(pol) == 20
    assert [c.headway_s for c in ctl] == [p.applied_s for p in pol] == [0.0] * 20
    # unsure: the model is not consulted (no model fields), the reason says why
    assert all(p.method == "" and p.decision in ("warm_up", "F_le_b") for p in pol)
    assert all(p.decision_reason for p in pol)
    assert all(p.encode().startswith(b'{"v":5,') for p in pol)


def test_twin_config_without_decision_is_the_first_builds() -> None:
    d = TwinConfig().to_dict()
    assert d["decision"] == "model"
    del d["decision"]
    assert TwinConfig.from_dict(d).decision == "closed_form"
    with pytest.raises(ValueError, match="decision"):
        TwinConfig(decision="maybe")
    # a stored trainer config without T_free_band searched T in T_min_s..T_max_s only
    assert d["trainer"]["T_free_band"] == 0.85
    del d["trainer"]["T_free_band"]
    assert TwinConfig.from_dict(d).trainer.T_free_band == 0.0


def test_status() -> None:
    core = TwinCore()
    feed(core, clean_stream(5))
    core.handle(key(), b"garbage")
    st = decode(core.status(seq=3).encode())
    assert isinstance(st, Status)
    assert (st.sections, st.received, st.accepted, st.seq, st.t) == (1, 6, 5, 3, 4)
    assert st.rejected == {"not_json": 1} and st.events == {"start": 1}


# ----------------------------------------------------------------------------- rejections


def payload_dict(i: int, **over) -> dict:
    d = obs(i).to_dict()
    d.update(over)
    return d


def bad_messages(i: int) -> list[tuple[str, str, bytes]]:
    """Every kind of bad sample, relative to a stream whose last accepted obs is i - 1 and
    whose next is i: (reason, key, payload). None of them may change anything."""
    nxt = obs(i)
    good = nxt.to_dict()
    d_missing = dict(good)
    del d_missing["m"]
    out = [
        ("not_json", key(), b"{oops"),
        ("missing", key(), json.dumps(d_missing).encode()),
        ("wrong_type", key(), json.dumps(payload_dict(i, a="3")).encode()),
        ("nan", key(), json.dumps(payload_dict(i, m=float("nan"))).encode()),
        ("nan", key(), json.dumps(payload_dict(i, v_free_kmh=float("inf"))).encode()),
        ("negative", key(), json.dumps(payload_dict(i, n=-10)).encode()),
        ("platoon", key(), json.dumps(payload_dict(i, b=5)).encode()),
        ("version", key(), json.dumps(payload_dict(i, v=99)).encode()),
        ("type", key(), json.dumps(payload_dict(i, type="pred")).encode()),
        ("type", key(), json.dumps(payload_dict(i, type="bogus")).encode()),
        ("unknown_field", key(), json.dumps(payload_dict(i, extra=1)).encode()),
        ("range", key(), json.dumps(payload_dict(i, l=0)).encode()),
        # finite absurdities (issue 16): each would have killed the loop or poisoned status
        ("range", key(), json.dumps(payload_dict(i, a=10**400)).encode()),
        ("range", key(), json.dumps(payload_dict(i, m=2**64)).encode()),
        ("range", key(), json.dumps(payload_dict(i, l=10**30, b=0)).encode()),
        ("range", key(), json.dumps(payload_dict(i, L_m=1e308)).encode()),
        ("range", key(), json.dumps(payload_dict(i, t=10**4000)).encode()),
        ("range", key(), json.dumps(payload_dict(i, seq=2**53 + 1)).encode()),
        ("range", key(), json.dumps(payload_dict(i, dt_s=1e-9)).encode()),
        ("range", key(), json.dumps(payload_dict(i, dt_s=5e-324)).encode()),
        ("range", key(), json.dumps(payload_dict(i, run_id="r" * 10_000)).encode()),
        ("invalid", key(), json.dumps(payload_dict(i, section="bad name")).encode()),
        ("bad_key", key(kind="pred"), nxt.encode()),
        ("bad_key", "other/s1/obs", nxt.encode()),
        ("bad_key", "hqm/s1", nxt.encode()),
        ("bad_key", "hqm/s1/obs/x", nxt.encode()),
        ("key_mismatch", key("s2"), nxt.encode()),
    ]
    if i > 0:  # (before the first obs these would start the section)
        out += [
            ("foreign_run", key(), obs(i, run_id="r0").encode()),
            ("foreign_run", key(), obs(i, run_id="r2", seq=i + 5).encode()),
            ("inconsistent", key(), obs(i, l=5, b=0).encode()),
            ("inconsistent", key(), obs(i, dt_s=0.5).encode()),
            ("duplicate", key(), obs(i - 1).encode()),
            ("duplicate", key(), obs(i - 1, t=i + 3).encode()),  # same seq, any t
        ]
    if i > 1:
        out += [
            ("out_of_order", key(), obs(i - 2).encode()),
            ("out_of_order", key(), obs(i - 2, t=i + 7).encode()),  # old seq, later t
            ("out_of_order", key(), obs(i, t=i - 1).encode()),  # new seq, t not after
        ]
    return out


REASONS = {
    "not_json",
    "missing",
    "wrong_type",
    "nan",
    "negative",
    "platoon",
    "version",
    "type",
    "unknown_field",
    "invalid",
    "range",
    "bad_key",
    "key_mismatch",
    "foreign_run",
    "inconsistent",
    "duplicate",
    "out_of_order",
}


def test_every_rejection_reason() -> None:
    core = TwinCore()
    feed(core, clean_stream(3))
    for reason, k, p in bad_messages(3):
        before = dict(core.rejected)
        assert core.handle(k, p) == [], reason
        diff = {r: c - before.get(r, 0) for r, c in core.rejected.items() if c != before.get(r)}
        assert diff == {reason: 1}, (reason, k, p)
    assert set(core.rejected) == REASONS
    assert core.accepted == 3 and core.events == {"start": 1}


def test_rejections_are_logged_once_per_reason(caplog) -> None:
    core = TwinCore()
    feed(core, clean_stream(3))
    with caplog.at_level("WARNING", logger="hqm.twin"):
        for _ in range(5):
            core.handle(key(), b"{oops")
    assert len(caplog.records) == 1 and "not_json" in caplog.records[0].getMessage()


def test_on_reject_callback() -> None:
    seen = []
    core = TwinCore(on_reject=lambda reason, k, seq, detail: seen.append((reason, k, seq)))
    feed(core, clean_stream(2))
    core.handle(key(), obs(0).encode())
    core.handle(key(), obs(1).encode())
    assert seen == [("out_of_order", "hqm/s1/obs", 0), ("duplicate", "hqm/s1/obs", 1)]


def test_interleaved_bad_messages_change_nothing(clean_out) -> None:
    # 1000+ bad samples of every kind between the clean ones: byte-identical outputs.
    core = TwinCore()
    out = []
    n_bad = 0
    rng = np.random.default_rng(0)
    for i, (k, p) in enumerate(clean_stream()):
        bad = bad_messages(i)
        for j in rng.permutation(len(bad))[: 1 + i % 4]:
            out.extend(core.handle(bad[j][1], bad[j][2]))
            n_bad += 1
        out.extend(core.handle(k, p))
    for _ in range(0, N, 25):  # and every kind at least once, in bulk
        for _r, k, p in bad_messages(N):
            assert core.handle(k, p) == []
            n_bad += 1
    assert n_bad >= 1000
    assert out == clean_out
    assert core.accepted == N and sum(core.rejected.values()) == n_bad
    assert set(core.rejected) == REASONS
    assert core.events == {"start": 1}


# ----------------------------------------------------------------------------- events


def test_restart_starts_afresh() -> None:
    core = TwinCore()
    feed(core, clean_stream(120))
    old_trainer = core.sections["s1"].trainer
    # the publisher restarts: new run id, seq 0, and its own t from 0
    new_run = [(key(), obs(i, run_id="r2").encode()) for i in range(100)]
    out = feed(core, new_run)
    assert core.events["restart"] == 1
    assert core.sections["s1"].trainer is not old_trainer
    # the same as a twin that only ever saw the new run (theta0, generator, output seq 0...)
    assert out == feed(TwinCore(), new_run)
    assert decoded(out, "pred")[0].seq == 0
    # and the old run is foreign now
    assert core.handle(key(), obs(120, run_id="r1").encode()) == []
    assert core.rejected["foreign_run"] == 1


def test_seq_gap_is_counted_and_used() -> None:
    core = TwinCore()
    feed(core, clean_stream(10))
    out = core.handle(key(), obs(10, seq=14).encode())  # 4 messages lost upstream, t in order
    assert core.events["seq_gap"] == 4 and "t_gap" not in core.events
    assert len(out) == 3 and decoded(out, "pred")[0].obs_seq == 14
    assert core.accepted == 11


def test_t_gap_is_filled() -> None:
    cfg = TwinConfig()
    core = TwinCore(cfg)
    feed(core, clean_stream(100))
    # 5 steps lost: next obs has seq 100 (nothing lost on the wire) but t = 105
    out = core.handle(key(), obs(100, t=105).encode())
    assert core.events["t_gap"] == 5 and "reanchor" not in core.events
    # reference: the trainer fed the same 100 steps, then 5 filled steps (mean inflow of the
    # last minute, no platoons, the last observed count), then the obs
    tr = Trainer(cfg.trainer, section_rng(cfg.seed, "s1", "r1"), l=10)
    a, b, m, n = SERIES
    free_T = BASE["L_m"] / (BASE["v_free_kmh"] / 3.6)  # the obs' L/v_free (T_free_band)
    for i in range(100):
        tr.update(float(a[i]), int(b[i]), float(m[i]), float(n[i]), free_T)
    a_bar = tr.recent_inflow()
    assert a_bar == pytest.approx(float(np.mean(a[40:100])))
    for _ in range(5):
        tr.update(a_bar, 0, float(m[99] + n[99]), 0.0, free_T)
    r = tr.update(float(a[100]), int(b[100]), float(m[100]), float(n[100]), free_T)
    pr, pa = decoded(out, "pred")[0], decoded(out, "params")[0]
    assert core.sections["s1"].trainer.t == tr.t == 105
    assert (pr.m_hat, pr.n_hat) == (max(0.0, r.m_hat), max(0.0, r.n_hat))
    assert (pa.T_s, pa.rho, pa.F_veh_per_h, pa.gamma) == r.theta.as_tuple()
    assert pr.t == 105 and pr.seq == 100


def test_huge_gap_reanchors() -> None:
    cfg = TwinConfig(max_gap_s=300.0)
    core = TwinCore(cfg)
    feed(core, clean_stream(100))
    theta_before = core.sections["s1"].trainer.theta
    out = core.handle(key(), obs(100, t=100 + 301).encode())  # 301 missing steps > 300 s
    assert core.events["reanchor"] == 1 and "t_gap" not in core.events
    tr = core.sections["s1"].trainer
    assert tr.t == 0  # a fresh model state ...
    assert tr.cfg.theta0 == theta_before.as_tuple()  # ... at the current theta
    assert decoded(out, "pred")[0].seq == 100  # the output stream goes on
    # a gap of exactly max_gap_s is still filled
    core2 = TwinCore(cfg)
    feed(core2, clean_stream(100))
    core2.handle(key(), obs(100, t=100 + 300).encode())
    assert core2.events["t_gap"] == 300 and "reanchor" not in core2.events
    # the reanchored twin keeps working
    out = feed(core, [(key(), obs(i, t=i + 301).encode()) for i in range(101, 150)])
    assert len(no_state(out)) == 3 * 49


def test_first_obs_may_start_anywhere() -> None:
    core = TwinCore()
    out = feed(core, [(key(), obs(i, seq=i + 50, t=i + 1000).encode()) for i in range(5)])
    # it may, but a first seq > 0 says the twin joined the run late (issue 16: never silent)
    assert len(out) == 15
    assert core.events == {"start": 1, "joined_late": 1, "missed_before_join": 50}
    assert core.sections["s1"].trainer.t == 4
    # a twin restarted without state: its output seq starts past any the one before it used
    assert [decode(p).seq for k, p in out if k.endswith("/pred")] == list(range(50, 55))


def test_twin_config_round_trip() -> None:
    cfg = TwinConfig(trainer=replace(TrainerConfig(), alpha=0.995), seed=7, close_loop=True)
    assert TwinConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_absurd_step_length_is_rejected_not_allocated() -> None:
    # dt_s = 1e-7 s would need a history ring of ~2^31 steps per section (tens of GB): the
    # first obs of such a section, or a restart with it, is rejected and changes nothing.
    core = TwinCore()
    assert core.handle(key("x"), obs(0, section="x", dt_s=1e-7).encode()) == []
    assert core.rejected == {"range": 1} and "x" not in core.sections
    feed(core, clean_stream(5))
    tr = core.sections["s1"].trainer
    assert core.handle(key(), obs(0, run_id="r9", dt_s=1e-7).encode()) == []
    assert core.rejected["range"] == 2 and core.sections["s1"].trainer is tr
    assert "restart" not in core.events
    with pytest.raises(ValueError, match="too short"):
        Trainer(TrainerConfig(), np.random.default_rng(0), l=10, dt_s=1e-7)


@settings(max_examples=40, deadline=None)
@given(
    ops=st.lists(
        st.sampled_from(["deliver", "drop", "dup", "swap", "garbage", "old", "jump"]),
        min_size=1,
        max_size=60,
    )
)
def test_any_mangled_stream_is_handled(ops: list[str]) -> None:
    # Drops, duplicates, swaps, garbage, stale and jumping samples: never an exception, the
    # counters add up, every output is a valid message and the twin's own seq has no holes.
    core = TwinCore()
    out = []
    msgs = [(key(), obs(i).encode()) for i in range(2 * len(ops) + 2)]
    i = 0
    for op in ops:
        if op == "deliver":
            out += core.handle(*msgs[i])
        elif op == "dup":
            out += core.handle(*msgs[i]) + core.handle(*msgs[i])
        elif op == "swap" and i + 1 < len(msgs):
            out += core.handle(*msgs[i + 1]) + core.handle(*msgs[i])
            i += 1
        elif op == "garbage":
            out += core.handle(key(), msgs[i][1][:-3])
        elif op == "old":
            out += core.handle(*msgs[max(0, i - 3)])
        elif op == "jump":
            out += core.handle(key(), obs(i, t=i + 500).encode())
        i += 1
    assert core.received == core.accepted + sum(core.rejected.values())
    preds = decoded(out, "pred")
    assert len(no_state(out)) == 3 * core.accepted == 3 * len(preds)
    # consecutive from the first answered obs seq (0 unless the twin joined the run late)
    s0 = preds[0].obs_seq if preds else 0
    assert [p.seq for p in preds] == list(range(s0, s0 + len(preds)))
    assert all(b.obs_seq > a.obs_seq for a, b in itertools.pairwise(preds))


# ----------------------------------------------------------------------------- snapshot phase


def _states_at(cfg: TwinConfig, n_sections: int, steps: int) -> dict[str, list[int]]:
    """section -> the t of its snapshots."""
    core = TwinCore(cfg)
    at: dict[str, list[int]] = {}
    for t in range(steps):
        for i in range(n_sections):
            sec = f"p{i:04d}"
            for k, _ in core.handle(key(sec), obs(t, section=sec).encode()):
                if k.endswith("/state"):
                    at.setdefault(sec, []).append(t)
    return at


def test_snapshot_phase_spreads_the_states_over_the_period() -> None:
    """``section`` (the default): 80 sections' states spread over the 10-s period, each
    section once per period at its own phase; ``boundary`` (every stored config without the
    key): all 80 at t = 10, 20, as before."""
    spread = _states_at(TwinConfig(snapshot_s=10.0), 80, 25)
    per_t: dict[int, int] = {}
    for sec, ts in spread.items():
        off = 10.0 * (zlib.crc32(sec.encode()) % PHASE_STEPS) / PHASE_STEPS
        assert ts == [t for t in range(1, 25) if 0 <= (t - off) % 10 < 1], sec
        for t in ts:
            per_t[t] = per_t.get(t, 0) + 1
    assert len(spread) == 80
    assert max(per_t.values()) <= 20  # 80 over 10 steps: ~8 per step, never all at once
    assert len(per_t) >= 20
    old = _states_at(TwinConfig(snapshot_s=10.0, snapshot_phase="boundary"), 80, 25)
    assert old == {f"p{i:04d}": [10, 20] for i in range(80)}


def test_snapshot_phase_absent_from_a_stored_config_is_the_boundary() -> None:
    d = TwinConfig(snapshot_phase="boundary").to_dict()
    assert "snapshot_phase" not in d  # an old config's dict (and digest) unchanged
    old = TwinConfig.from_dict(d)
    assert old.snapshot_phase == "boundary"
    assert old.digest() == TwinConfig(snapshot_phase="boundary").digest()
    new = TwinConfig()
    assert new.to_dict()["snapshot_phase"] == "section"
    assert TwinConfig.from_dict(new.to_dict()) == new and new.digest() != old.digest()
    with pytest.raises(ValueError, match="snapshot_phase"):
        TwinConfig(snapshot_phase="random")
