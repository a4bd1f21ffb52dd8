"""``publish``: every obs reaches a zenoh subscriber once, in order, byte-identical per seed;
control messages steer the headway live and malformed ones are rejected and counted.

Real zenoh sessions in peer mode on loopback, multicast scouting off.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.verb import publish
from hqm_twin.twin.messages import Control, Obs, decode, key_of

RECV_TIMEOUT_S = 20.0


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(BusOptions(listen=(ep,)))
    b = open_session(BusOptions(connect=(ep,)))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _collect(sub_session: Any, key: str) -> tuple[Any, queue.Queue[bytes]]:
    q: queue.Queue[bytes] = queue.Queue()
    sub = sub_session.declare_subscriber(key, lambda s: q.put(bytes(s.payload.to_bytes())))
    return sub, q


def _drain(q: queue.Queue[bytes], count: int) -> list[bytes]:
    return [q.get(timeout=RECV_TIMEOUT_S) for _ in range(count)]


def test_every_step_once_in_order_and_same_seed_same_bytes(sessions: tuple[Any, Any]) -> None:
    pub_s, sub_s = sessions
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=120)
    sub, q = _collect(sub_s, key_of(sc.section, "obs"))
    streams = []
    for _ in range(2):
        summary = publish(pub_s, sc, progress=False, control=False, wait_subscribers_s=10)
        assert summary["matched_subscriber"] is True
        assert summary["messages"]["obs"] == sc.steps == 120
        payloads = _drain(q, sc.steps)
        streams.append(payloads)
        msgs = [decode(p, expected="obs") for p in payloads]
        assert [m.t for m in msgs] == list(range(sc.steps))
        assert [m.seq for m in msgs] == list(range(sc.steps))
        assert all(isinstance(m, Obs) and m.run_id == "stationary-s1" for m in msgs)
        assert sum(m.a + m.b for m in msgs) > 0
    assert q.empty()
    assert streams[0] == streams[1]  # byte for byte
    other = publish(
        pub_s, sc.with_overrides(seed=2), progress=False, control=False, wait_subscribers_s=10
    )
    third = _drain(q, other["messages"]["obs"])
    assert third != streams[0]
    assert decode(third[0], expected="obs").run_id == "stationary-s2"
    sub.undeclare()


def test_control_sets_the_headway_and_malformed_control_is_rejected(
    sessions: tuple[Any, Any],
) -> None:
    pub_s, sub_s = sessions
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=300)
    key_obs, key_ctl = key_of(sc.section, "obs"), key_of(sc.section, "control")
    ctl_pub = sub_s.declare_publisher(key_ctl)
    got: queue.Queue[bytes] = queue.Queue()
    sent = threading.Event()

    def on_obs(sample: Any) -> None:
        payload = bytes(sample.payload.to_bytes())
        got.put(payload)
        if not sent.is_set() and decode(payload, expected="obs").t == 5:
            sent.set()
            ctl_pub.put(b"{not json")
            ctl_pub.put(
                b'{"v":1,"type":"control","run_id":"x","section":"stationary",'
                b'"seq":0,"t":0,"dt_s":1.0,"headway_s":-3}'
            )
            ctl_pub.put(Control("x", "elsewhere", 0, 0, 1.0, headway_s=9.0).encode())
            ctl_pub.put(Control("x", sc.section, 0, 0, 1.0, headway_s=1e6).encode())
            ctl_pub.put(Control("x", sc.section, 1, 0, 1.0, headway_s=7.5).encode())

    sub = sub_s.declare_subscriber(key_obs, on_obs)
    # pace the run (200x real time) so the control arrives while SUMO still runs
    summary = publish(pub_s, sc, realtime=200.0, progress=False, wait_subscribers_s=10)
    msgs = [decode(p, expected="obs") for p in _drain(got, sc.steps)]
    assert sent.is_set()
    heads = [m.headway_s for m in msgs]
    assert heads[0] == 0.0 and heads[-1] == 7.5
    switch = heads.index(7.5)
    assert 5 < switch < sc.steps - 50
    assert set(heads[switch:]) == {7.5}
    assert summary["control"]["accepted"] == 1
    assert summary["control"]["rejected"] == {
        "negative": 1,
        "not_json": 1,
        "range": 1,
        "section": 1,
    }
    assert summary["headway_s"] == 7.5
    assert summary["collisions"] == 0 and summary["teleports"] == 0
    sub.undeclare()
    ctl_pub.undeclare()


def test_stop_event_ends_the_run_early(sessions: tuple[Any, Any]) -> None:
    pub_s, _ = sessions
    sc = load_scenario("nonstationary").with_overrides(upstream_m=1500, duration_s=600)
    stop = threading.Event()
    stop.set()
    s = publish(pub_s, sc, progress=False, stop_event=stop, wait_subscribers_s=0)
    assert s["interrupted"] is True and s["messages"]["obs"] == 0
    with pytest.raises(ValueError, match="realtime"):
        publish(pub_s, sc, realtime=0.0, progress=False, wait_subscribers_s=0)
