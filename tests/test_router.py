"""``hqm router`` as a subprocess: clients meet through it and get the stream unchanged."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.recorder.service import Recorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import Obs
from zenoh_util import wait_until

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


class Router:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [*HQM, "router", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait_line(self, needle: str, timeout: float = 30) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                line = self.lines.get(timeout=max(left, 0.01))
            except queue.Empty:
                pytest.fail(f"router said nothing with {needle!r} (rc={self.proc.poll()})")
            if needle in line:
                return line

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self._reader.join(10)
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()

    def stop(self) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=20)
        err = self.proc.stderr.read() if self.proc.stderr else ""
        return self.proc.returncode, err


@pytest.fixture
def router():
    port = free_port()
    r = Router("--listen", f"tcp/127.0.0.1:{port}")
    r.port = port  # type: ignore[attr-defined]
    yield r
    r.close()


def test_clients_meet_through_the_router(tmp_path, router):
    line = router.wait_line("listening on")
    ep = f"tcp/127.0.0.1:{router.port}"
    assert ep in line
    sub_session = open_session(BusOptions("client", (ep,), ()))
    pub_session = open_session(BusOptions("client", (ep,), ()))
    try:
        rec = Recorder(sub_session, tmp_path / "via-router.mcap").start()
        pub = pub_session.declare_publisher(
            "hqm/s1/obs", congestion_control=zenoh.CongestionControl.BLOCK
        )
        assert wait_until(lambda: pub.matching_status.matching, 15), "no match via router"
        sent = [
            Obs("router-run", "s1", i, i, 1.0, 0, 4 * (i % 2), i % 7, 0, 4, 100.0, 1000.0).encode()
            for i in range(500)
        ]
        for p in sent:
            pub.put(p)
        assert rec.wait_for({"hqm/s1/obs": len(sent)}, timeout=15)
        summary = rec.stop()
    finally:
        pub_session.close()
        sub_session.close()
    assert summary["gaps"] == summary["duplicates"] == summary["reorders"] == 0
    msgs = list(open_recording(tmp_path / "via-router.mcap").messages())
    assert [m.data for m in msgs] == sent
    # the router timestamps what it routes: publish_time is zenoh's, just before log_time
    assert all(m.publish_time_ns != m.log_time_ns for m in msgs)
    assert all(abs(m.log_time_ns - m.publish_time_ns) < 5_000_000_000 for m in msgs)
    rc, err = router.stop()
    assert rc == 0, err
    assert "stopped by SIGTERM" in router.wait_line("stopped by")


def test_router_reports_a_busy_port_in_one_line(router):
    router.wait_line("listening on")
    other = subprocess.run(
        [*HQM, "router", "--listen", f"tcp/127.0.0.1:{router.port}"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert other.returncode == 1
    assert "in use" in other.stderr and len(other.stderr.strip().splitlines()) == 1
    bad_mode = subprocess.run(
        [*HQM, "router", "--mode", "peer"], capture_output=True, text=True, env=ENV, timeout=60
    )
    assert bad_mode.returncode == 2 and "router mode" in bad_mode.stderr
