"""Flow control at full speed (issue 16, point 1): real ``hqm twin`` and ``hqm publish``
processes on a private loopback port. With a twin inbox far smaller than the burst, a paced
publisher (credit from the twin's acks, bus/flow.py) gets every obs answered; unpaced, the
twin drops, counts it in its summary and exits 1 — never in silence, never stalling zenoh.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading

import pytest
from hqm_twin.bus import session as bus
from hqm_twin.bus.flow import AckPublisher, CreditGate

HQM = [sys.executable, "-m", "hqm_twin.cli"]
SECTIONS, STEPS = 200, 40  # 8,000 obs


def _run(window: int) -> tuple[str, int, str, int]:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    env = {**os.environ, "CI": "1"}
    twin = subprocess.Popen(
        [*HQM, "twin", "--listen", ep, "--inbox", "300", "--status-interval", "0.2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        line = twin.stdout.readline()  # "hqm twin: serving ..." once its session is up
        assert "serving" in line, line
        pub = subprocess.run(
            [
                *HQM,
                "publish",
                "--synthetic",
                str(SECTIONS),
                "--duration",
                str(STEPS),
                "--connect",
                ep,
                "--flow-window",
                str(window),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
    finally:
        twin.send_signal(signal.SIGINT)
        out = twin.communicate(timeout=120)[0]
    return pub.stdout + pub.stderr, pub.returncode, out, twin.returncode


def _twin_counts(out: str) -> tuple[int, int]:
    m = re.search(r"hqm twin: (\d+) obs from .* dropped (\d+)", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


def test_paced_publisher_gets_every_obs_answered() -> None:
    pub_out, pub_rc, twin_out, twin_rc = _run(window=128)
    accepted, dropped = _twin_counts(twin_out)
    assert pub_rc == 0, pub_out
    assert "paced by 1 consumers" in pub_out and "dropped by consumers 0" in pub_out
    assert (accepted, dropped) == (SECTIONS * STEPS, 0), twin_out
    assert twin_rc == 0, twin_out
    # the summary says how many obs each shed level trained (all of them, over the levels)
    m = re.search(r"obs per shed level: 0 (\d+), 1 (\d+), 2 (\d+), 3 (\d+), 4 (\d+)", twin_out)
    assert m and sum(map(int, m.groups())) == SECTIONS * STEPS, twin_out


@pytest.mark.parametrize("window", [0])
def test_unpaced_overload_is_counted_not_silent(window: int) -> None:
    _pub_out, _pub_rc, twin_out, twin_rc = _run(window=window)
    accepted, dropped = _twin_counts(twin_out)
    assert dropped > 0, twin_out  # the inbox of 300 cannot hold an 8,000-obs burst
    assert accepted + dropped == SECTIONS * STEPS, twin_out
    assert twin_rc == 1 and "samples dropped" in twin_out


def test_wait_consumers_expect_waits_for_that_many_and_no_more() -> None:
    """``expect``: the gate waits until that many consumers acknowledged — the second
    comes 0.3 s after the first and is still counted — and ``expect=0`` does not wait."""
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    with (
        bus.open_session(bus.BusOptions(listen=(ep,))) as s_cons,
        bus.open_session(bus.BusOptions(connect=(ep,))) as s_pub,
    ):
        gate = CreditGate(s_pub, window=8)
        assert gate.wait_consumers(5.0, expect=0) == 0  # nobody yet, and no wait for one
        acks = [AckPublisher(s_cons, "twin")]
        late = threading.Timer(0.3, lambda: acks.append(AckPublisher(s_cons, "recorder")))
        late.start()
        try:
            assert gate.wait_consumers(10.0, expect=2) == 2
        finally:
            late.join()
            for a in acks:
                a.close()
            gate.close()


def test_poked_ack_publisher_heartbeats_while_idle_and_reports_what_moved() -> None:
    """``poked`` (the twin's): idle, the ack thread sleeps until a poke or its heartbeat —
    heartbeats still come, a poked change goes out, an unpoked one at the next heartbeat at
    the latest, and closing says so; a producer's gate sees the consumer's counts."""
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    with (
        bus.open_session(bus.BusOptions(listen=(ep,))) as s_cons,
        bus.open_session(bus.BusOptions(connect=(ep,))) as s_pub,
    ):
        seen: list[dict] = []
        cv = threading.Condition()

        def on_ack(sample) -> None:
            with cv:
                seen.append(json.loads(sample.payload.to_bytes()))
                cv.notify_all()

        sub = s_pub.declare_subscriber("hqm-flow/*", on_ack)
        gate = CreditGate(s_pub, window=8)
        box: list[int] = []
        ack = AckPublisher(s_cons, "twin", backlog=box.__len__, poked=True)
        try:
            with cv:  # idle from the start: heartbeats (every 0.2 s) still come
                assert cv.wait_for(lambda: len(seen) >= 4, timeout=30), seen
            ack.processed = 5
            ack.poke()
            with cv:
                assert cv.wait_for(lambda: any(d["processed"] == 5 for d in seen), timeout=30)
            box.append(1)  # moved without a poke: reported by the next heartbeat
            with cv:
                assert cv.wait_for(lambda: any(d["backlog"] == 1 for d in seen), timeout=30)
            ack.processed, ack.dropped = 9, 2
            ack.poke()
            with cv:
                assert cv.wait_for(
                    lambda: any((d["processed"], d["dropped"]) == (9, 2) for d in seen),
                    timeout=30,
                )
            assert gate.wait_consumers(10.0, expect=1) == 1
        finally:
            ack.close()
        with cv:
            assert cv.wait_for(lambda: any(d.get("closing") for d in seen), timeout=30)
        assert all(d["consumer"] == ack.id and d["role"] == "twin" for d in seen)
        sub.undeclare()
        gate.close()
