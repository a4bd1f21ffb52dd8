"""Bounded state (issue 16, point 3): a cap on sections, idle sections retired with their
publishers and back cleanly, and the recorder's channel limit said out loud."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.service import Recorder
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import Obs, decode
from zenoh_util import Collector, loopback_pair, wait_matching


def _stream(section: str, n: int, run_id: str = "run-a", start: int = 0) -> list[Obs]:
    s = make_corridor(1, start + n, seed=11)[0]
    return [replace(s.obs(t, run_id), section=section) for t in range(start, start + n)]


def _junk(i: int) -> tuple[str, bytes]:
    o = replace(_stream("x", 1)[0], section=f"junk{i}", run_id=f"j{i}")
    return o.key(), o.encode()


def test_cap_refuses_new_sections_and_counts_them() -> None:
    core = TwinCore(TwinConfig(max_sections=5, idle_rounds=0))
    for i in range(12):
        core.handle(*_junk(i))
    assert len(core.sections) == 5
    assert core.rejected == {"section_cap": 7}
    assert core.status().rejected == {"section_cap": 7}


def test_idle_section_is_retired_and_comes_back_without_reusing_seq() -> None:
    core = TwinCore(TwinConfig(idle_rounds=3))
    a = _stream("a", 250)
    b = _stream("b", 400)
    out_a: list[bytes] = []
    for o in a[:50]:  # a and b side by side for 50 steps
        out_a += [p for k, p in core.handle(o.key(), o.encode()) if k.endswith("/pred")]
        core.handle(b[o.t].key(), b[o.t].encode())
    for o in b[50:200]:  # a goes silent; b alone: a round is 2 obs, then 1
        core.handle(o.key(), o.encode())
    assert "a" not in core.sections and core.events["retired"] == 1
    assert core.retired == ["a"]
    for o in a[200:]:  # a resumes in its run, later
        out_a += [p for k, p in core.handle(o.key(), o.encode()) if k.endswith("/pred")]
    assert core.events["resume"] == 1 and core.events["seq_gap"] == 150
    seqs = [decode(p).seq for p in out_a]
    assert seqs == list(range(len(seqs))), "the output seq restarted or jumped"
    # a stale obs of the retired run is refused, not taken for a new start
    core2 = TwinCore(TwinConfig(idle_rounds=1))
    for o in a[:5]:
        core2.handle(o.key(), o.encode())
    for o in b[:300]:
        core2.handle(o.key(), o.encode())
    assert "a" not in core2.sections
    assert core2.handle(a[3].key(), a[3].encode()) == []
    assert core2.rejected == {"out_of_order": 1}


def test_retirement_is_deterministic_under_replay() -> None:
    cfg = TwinConfig(idle_rounds=2, max_sections=3)
    samples = [(o.key(), o.encode()) for o in _stream("a", 20)]
    samples += [_junk(i) for i in range(10)]
    samples += [(o.key(), o.encode()) for o in _stream("b", 100)]
    samples += [(o.key(), o.encode()) for o in _stream("a", 30, start=40)]
    runs = []
    for _ in range(2):
        core = TwinCore(cfg)
        runs.append([p for k, p in samples for _, p in core.handle(k, p)])
    assert runs[0] == runs[1] and runs[0]


def test_live_twin_under_junk_sections_stays_bounded() -> None:
    # 3,000 junk sections through real zenoh into a twin capped at 40 sections: the real
    # section keeps being answered, the refusals are counted in status, idle junk is retired
    # with its publishers.
    listen, connect = loopback_pair()
    real = _stream("real", 300)
    with (
        zenoh.open(bus.make_config(listen)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        col = Collector(s_io, "hqm/real/pred")
        status = Collector(s_io, "hqm/_twin/status")
        cfg = TwinConfig(max_sections=40, idle_rounds=2)
        svc = TwinService(s_twin, cfg, status_interval_s=0.2).start()
        assert status.wait(lambda s: len(s) >= 1, timeout=30)
        junk_pub = s_io.declare_publisher(
            "hqm/junk0/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_matching(junk_pub)
        real_pub = s_io.declare_publisher(
            "hqm/real/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_matching(real_pub)
        n_junk = 0
        for o in real:
            real_pub.put(o.encode())
            for _ in range(10):
                k, p = _junk(n_junk)
                s_io.put(k, p, congestion_control=zenoh.CongestionControl.BLOCK)
                n_junk += 1
        total = len(real) + n_junk
        assert col.wait(lambda s: len(s) >= len(real), timeout=120), "the real section starved"

        def counted(samples: list[tuple[str, bytes]]) -> bool:
            return any(decode(p).received == total for _, p in samples)

        assert status.wait(counted, timeout=60)
        st = next(x for _, p in status.samples if (x := decode(p)).received == total)
        n_pubs = len(svc._pubs)  # declared publishers: status and announce only
        summary = svc.stop()
        col.close()
        status.close()
    assert st.sections <= 40
    assert st.rejected.get("section_cap", 0) > 0
    assert st.events.get("retired", 0) > 0
    assert st.accepted + sum(st.rejected.values()) == total
    assert n_pubs == 2  # no zenoh publisher per section: only status and announce
    assert summary["dropped"] == 0
    assert [decode(p).obs_seq for p in col.of("/pred")] == list(range(len(real)))


def test_recorder_at_its_channel_limit_says_so(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    rec = McapRecorder(path, max_channels=10)
    for i in range(25):
        rec.write(f"hqm/s{i}/obs", json.dumps({"i": i}).encode(), i + 1)
    rec.close()
    assert rec.refused == 15 and rec.refused_keys == 15
    assert len(rec.keys) == 10


def test_live_recorder_at_its_channel_limit_reports_it(tmp_path: Path) -> None:
    listen, connect = loopback_pair()
    with (
        zenoh.open(bus.make_config(listen)) as s_rec,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        rec = Recorder(s_rec, tmp_path / "x.mcap", max_channels=10).start()
        wait_matching(s_io.declare_publisher("hqm/s0/obs"))
        for i in range(30):
            s_io.put(f"hqm/s{i}/obs", b"{}", congestion_control=zenoh.CongestionControl.BLOCK)
        assert rec.wait_for(total=30, timeout=30)
        summary = rec.stop()
    assert summary["refused"] == 20 and summary["refused_keys"] == 20
    assert "channel limit" in summary["error"]
    assert summary["messages_in_file"] == 10
