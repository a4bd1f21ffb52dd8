"""The recorder's zenoh callback never blocks (issue 16, point 1): a bounded inbox that drops
and counts when full, and flow acks that keep a paced producer from ever filling it.

Real zenoh sessions on a private loopback port and real MCAP files. The slow disk is fault
injection: the recorder's ``writer.write`` is wrapped to sleep 1 ms per sample (labelled
below); everything else is the shipped recorder and the shipped credit gate.
"""

from __future__ import annotations

import time
from typing import Any

import zenoh
from hqm_twin.bus.flow import CreditGate
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.recorder.service import Recorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import Obs
from zenoh_util import wait_matching

N = 1500


def _obs(seq: int) -> bytes:
    return Obs("inbox-run", "s1", seq, seq, 1.0, a=1, b=0, m=5, n=0, l=4, v_free_kmh=100.0,
               L_m=1000.0).encode()  # fmt: skip


def _slow_disk(rec: Recorder, delay_s: float = 0.001) -> None:
    """FAULT INJECTION: a slow disk — every write of the recorder's writer sleeps first."""
    write = rec.writer.write

    def slow(*a: Any, **k: Any) -> Any:
        time.sleep(delay_s)
        return write(*a, **k)

    rec.writer.write = slow  # type: ignore[method-assign]


def _record(tmp_path: Any, *, paced: bool) -> tuple[dict[str, Any], dict[str, Any] | None, int]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(BusOptions(listen=(ep,))) as s_rec,
        open_session(BusOptions(connect=(ep,))) as s_pub,
    ):
        rec = Recorder(s_rec, tmp_path / "r.mcap", inbox=64)
        _slow_disk(rec)
        rec.start()
        pub = s_pub.declare_publisher(
            "hqm/s1/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_matching(pub, 10)
        gate = CreditGate(s_pub, window=32) if paced else None
        if gate is not None:
            assert gate.wait_consumers(5.0) == 1
        for seq in range(N):
            if gate is not None:
                gate.acquire()
            pub.put(_obs(seq))
        flow = None
        if gate is not None:
            assert gate.drain(timeout_s=60)
            flow = gate.summary()
            gate.close()
        else:
            time.sleep(0.5)
        pub.undeclare()
        summary = rec.stop()
    # (no timing assert: that the callback did not wait on the disk shows in the counts — a
    # blocking callback would have recorded all 1,500 and dropped none)
    n_file = sum(1 for _ in open_recording(tmp_path / "r.mcap").messages())
    return summary, flow, n_file


def test_unpaced_burst_overflows_the_inbox_counted_not_silent(tmp_path: Any) -> None:
    s, _flow, n_file = _record(tmp_path, paced=False)
    assert s["overflow"] > 0, s
    assert s["messages"] + s["overflow"] == N, s  # every sample taken or counted as dropped
    assert n_file == s["messages"] == s["messages_in_file"]
    assert s["error"] and "overflow" in s["error"]
    assert s["gaps"] > 0  # the drops show as seq gaps as well


def test_paced_producer_never_overflows_a_small_inbox(tmp_path: Any) -> None:
    s, flow, n_file = _record(tmp_path, paced=True)
    assert flow is not None and flow["paced"] and flow["consumers"] == 1, flow
    assert flow["consumer_dropped"] == 0 and flow["outstanding"] == 0, flow
    assert flow["waits"] > 0, flow  # the window of 32 made it wait for the slow disk
    assert s["overflow"] == 0 and s["error"] is None, s
    assert s["messages"] == n_file == N and s["gaps"] == 0, s
