"""``hqm twin --shard``: three real twin processes share 20 sections over loopback zenoh.

Two twins start; a third joins mid-run (its sections are handed over to it); one owner is
killed with kill -9 (the survivors take its sections over from the snapshots and obs they kept
on standby). The recording a real ``hqm record`` made must hold every output of an uninterrupted
single twin, byte for byte, none twice and none lost. Plus the pure ownership rules."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.bus.shards import ShardRouter, owner, weight
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import decode, key_of
from zenoh_util import Collector, PacedCorridor, wait_until

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", "CI": "1"}
SECTIONS = 20
STEPS = 200
RATE = 10.0  # steps per second
JOIN_AT = 45  # the third twin joins (handoff)
KILL_AT = 97  # an owner dies (takeover), mid-way between the snapshots at 60 and 120
OUTS = ("pred", "params", "policy", "state")


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*HQM, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, text=True
    )


def test_rendezvous_owner_moves_only_the_sections_of_the_member_that_changes() -> None:
    sections = [f"s-{i}" for i in range(300)]
    two = {s: owner(["a", "b"], s) for s in sections}
    three = {s: owner(["a", "b", "c"], s) for s in sections}
    moved = [s for s in sections if two[s] != three[s]]
    assert moved and all(three[s] == "c" for s in moved)  # only to the newcomer
    assert 60 <= len(moved) <= 140  # about a third
    gone = {s: owner(["a", "c"], s) for s in sections}  # b dies
    assert all(gone[s] == three[s] for s in sections if three[s] != "b")
    assert owner([], "x") is None
    assert weight("a", "x") == weight("a", "x") != weight("b", "x")


def Paced(session: zenoh.Session) -> PacedCorridor:
    return PacedCorridor(session, SECTIONS, STEPS, 13, RATE, "shard-run")


def _last_status(status: Collector, name: str) -> dict:
    mine = [json.loads(p) for k, p in status.samples if k == f"hqm/{name}/status"]
    return mine[-1] if mine else {}


def test_three_twins_hand_over_and_take_over_byte_for_byte(tmp_path: Path) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    mcap = tmp_path / "run.mcap"
    rec = _spawn("record", "--out", str(mcap), "--listen", ep, "--quiet")
    session = open_session(BusOptions(connect=(ep,)))
    twins: dict[str, subprocess.Popen] = {}
    outs: dict[str, str] = {}
    try:
        status = Collector(session, "hqm/*/status")
        preds = Collector(session, "hqm/*/pred")

        def start_twin(name: str) -> None:
            twins[name] = _spawn(
                "twin", "--shard", "--name", name, "--connect", ep, "--status-interval", "0.25"
            )
            up = status.wait(lambda s: any(k == f"hqm/{name}/status" for k, _ in s), 60)
            assert up, twins[name].communicate()[1] if twins[name].poll() is not None else ""
            ok = status.wait(lambda _s: name in _last_status(status, name)["shard"]["members"])
            assert ok

        start_twin("ta")
        start_twin("tb")
        assert wait_until(mcap.exists, 30) and rec.poll() is None, rec.communicate()
        pub = Paced(session)
        assert wait_until(lambda: pub.pubs[-1].matching_status.matching, 30)
        pub.start()
        assert wait_until(lambda: pub.t >= JOIN_AT, 60)
        start_twin("tc")
        assert wait_until(lambda: pub.t >= KILL_AT, 60)
        # kill the owner of the most sections (of the three, after the handoff)
        owned = {n: _last_status(status, n)["shard"]["owned"] for n in twins}
        victim = max(owned, key=lambda n: owned[n])
        assert owned[victim] > 0 and owned["tc"] > 0, owned
        twins[victim].send_signal(signal.SIGKILL)
        outs[victim] = twins.pop(victim).communicate(timeout=10)[0]
        pub.join(120)
        assert wait_until(lambda: len(preds.samples) >= SECTIONS * STEPS, 60)
        settle = {n: _last_status(status, n)["shard"] for n in twins}
        for p in twins.values():  # at once: no survivor takes over from the other
            p.send_signal(signal.SIGTERM)
        for name, p in twins.items():
            outs[name], err = p.communicate(timeout=30)
            assert p.returncode == 0, err
    finally:
        for p in twins.values():
            if p.poll() is None:
                p.kill()
                p.communicate(timeout=10)
        status.close()
        preds.close()
        session.close()
    rec.send_signal(signal.SIGTERM)
    rec.communicate(timeout=30)

    counts = Counter()
    for sh in settle.values():
        counts.update({k: v for k, v in sh.items() if isinstance(v, int)})
    assert counts["takeover"] >= 1 and counts["handoffs_in"] >= 1, settle
    assert counts["cold"] == 0 and counts["standby_overflow"] == 0, json.dumps(settle)
    assert counts["owned"] == SECTIONS, settle  # every section served once by the survivors
    assert all(set(sh["members"]) == set(twins) for sh in settle.values()), settle

    r = open_recording(mcap)
    obs = [(m.topic, m.data) for m in r.messages() if m.kind == "obs"]
    assert len(obs) == SECTIONS * STEPS
    want: dict[str, list[bytes]] = {}
    core = TwinCore(TwinConfig())
    for k, p in obs:
        for ko, po in core.handle(k, p):
            want.setdefault(ko, []).append(po)
    got: dict[str, dict[int, bytes]] = {}
    dups = []
    for m in r.messages():
        if m.kind in OUTS:
            seq = decode(m.data).seq
            old = got.setdefault(m.topic, {}).get(seq)
            assert old is None or old == m.data, f"{m.topic} seq {seq} published twice, differing"
            if old is not None:
                dups.append((m.topic, decode(m.data).t))
            got[m.topic][seq] = m.data
    assert sorted(got) == sorted(want)
    lost = 0
    for topic, payloads in want.items():
        lost += len(set(range(len(payloads))) - set(got[topic]))
        assert [got[topic].get(s) for s in range(len(payloads))] == payloads, topic
    assert lost == 0 and not dups, (lost, dups, json.dumps(settle))
    print(f"killed {victim} after t={KILL_AT}; shard counts {dict(counts)}; 0 lost, 0 twice")
    assert all("hqm twin: shard" in outs[n] for n in twins), outs  # the survivors' summaries


def _two_routers(
    cfg: TwinConfig, grace_s: float, clock: Callable[[], float] = time.monotonic
) -> tuple[dict[str, ShardRouter], dict[str, list[tuple[str, bytes]]]]:
    """Two ShardRouters "a" and "b" in one process, each publishing into its own list."""
    got: dict[str, list[tuple[str, bytes]]] = {"a": [], "b": []}
    routers = {
        me: ShardRouter(
            TwinCore(cfg),
            me,
            lambda k, p, me=me: got[me].append((k, p)),
            lambda k, p: None,
            takeover_grace_s=grace_s,
            clock=clock,
        )
        for me in ("a", "b")
    }
    for r in routers.values():
        r.set_members(["a", "b"])
    return routers, got


def _play(
    routers: dict[str, ShardRouter],
    got: dict[str, list[tuple[str, bytes]]],
    cor: list,
    K: int,
) -> list[tuple[str, bytes]]:
    """Steps 0..K of the corridor into both routers, each one's outputs handed to the other
    (the bus played by hand), except a's outputs of step K after its pred: those are held
    back and returned (FAULT INJECTION: a dies there, or its last outputs are in flight)."""
    held: list[tuple[str, bytes]] = []
    for t in range(K + 1):
        for s in cor:
            key, payload = key_of(s.name, "obs"), s.obs(t, "kill-run").encode()
            n = {me: len(got[me]) for me in got}
            for r in routers.values():
                r.handle(key, payload)
            for me, other in (("a", "b"), ("b", "a")):
                for k, p in got[me][n[me] :]:
                    if me == "a" and t == K and not k.endswith("/pred"):
                        held.append((k, p))
                    else:
                        routers[other].handle(k, p)
    return held


def test_an_owner_killed_between_its_pred_and_its_policy_is_not_answered_twice() -> None:
    """The takeover publishes what the dead owner did not, per kind: an owner killed after
    its pred of step K and before its policy of K has its params/policy of K published by the
    survivor, its pred of K not again. Two ShardRouters in one process, the bus played by
    hand (FAULT INJECTION: a's outputs of step K are cut after its pred)."""
    K = 17
    cor = make_corridor(6, 30, 5)
    cfg = TwinConfig(snapshot_s=10.0)
    # the bus played by hand, in order: nothing in flight, so no grace
    routers, got = _two_routers(cfg, 0.0)
    a_secs = [s.name for s in cor if owner(["a", "b"], s.name) == "a"]
    assert a_secs, "no section for a"
    _play(routers, got, cor, K)  # a killed right after its pred of step K: the rest never sent
    dead = {
        (k, p) for k, p in got["a"] if not (json.loads(p)["t"] == K and not k.endswith("/pred"))
    }
    mark = len(got["b"])
    routers["b"].set_members(["b"])  # a's token is gone: b takes a's sections over
    after = got["b"][mark:]
    assert routers["b"].counts["takeover"] == len(a_secs)
    want = TwinCore(cfg)
    expect: set[tuple[str, bytes]] = set()
    for t in range(K + 1):
        for s in cor:
            if s.name in a_secs:
                expect |= set(want.handle(key_of(s.name, "obs"), s.obs(t, "kill-run").encode()))
    published = dead | set(after)
    assert expect <= published  # nothing of a's sections lost, byte for byte
    twice = [k for k, p in after if (k, p) in dead]
    assert not twice, twice  # the pred of K a published is not published again
    late = {k.rsplit("/", 1)[1] for k, p in after if json.loads(p)["t"] == K}
    assert {"params", "policy"} <= late and "pred" not in late, late


def _kill_in_flight(grace_s: float) -> tuple[list[tuple[str, bytes]], set[tuple[str, bytes]], int]:
    """a publishes everything of step K, but b sees a's token go before a's params and
    policy of K arrive (zenoh may deliver the deletion ahead of queued data). The clock is
    b's own, stepped by hand. Returns what b published after a died, what a published, and
    b's takeover count."""
    K = 17
    cor = make_corridor(6, 30, 5)
    now = [0.0]
    routers, got = _two_routers(TwinConfig(snapshot_s=10.0), grace_s, lambda: now[0])
    in_flight = _play(routers, got, cor, K)  # published by a, not yet at b
    assert in_flight
    mark = len(got["b"])
    routers["b"].set_members(["b"])  # the deletion of a's token overtakes a's last outputs
    for k, p in in_flight:
        routers["b"].handle(k, p)
    now[0] += 1.0
    routers["b"].tick()
    return got["b"][mark:], set(got["a"]), routers["b"].counts["takeover"]


def test_a_takeover_waits_for_the_dead_owners_outputs_still_in_flight() -> None:
    """With the grace (the default, 0.5 s) b takes a's sections over after a's last outputs
    arrived: nothing is published twice, nothing lost. Without it, what was in flight is
    published a second time (the duplicate CI once saw at a kill -9)."""
    after, dead, takeovers = _kill_in_flight(0.5)
    assert takeovers == 2
    assert not [k for k, p in after if (k, p) in dead]
    after0, dead0, takeovers0 = _kill_in_flight(0.0)
    assert takeovers0 == 2
    twice = [k for k, p in after0 if (k, p) in dead0]
    assert twice and all(k.endswith(("/params", "/policy")) for k in twice), twice
