"""Publisher, twin and recorder in client mode through ``hqm router`` deliver the same stream
as the embedded peer default."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording
from hqm_twin.run import RunOptions, run

HQM = [sys.executable, "-m", "hqm_twin.cli"]


def _payloads(mcap: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for m in open_recording(mcap).messages():
        if m.kind in ("obs", "pred", "params", "policy"):
            out.setdefault(m.topic, []).append(m.data)
    return out


def test_client_mode_through_router_gives_the_same_stream(tmp_path: Path) -> None:
    port = bus.free_port()
    router = subprocess.Popen(
        [*HQM, "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while bus.port_free("127.0.0.1", port):
            assert time.monotonic() < deadline and router.poll() is None, "router not up"
            time.sleep(0.05)
        via = run(
            RunOptions(
                scenario="stationary",
                upstream_m=1500,
                duration_s=120,
                seed=3,
                out=tmp_path / "router",
                rrd=False,
                progress=False,
                bus=bus.BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",)),
            )
        )
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(30)
    peer = run(
        RunOptions(
            scenario="stationary",
            upstream_m=1500,
            duration_s=120,
            seed=3,
            out=tmp_path / "peer",
            rrd=False,
            progress=False,
            bus=bus.BusOptions(listen=(f"tcp/127.0.0.1:{bus.free_port()}",)),
        )
    )
    assert all(via["checks"].values()) and all(peer["checks"].values())
    a, b = _payloads(tmp_path / "router" / "run.mcap"), _payloads(tmp_path / "peer" / "run.mcap")
    assert sorted(a) == sorted(b)
    for topic in a:
        assert len(a[topic]) == 120
        assert a[topic] == b[topic], topic
    assert os.path.getsize(tmp_path / "router" / "run.mcap") > 0
