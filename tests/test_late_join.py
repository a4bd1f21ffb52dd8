"""Restarts seen (issue 16, point 5): a twin that joins a run late says so, and verify of the
recording says what it covered; a rerun of the same publish command is a new run.

Real processes on a private loopback port: ``hqm record`` listens, ``hqm publish`` (the
synthetic corridor at 10x real time) starts, and ``hqm twin`` only after the publisher's
first step.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "CI": "1"}


def _popen(*argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*HQM, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV
    )


def _wait_line(p: subprocess.Popen[str], needle: str) -> str:
    seen = []
    for line in p.stdout:  # bounded: the process ends (or the test's timeout fires)
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"{needle!r} never printed: {''.join(seen)}")


def test_late_twin_is_reported_and_verify_says_what_it_covered(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    out = tmp_path / "late.mcap"
    rec = subprocess.Popen(
        [*HQM, "record", "--out", str(out), "--listen", ep],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    for line in rec.stderr:  # its banner, once it is subscribed
        if "recording" in line:
            break
    pub = _popen(
        "publish", "--synthetic", "2", "--duration", "60", "--realtime", "10", "--connect", ep
    )
    _wait_line(pub, "t=0")  # the run is under way
    twin = _popen("twin", "--connect", ep)
    _wait_line(twin, "serving")
    pub.communicate(timeout=120)
    twin.send_signal(signal.SIGINT)
    twin_out = twin.communicate(timeout=60)[0]
    rec.send_signal(signal.SIGINT)
    rec.communicate(timeout=60)
    assert "joined_late" in twin_out, twin_out
    r = open_recording(out)
    first_pred = next(json.loads(m.data) for m in r.messages() if m.kind == "pred")
    assert first_pred["obs_seq"] > 0  # it did join late
    v = subprocess.run(
        [*HQM, "replay", str(out), "--verify", "--seed", "1"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert v.returncode == 0, v.stdout + v.stderr
    assert "identical" in v.stdout
    assert "the live twin joined at obs seq" in v.stderr


def test_a_rerun_of_the_same_command_is_a_new_run(tmp_path: Path) -> None:
    ids = set()
    for _ in range(2):
        ep = f"tcp/127.0.0.1:{bus.free_port()}"
        out = tmp_path / f"r{len(ids)}.mcap"
        rec = subprocess.Popen(
            [*HQM, "record", "--out", str(out), "--listen", ep],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        for line in rec.stderr:
            if "recording" in line:
                break
        subprocess.run(
            [*HQM, "publish", "--synthetic", "1", "--duration", "5", "--connect", ep],
            capture_output=True,
            env=ENV,
            timeout=120,
            check=True,
        )
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
        ids |= {json.loads(m.data)["run_id"] for m in open_recording(out).messages()}
    assert len(ids) == 2, ids
