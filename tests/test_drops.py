"""The obs a live twin drops at its full inbox are in the stream (issue 14, overload): its status
lists them (``status.drops``, schema 6, bus/drops.py), replay skips exactly those and verifies
byte for byte; ``hqm record`` exits 1 when its own inbox overflowed.

Real zenoh sessions on 127.0.0.1, the shipped twin service and recorder, real MCAP files, the
CLI as a subprocess. No fault injection: the overflow is a tiny inbox under an unpaced burst.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.drops import MAX_PER_STATUS, DropLog, DropSet, obs_id
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor, publish_corridor
from hqm_twin.recorder.service import Recorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.resume import Catchup
from hqm_twin.replay.verb import obs_source, verify, verify_from
from hqm_twin.twin.core import TwinConfig, TwinCore, drive
from hqm_twin.twin.messages import MessageError, Obs, Status, decode, key_of
from zenoh_util import Collector, loopback_pair, wait_matching, wait_until

HQM = [sys.executable, "-m", "hqm_twin.cli"]


def _obs(section: str, seq: int, run: str = "r1") -> tuple[str, bytes]:
    o = Obs(run, section, seq, seq, 1.0, a=1, b=0, m=5, n=0, l=4, v_free_kmh=100.0, L_m=1000.0)
    return key_of(section, "obs"), o.encode()


def _status(seq: int, drops: dict, overflow: int) -> bytes:
    return Status(
        run_id="_twin", section="_twin", seq=seq, t=0, dt_s=1.0, role="twin", sections=1,
        received=0, accepted=0, rejected={"overflow": overflow}, v=6, drops=drops,
    ).encode()  # fmt: skip


def test_drop_log_ranges_merge_split_and_stay_bounded() -> None:
    log = DropLog()
    assert log.take() == {}  # nothing dropped: no field at all
    for seq in (3, 4, 5, 9):
        log.add(*_obs("a", seq))
    log.add(*_obs("a", 10, run="r2"))  # another run: its own range
    log.add(*_obs("b", 0))
    log.add("hqm/a/params", b"{}")  # not an obs: counted, not listed
    log.add("hqm/a/obs", b'{"garbage": 1}')  # no seq/run_id: counted, not listed
    got = log.take()
    assert got == {
        "ranges": {"a": [["r1", 3, 5], ["r1", 9, 9], ["r2", 10, 10]], "b": [["r1", 0, 0]]},
        "obs": 6,
        "unlisted": 2,
    }
    assert log.dropped == 8 and log.pending == 0
    # the next status: only what came since, the totals carried on
    assert log.take() == {"ranges": {}, "obs": 6, "unlisted": 2}
    # more ranges than one status carries: split over statuses, none lost
    for seq in range(0, 2 * (MAX_PER_STATUS + 10), 2):
        log.add(*_obs("c", seq))
    first = log.take()
    assert sum(len(r) for r in first["ranges"].values()) == MAX_PER_STATUS
    second = log.take()
    assert sum(len(r) for r in second["ranges"].values()) == 10 and log.pending == 0
    assert second["obs"] == 6 + MAX_PER_STATUS + 10
    # each status with its ranges decodes (the tree fits the status' budget)
    st = decode(_status(0, first, log.dropped))
    assert isinstance(st, Status) and st.v == 6 and st.drops == first


def test_drops_need_schema_6() -> None:
    payload = _status(0, {"ranges": {}, "obs": 0, "unlisted": 0}, 0)
    try:
        decode(payload.replace(b'"v":6', b'"v":5'))
    except MessageError as e:
        assert e.field == "drops"
    else:
        raise AssertionError("a v5 status with drops decoded")
    # a status without drops is what it was: v5, no field
    plain = Status(
        run_id="_twin", section="_twin", seq=0, t=0, dt_s=1.0, role="twin", sections=1,
        received=0, accepted=0, v=5,
    ).encode()  # fmt: skip
    assert b"drops" not in plain


def test_drop_set_skips_exactly_the_listed_obs_and_checks_the_totals() -> None:
    ds = DropSet()
    ds.add_status(_status(0, {"ranges": {"a": [["r1", 3, 5]]}, "obs": 3, "unlisted": 0}, 3))
    ds.add_status(_status(1, {"ranges": {"a": [["r1", 6, 6]]}, "obs": 4, "unlisted": 0}, 4))
    skipped = [seq for seq in range(10) if ds.dropped(*_obs("a", seq))]
    assert skipped == [3, 4, 5, 6] and ds.skipped == 4
    assert not ds.dropped(*_obs("a", 4, run="r2")) and not ds.dropped(*_obs("b", 4))
    assert ds.complete and ds.covers("a", 3, 6) and not ds.covers("a", 2, 6)
    said = "skipped 4 obs the live twin dropped at its full inbox (status.drops lists 4)"
    assert ds.describe() == [said]
    # a status missing in the middle: the totals say so
    gap = DropSet()
    gap.add_status(_status(0, {"ranges": {"a": [["r1", 3, 5]]}, "obs": 3, "unlisted": 0}, 3))
    gap.add_status(_status(2, {"ranges": {"a": [["r1", 9, 9]]}, "obs": 5, "unlisted": 0}, 5))
    assert not gap.complete and "a status is missing" in " ".join(gap.describe())
    # a twin older than schema 6 that overflowed: counted, nothing listed, said
    old = DropSet()
    old.add_status(
        Status(
            run_id="_twin", section="_twin", seq=0, t=0, dt_s=1.0, role="twin", sections=1,
            received=0, accepted=0, rejected={"overflow": 7}, v=5,
        ).encode()
    )  # fmt: skip
    assert not old and not old.complete
    assert "7 of them listed in no recorded status" in " ".join(old.describe())
    # the same identification on both sides: from the key and the payload's bytes
    assert obs_id(*_obs("a", 12)) == ("a", "r1", 12)
    assert obs_id("hqm/a/pred", _obs("a", 12)[1]) is None


def test_overflowing_twin_recording_verifies_and_skips_what_it_dropped(tmp_path: Path) -> None:
    """A live twin with an inbox of 24 under bursts of 30 obs (shedding too, low lag bounds),
    recorded by the recorder (an inbox that holds everything): the twin drops, its statuses
    list the drops, and ``hqm replay --verify`` is identical, skipping exactly as many obs as
    status' overflow counts. Fed every obs instead, the replay gives other outputs."""
    sections, steps = 30, 60
    n = sections * steps
    listen, connect = loopback_pair()
    mcap = tmp_path / "drops.mcap"
    cfg = TwinConfig(snapshot_s=20.0)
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
        svc = TwinService(
            s_twin,
            cfg,
            status_interval_s=0.2,
            queue_size=24,
            shed_lag_s=(0.005, 0.02, 0.05, 0.1),
        ).start()
        assert status.wait(lambda x: len(x) > 0, timeout=30)
        cor = make_corridor(sections, steps, 4)
        # 20 steps/s: each step's 30 obs come at once, above what the inbox holds while the
        # twin handles the batch before (a realtime pace: no flow window)
        publish_corridor(s_pub, cor, run_id="flood", realtime=20.0)
        assert rec.wait_for({key_of(c.name, "obs"): steps for c in cor}, timeout=60)
        assert wait_until(lambda: svc.core.received + svc.dropped == n, 60)
        summary = svc.stop()
        dropped = summary["dropped"]
        # the last status (at stop) counts every drop; the recorder has it too
        assert status.wait(
            lambda x: decode(x[-1][1]).rejected.get("overflow", 0) == dropped, timeout=10
        )
        assert rec.wait_for({"hqm/_twin/status": len(status.samples)}, timeout=10)
        rec_summary = rec.stop()
        statuses = [decode(p) for _, p in status.samples]
        status.close()
    assert rec_summary["overflow"] == 0 and rec_summary["error"] is None
    assert 0 < dropped < n, summary  # the inbox of 24 overflowed; the twin still answered some
    assert summary["accepted"] == n - dropped
    assert sum(summary["load"]["shed"][k] for k in "1234") > 0  # and it shed
    listed = sum(
        hi - lo + 1 for st in statuses for rs in st.drops.get("ranges", {}).values()
        for _run, lo, hi in rs
    )  # fmt: skip
    last = statuses[-1]
    assert last.v == 6 and last.drops["obs"] == listed == dropped and last.drops["unlisted"] == 0
    assert all(st.v == 5 for st in statuses if not st.rejected.get("overflow"))  # none: as before
    r = open_recording(mcap)
    obs_n = sum(1 for m in r.messages() if m.kind == "obs")
    preds = sum(1 for m in r.messages() if m.kind == "pred")
    assert obs_n == n and preds == n - dropped  # every obs the twin handled answered
    res = verify(mcap)
    assert res.identical, res.difference and res.difference.describe()
    assert res.dropped == dropped == last.rejected["overflow"]
    assert res.compared >= 3 * (n - dropped) and not res.coverage, res.coverage
    said = f"skipped {dropped} obs the live twin dropped at its full inbox"
    assert res.drops == [f"{said} (status.drops lists {dropped})"]
    # fed every recorded obs (what a replay did before), the outputs are others
    plain: list[str] = []
    drive(TwinCore(cfg), obs_source(r), lambda k, p: plain.append(k))
    assert sum(k.endswith("/pred") for k in plain) == n != preds
    # from a snapshot on, too
    fr = verify_from(mcap, 30)
    assert fr.identical, fr.difference and fr.difference.describe()
    assert fr.compared > 0 and 0 < fr.dropped <= dropped
    # the verb: exit 0, identical, and how many it skipped
    out = subprocess.run(
        [*HQM, "replay", str(mcap), "--verify"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "CI": "1"},
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith(f"identical: {res.compared} messages"), out.stdout
    assert f"skipped {dropped} obs the live twin dropped" in out.stdout
    # --resume from it: catch-up skips the same obs, so every recomputed output is recorded
    catch = Catchup(mcap, settle_s=0.1, timeout_s=5.0)
    with zenoh.open(bus.make_config(loopback_pair()[0])) as s_again:
        again = TwinService(s_again, cfg).start(catch)
        assert wait_until(lambda: catch.report.published + catch.report.already_recorded, 30)
        again.stop()
    rep = catch.report
    assert rep.replayed_obs > 0 and rep.already_recorded >= 3 * rep.replayed_obs
    assert rep.mismatched == 0 and rep.published == 0, rep.describe()


def test_hqm_record_exits_1_when_its_inbox_overflowed(tmp_path: Path) -> None:
    """``hqm record --inbox 1`` under an unpaced burst of 3,000 obs: it drops, counts what it
    dropped in its summary (table and JSON) and exits 1 — recording everything is its job."""
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    out, summary = tmp_path / "r.mcap", tmp_path / "s.json"
    proc = subprocess.Popen(
        [*HQM, "record", "--out", str(out), "--listen", ep, "--inbox", "1", "--quiet",
         "--summary-json", str(summary)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "CI": "1"},
    )  # fmt: skip
    sent = 3000
    try:
        with bus.open_session(bus.BusOptions(connect=(ep,))) as s:
            pub = s.declare_publisher(
                "hqm/s1/obs",
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            wait_matching(pub, 30)
            for seq in range(sent):
                pub.put(_obs("s1", seq)[1])
            wait_until(lambda: False, 1.0)  # let the last samples arrive
            pub.undeclare()
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    s = json.loads(summary.read_text())
    assert proc.returncode == 1, stdout + stderr
    assert s["overflow"] > 0 and s["messages"] + s["overflow"] == sent, s
    assert f"DROPPED: {s['overflow']:,} samples" in stdout, stdout
    assert "overflow" in stderr  # the error line says why it exits 1
    assert sum(1 for _ in open_recording(out).messages()) == s["messages"]
