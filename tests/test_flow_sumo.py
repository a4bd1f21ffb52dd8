"""Credit pacing of the SUMO publisher (issue 16, point 1): ``hqm publish --scenario`` at
full speed into a real ``hqm twin`` and a real ``hqm record`` (separate processes, a private
loopback port) is paced by both, and every obs is answered and recorded.

The twin's inbox (100 samples) is far below the run's 300 obs and the window (32) below it:
with the twin's and the recorder's acks the publisher never runs further ahead than that.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording

HQM = [sys.executable, "-m", "hqm_twin.cli"]
STEPS = 300  # stationary: dt 1 s, five simulated minutes


def _wait_line(proc: subprocess.Popen[str], word: str) -> str:
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if word in line:
            return line
    raise AssertionError("".join(seen))


def test_paced_sumo_publish_into_twin_and_recorder_delivers_all(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    env = {**os.environ, "CI": "1"}
    twin = subprocess.Popen(
        [*HQM, "twin", "--listen", ep, "--inbox", "100"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    rec_json = tmp_path / "rec.json"
    rec = subprocess.Popen(
        [*HQM, "record", "--out", str(tmp_path / "r.mcap"), "--connect", ep, "--quiet",
         "--summary-json", str(rec_json)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        _wait_line(twin, "serving")
        _wait_line(rec, "recording")
        pub_json = tmp_path / "pub.json"
        pub = subprocess.run(
            [*HQM, "publish", "--scenario", "stationary", "--upstream", "1500",
             "--duration", str(STEPS), "--connect", ep, "--flow-window", "32", "--no-progress",
             "--no-control", "--summary-json", str(pub_json)],
            capture_output=True, text=True, timeout=300, env=env,
        )  # fmt: skip
    finally:
        for p in (twin, rec):
            p.send_signal(signal.SIGINT)
        twin_out, twin_err = twin.communicate(timeout=120)
        rec.communicate(timeout=120)
    assert pub.returncode == 0, pub.stdout + pub.stderr
    flow = json.loads(pub_json.read_text())["flow"]
    assert flow["paced"] and flow["consumers"] == 2, flow  # the twin and the recorder
    assert flow["consumers_lost"] == flow["consumer_dropped"] == flow["outstanding"] == 0
    assert "paced by 2 consumers" in pub.stdout, pub.stdout

    m = re.search(r"hqm twin: (\d+) obs from .* dropped (\d+)", twin_out)
    assert m, twin_out + twin_err
    assert (int(m.group(1)), int(m.group(2))) == (STEPS, 0), twin_out
    assert twin.returncode == 0 and rec.returncode == 0, twin_err

    rs = json.loads(rec_json.read_text())
    assert rs["overflow"] == 0 and rs["error"] is None, rs
    kinds = [m.kind for m in open_recording(tmp_path / "r.mcap").messages()]
    for kind in ("obs", "pred", "params", "policy"):
        assert kinds.count(kind) == STEPS, (kind, kinds.count(kind))
