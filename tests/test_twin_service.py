"""The live twin on real zenoh: outputs per obs, and a burst of bad input changes nothing."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import pytest
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig
from hqm_twin.twin.messages import Obs, Status, decode
from zenoh_util import Collector, loopback_pair, wait_matching

STEPS = 240


def _obs_stream(section: str = "s1") -> list[Obs]:
    s = make_corridor(1, STEPS, seed=7)[0]
    return [replace(s.obs(t, "run-a"), section=section) for t in range(STEPS)]


def _bad_after(o: Obs, clean: list[bytes]) -> list[tuple[str, bytes, str]]:
    """Every kind of bad sample, as (key, payload, expected reason)."""
    d = json.loads(o.encode())
    k = "hqm/s1/obs"

    def mut(**kw: object) -> bytes:
        x = dict(d)
        for name, v in kw.items():
            if v is ...:
                x.pop(name)
            else:
                x[name] = v
        return json.dumps(x).encode()

    out = [
        (k, b"\x00\xffnot json{", "not_json"),
        (k, mut(m=...), "missing"),
        (k, mut(a="3"), "wrong_type"),
        (k, mut(m=float("nan")), "nan"),  # json.dumps writes the NaN literal
        (k, mut(n=-10), "negative"),
        (k, mut(b=7), "platoon"),
        (k, mut(v=99), "version"),
        (k, mut(type="telemetry"), "type"),
        (k, mut(extra=1), "unknown_field"),
        (k, mut(section="s 1"), "invalid"),
        ("hqm/s2/obs", o.encode(), "key_mismatch"),
        (k, mut(run_id="intruder", seq=o.seq + 1), "foreign_run"),
        (k, o.encode(), "duplicate"),
        (k, mut(l=5, b=0), "inconsistent"),
    ]
    if o.seq >= 5:
        out.append((k, clean[o.seq - 5], "out_of_order"))
    return out


def _run(inject: bool) -> tuple[dict[str, list[bytes]], dict[str, int], Status]:
    listen, connect = loopback_pair()
    with (
        zenoh.open(bus.make_config(listen)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        col = Collector(s_io, "hqm/**")
        wait_matching(s_twin.declare_publisher("hqm/_twin/status"))
        svc = TwinService(s_twin, TwinConfig(seed=3), status_interval_s=3600).start()
        # its first status follows its subscriber's declaration on the same link
        assert col.wait(lambda s: any(k.endswith("/status") for k, _ in s), timeout=30)
        pub = s_io.declare_publisher(
            "hqm/s1/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        other = s_io.declare_publisher(
            "hqm/s2/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_matching(pub)
        wait_matching(other)
        stream = _obs_stream()
        clean = [o.encode() for o in stream]
        expected: dict[str, int] = {}
        for o in stream:
            pub.put(o.encode())
            if inject:
                for key, payload, reason in _bad_after(o, clean):
                    (other if key == "hqm/s2/obs" else pub).put(payload)
                    expected[reason] = expected.get(reason, 0) + 1
        assert col.wait(lambda s: sum(k.endswith("/policy") for k, _ in s) >= STEPS), (
            "the twin did not answer every obs"
        )
        svc.stop()
        n_in = STEPS + sum(expected.values())

        def final_status(samples: list[tuple[str, bytes]]) -> bool:
            return any(k.endswith("/status") and decode(p).received == n_in for k, p in samples)

        assert col.wait(final_status), "no final status with every sample counted"
        out = {kind: col.of(f"/s1/{kind}") for kind in ("pred", "params", "policy")}
        status = next(st for p in col.of("/_twin/status") if (st := decode(p)).received == n_in)
        assert isinstance(status, Status)
        col.close()
    return out, expected, status


@pytest.fixture(scope="module")
def clean_run() -> tuple[dict[str, list[bytes]], dict[str, int], Status]:
    return _run(inject=False)


def test_one_output_of_each_kind_per_obs(clean_run) -> None:
    out, _, status = clean_run
    for kind in ("pred", "params", "policy"):
        assert len(out[kind]) == STEPS
        seqs = [decode(p).seq for p in out[kind]]
        ts = [decode(p).t for p in out[kind]]
        assert seqs == list(range(STEPS)) and ts == list(range(STEPS))
    assert status.accepted == STEPS and status.rejected == {}


def test_burst_of_bad_input_changes_nothing(clean_run) -> None:
    clean, _, _ = clean_run
    dirty, expected, status = _run(inject=True)
    n_bad = sum(expected.values())
    assert n_bad >= 1000
    for kind in ("pred", "params", "policy"):
        assert dirty[kind] == clean[kind], f"{kind} stream changed under bad input"
    assert status.accepted == STEPS
    assert status.received == STEPS + n_bad
    assert status.rejected == expected


def test_burst_outputs_are_the_in_process_cores_byte_for_byte() -> None:
    """Many sections' obs in bursts over real zenoh (the reader drains zenoh's channel a
    burst at a time; the loop puts its outputs FLUSH_OUTPUTS at a time and at each batch's
    end): every output, with snapshots, in the very order of TwinCore.handle in process."""
    from hqm_twin.bus import twin_service
    from hqm_twin.twin.core import TwinCore
    from hqm_twin.twin.messages import key_of

    n, steps = 40, 70
    cfg = TwinConfig(seed=5, snapshot_s=20.0)
    corridor = make_corridor(n, steps, seed=9)
    sent = [
        (key_of(s.name, "obs"), s.obs(t, "run-b").encode()) for t in range(steps) for s in corridor
    ]
    core = TwinCore(cfg)
    want = [out for k, p in sent for out in core.handle(k, p)]
    assert sum(k.endswith("/state") for k, _ in want) >= n  # snapshots are among them
    listen, connect = loopback_pair()
    with (
        zenoh.open(bus.make_config(listen)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        cols = Collector(s_io, "hqm/**")
        wait_matching(s_twin.declare_publisher("hqm/_twin/status"))
        svc = TwinService(s_twin, cfg, status_interval_s=3600).start()
        assert cols.wait(lambda s: any(k.endswith("/status") for k, _ in s), timeout=30)
        pubs = {
            k: s_io.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            for k in {k for k, _ in sent}
        }
        for p in pubs.values():
            wait_matching(p)
        for k, p in sent:  # as fast as zenoh takes them: bursts far beyond one flush
            pubs[k].put(p)
        outputs = ("/pred", "/params", "/policy", "/state")
        assert cols.wait(
            lambda s: sum(k.endswith(outputs) for k, _ in s) >= len(want), timeout=120
        ), "the twin did not answer every obs"
        summary = svc.stop()
        got = [(k, p) for k, p in cols.samples if k.endswith(outputs)]
        cols.close()
    assert summary["dropped"] == 0 and summary["accepted"] == len(sent)
    assert summary["published"] == len(want)
    assert len(got) == len(want)
    assert got == want  # the same bytes in the same order
    assert twin_service.FLUSH_OUTPUTS < len(want)


def test_zenoh_tx_threads_run_under_sched_batch() -> None:
    """The twin puts zenoh's transmission threads under SCHED_BATCH (a put no longer
    preempts the loop); the other threads keep their policy. Where there is no SCHED_BATCH
    (not Linux) it is a no-op that says it set nothing."""
    if not hasattr(os, "SCHED_BATCH"):
        assert bus.batch_tx_threads() == 0
        return
    listen, connect = loopback_pair()
    with (
        zenoh.open(bus.make_config(listen)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        col = Collector(s_io, "hqm/**")
        svc = TwinService(s_twin, TwinConfig(), status_interval_s=0.2).start()
        assert col.wait(lambda s: sum(k.endswith("/status") for k, _ in s) >= 2, timeout=30)
        policy = {}
        for t in os.scandir("/proc/self/task"):
            with open(f"/proc/self/task/{t.name}/comm") as f:
                policy.setdefault(f.read().strip().startswith("tx-"), set()).add(
                    os.sched_getscheduler(int(t.name))
                )
        svc.stop()
        col.close()
    assert policy[True] == {os.SCHED_BATCH}  # zenoh has tx threads, all batched
    assert os.SCHED_BATCH not in policy[False]
