"""``hqm twin --resume-bus`` when the twin lagged: the obs after a snapshot reached the recorder
before the snapshot did (the publisher sends them to the recorder directly, the twin publishes
its ``state`` only once it has handled the obs before). The recorder's resume cache must keep
those obs behind the snapshot, or the resumed twin skips them and publishes the next step's
outputs under their seq numbers ("pred seq 121 published twice, differing")."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.resume_cache import ResumeCache
from hqm_twin.recorder.service import Recorder
from hqm_twin.replay.resume import BusCatchup
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from zenoh_util import Collector, wait_until

STEPS = 131
SNAP_T = 120  # the 60-s snapshots on the period's boundary: t = 60 and t = 120
# (the race is the same at any phase; the boundary puts the snapshot at a known step)
CFG = TwinConfig(snapshot_phase="boundary")
LAG = 2  # obs 121 and 122 reach the recorder before the twin's state of t = 120 (obs 123 after)
DIED_AFTER = 121  # the dead twin had published the outputs of t = 121, not those of 122
OUTS = ("pred", "params", "policy", "state")


def test_obs_ahead_of_the_snapshot_survive_in_the_resume_cache(tmp_path: Path) -> None:
    cor = make_corridor(1, STEPS, 5)[0]
    obs = [(key_of(cor.name, "obs"), cor.obs(t, "lag-run").encode()) for t in range(STEPS)]
    ref = TwinCore(CFG)  # the twin that never stopped
    outs = [ref.handle(k, p) for k, p in obs]
    assert any(k.endswith("/state") for k, _ in outs[SNAP_T])
    want: dict[tuple[str, int], bytes] = {}
    for ko, po in (x for o in outs for x in o):
        want[(ko, json.loads(po)["seq"])] = po

    # FAULT INJECTION (ordering only): the bus traffic of a twin that lags LAG steps behind
    # the publisher around the snapshot, then is kill -9'd; the recorder is the real one.
    order: list[tuple[str, bytes]] = []
    for t in range(SNAP_T):
        order += [obs[t], *outs[t]]
    order += obs[SNAP_T : SNAP_T + LAG + 1]  # obs 120, 121, 122 first, then the outputs of
    order += [*outs[SNAP_T], obs[SNAP_T + LAG + 1], *outs[DIED_AFTER]]  # 120, obs 123, 121
    live = obs[SNAP_T + LAG + 2 :]  # the publisher goes on from obs 124
    replayed = LAG + 1  # what catch-up must re-handle: obs 121, 122, 123

    ep = f"tcp/127.0.0.1:{free_port()}"
    block = zenoh.CongestionControl.BLOCK
    with (
        open_session(BusOptions(listen=(ep,))) as s_rec,
        open_session(BusOptions(connect=(ep,))) as s_bus,
    ):
        rec = Recorder(s_rec, tmp_path / "r.mcap").start()
        seen = Collector(s_rec, "hqm/*/*")
        probe = s_bus.declare_publisher(obs[0][0])
        assert wait_until(lambda: probe.matching_status.matching, 10)
        probe.undeclare()
        for k, p in order:
            s_bus.put(k, p, congestion_control=block)
        assert wait_until(lambda: rec.received >= len(order), 30), rec.received

        cu = BusCatchup(settle_s=0.3)
        svc = TwinService(s_bus, CFG, status_interval_s=0.2).start(cu)
        try:
            assert wait_until(lambda: cu.report.reads >= 2, 30)  # restored, cache re-read
            for k, p in live:
                s_bus.put(k, p, congestion_control=block)
            # the last step's pred, params and policy all seen (they go out one after the
            # other: waiting for the pred alone raced the other two)
            assert seen.wait(lambda s: _last_outputs(s) >= 3, 30)
        finally:
            summary = svc.stop()
            seen.close()
            rec.stop()

    got: dict[tuple[str, int], bytes] = {}
    for k, p in seen.samples:
        if k.rsplit("/", 1)[-1] in OUTS:
            ident = (k, json.loads(p)["seq"])
            assert got.setdefault(ident, p) == p, f"{ident} published twice, differing"
    assert got == want
    assert cu.report.restored == {cor.name: SNAP_T}
    assert cu.report.replayed_obs == replayed and cu.report.mismatched == 0, cu.report
    assert summary["events"].get("seq_gap", 0) == 0, summary


def _last_outputs(samples: list[tuple[str, bytes]]) -> int:
    kinds = {k.rsplit("/", 1)[-1] for k, p in samples if _t(p) == STEPS - 1}
    return len(kinds & {"pred", "params", "policy"})


def _t(payload: bytes) -> int:
    return json.loads(payload)["t"]


def test_the_cache_keeps_what_follows_a_late_snapshot_and_drops_what_precedes_it() -> None:
    cor = make_corridor(1, 125, 5)[0]
    core = TwinCore(CFG)
    cache = ResumeCache()
    state = b""
    held: list[tuple[str, bytes]] = []  # the lagging twin's outputs from t = 120 on
    for t in range(125):
        k, p = key_of(cor.name, "obs"), cor.obs(t, "r").encode()
        cache.observe(k, p)  # the publisher's obs reach the recorder at once
        for ko, po in core.handle(k, p):
            if t < SNAP_T:
                cache.observe(ko, po)
            else:
                held.append((ko, po))
                state = po if ko.endswith("/state") else state
    assert state  # the snapshot of 120 (after pred 120, before pred 121) arrives after obs 124
    for ko, po in held:
        cache.observe(ko, po)
    msgs = cache._sections[cor.name]
    assert msgs[0] == ("state", state)
    obs_seqs = [json.loads(p)["seq"] for kind, p in msgs if kind == "obs"]
    assert obs_seqs == [121, 122, 123, 124]  # obs 120 and before: in the snapshot, dropped
    out_seq = json.loads(state)["out_seq"]
    assert all(json.loads(p)["seq"] >= out_seq for kind, p in msgs if kind == "pred")
    assert len([1 for kind, _ in msgs if kind == "pred"]) == 124 - SNAP_T
