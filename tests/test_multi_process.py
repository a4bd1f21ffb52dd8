"""A live twin in four processes (issue 15, point 2): ``hqm record``, ``hqm twin``,
``hqm view --live`` and ``hqm publish`` in separate processes, as in four terminals. The twin
announces its config, seed and version on the bus; the recorder stores them, so
``hqm replay --verify`` of that recording needs nothing but the file."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import PHASE_STEPS
from hqm_twin.twin.messages import decode
from zenoh_util import Collector

HQM = [sys.executable, "-m", "hqm_twin.cli"]
STEPS = 120


def _stop(proc: subprocess.Popen, sig: int = signal.SIGINT) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def _announced(session, timeout: float = 60.0) -> list[bytes]:
    """Ask the bus for twin announcements until one answers (the twin is up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = [r.ok.payload.to_bytes() for r in session.get("hqm/*/announce", timeout=1.0) if r.ok]
        if got:
            return got
        time.sleep(0.2)
    return []


@pytest.mark.slow
def test_four_process_recording_verifies_with_no_flags(tmp_path: Path) -> None:
    port = bus.free_port()
    listen = ["--listen", f"tcp/127.0.0.1:{port}"]
    connect = ["--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "live.mcap"
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen(
            [*HQM, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        procs.append(p)
        return p

    try:
        rec = start("record", "--out", str(out), "--quiet", *listen)
        assert "recording" in rec.stderr.readline()
        # never shed: on a loaded machine the twin's lag would reach level 4, which defers
        # its snapshots (SNAPSHOT_DEFER) and makes the state count below the load's
        twin = start("twin", "--config", "paper", "--seed", "3", "--shed-lag", "off", *connect)
        view = start("view", "--live", "--save", str(tmp_path / "live.rrd"), *connect)
        with zenoh.open(bus.make_config(bus.BusOptions(connect=(f"tcp/127.0.0.1:{port}",)))) as s:
            announced = _announced(s)
            assert announced, "the twin answers queries for its announcement"
            a = decode(announced[0], expected="announce")
            assert a.seed == 3 and json.loads(a.config)["trainer"]["objective"] == "J1"
            preds = Collector(s, "hqm/*/pred")
            pub = start(
                "publish", "--upstream", "1500", "--duration", str(STEPS), "--no-progress", *connect
            )
            _, err_pub = pub.communicate(timeout=300)
            assert pub.returncode == 0, err_pub
            assert preds.wait(lambda xs: len(xs) >= STEPS, timeout=120), len(preds.samples)
            preds.close()
        _stop(twin)
        _stop(view)
        _, rec_err = _stop(rec)
        assert rec.returncode == 0, rec_err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    r = open_recording(out)
    assert r.complete
    assert json.loads(r.metadata["hqm.twin"]["config"])["trainer"]["rule"] == "paper"
    assert r.metadata["hqm.twin"]["seed"] == "3"
    assert r.topic_counts["hqm/stationary/obs"] == STEPS
    # the twin's snapshots (snapshot_s 60 at the section's phase, in the announced config)
    # verify too: one at the phase's first time after t = 0, one per 60 s after it
    off = 60.0 * (zlib.crc32(b"stationary") % PHASE_STEPS) / PHASE_STEPS
    states = r.topic_counts.get("hqm/stationary/state", 0)
    assert states == sum(1 for t in range(1, STEPS) if 0 <= (t - off) % 60 < 1) >= 1
    p = subprocess.run(
        [*HQM, "replay", str(out), "--verify"], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.startswith(f"identical: {3 * STEPS + states} messages"), p.stdout
