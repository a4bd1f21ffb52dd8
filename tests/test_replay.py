"""Replay: the golden recording verifies bit for bit, a changed payload is named, a killed
run replays what it holds, and re-publishing into a live twin reproduces its outputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.recorder.service import Recorder
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import publish, twin_config_of, verify
from hqm_twin.twin.core import TwinCore, drive
from zenoh_util import Collector, loopback_pair, wait_matching

GOLDEN = Path(__file__).parent / "golden"
HQM = [sys.executable, "-m", "hqm_twin.cli"]


def _golden_dump() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (GOLDEN / "twin_outputs.jsonl").read_text().splitlines():
        d = json.loads(line)
        out.setdefault(d["topic"], []).append(d["payload"])
    return out


def test_golden_verifies_and_matches_its_dump() -> None:
    r = verify(GOLDEN / "run.mcap")
    assert r.identical, r.difference and r.difference.describe()
    dump = _golden_dump()
    assert r.compared == sum(len(v) for v in dump.values()) == 3 * 180
    rec = open_recording(GOLDEN / "run.mcap")
    replayed: dict[str, list[str]] = {}
    obs = ((m.topic, m.data) for m in rec.messages() if m.kind == "obs")
    drive(
        TwinCore(twin_config_of(rec)),
        obs,
        lambda k, p: replayed.setdefault(k, []).append(p.decode()),
    )
    assert replayed == dump


def _copy_with_change(src: Path, dst: Path, topic: str, index: int) -> None:
    rec = open_recording(src)
    seen = 0
    with McapRecorder(dst, metadata=rec.metadata) as w:
        for m in rec.messages():
            data = m.data
            if m.topic == topic:
                if seen == index:
                    d = json.loads(data)
                    d["m_hat"] = d["m_hat"] + 0.5
                    data = json.dumps(d, separators=(",", ":")).encode()
                seen += 1
            w.write(m.topic, data, m.log_time_ns, m.publish_time_ns)


def test_altered_payload_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "altered.mcap"
    _copy_with_change(GOLDEN / "run.mcap", bad, "hqm/stationary/pred", 100)
    r = verify(bad)
    assert not r.identical and r.difference is not None
    d = r.difference
    assert (d.topic, d.index, d.t, d.field) == ("hqm/stationary/pred", 100, 100, "m_hat")
    assert d.recorded == d.replayed + 0.5
    p = subprocess.run([*HQM, "replay", str(bad), "--verify"], capture_output=True, text=True)
    assert p.returncode == 1
    assert "hqm/stationary/pred" in p.stdout and "t=100" in p.stdout and "m_hat" in p.stdout
    ok = subprocess.run(
        [*HQM, "replay", str(GOLDEN / "run.mcap"), "--verify"], capture_output=True, text=True
    )
    assert ok.returncode == 0 and ok.stdout.startswith("identical: 540 messages")


def test_foreign_file_is_a_clear_error(tmp_path: Path) -> None:
    f = tmp_path / "x.mcap"
    f.write_text("not an mcap file\n")
    p = subprocess.run([*HQM, "replay", str(f), "--verify"], capture_output=True, text=True)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and str(f) in p.stderr


def test_killed_run_replays_what_it_holds(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            *HQM,
            "run",
            "--upstream",
            "1500",
            "--duration",
            "600",
            "--realtime",
            "60",
            "--out",
            str(out),
            "--no-rrd",
            "--quiet",
            "--listen",
            f"tcp/127.0.0.1:{bus.free_port()}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    mcap = out / "run.mcap"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if mcap.exists() and mcap.stat().st_size > 60_000:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    rec = open_recording(mcap)
    assert not rec.complete
    n_obs = sum(1 for m in rec.messages() if m.kind == "obs")
    assert 30 < n_obs < 600
    r = verify(mcap)
    assert r.identical, r.difference and r.difference.describe()
    assert r.compared >= 3 * (n_obs - 30)  # the last chunk may hold fewer outputs than obs
    p = subprocess.run([*HQM, "replay", str(mcap), "--verify"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "incomplete" in p.stderr and "Traceback" not in p.stderr


def test_publish_rate_max_into_live_twin_reproduces_outputs(tmp_path: Path) -> None:
    golden = open_recording(GOLDEN / "run.mcap")
    cfg = twin_config_of(golden)
    listen, connect = loopback_pair()
    with (
        zenoh.open(bus.make_config(listen)) as s_rec,
        zenoh.open(bus.make_config(connect)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_pub,
    ):
        rec = Recorder(s_rec, tmp_path / "again.mcap").start()
        up = Collector(s_pub, "hqm/_twin/status")
        # a probe only s_pub subscribes to: once s_twin sees it, it sees `up` (declared first)
        probe = Collector(s_pub, "hqm-probe/pub")
        wait_matching(s_twin.declare_publisher("hqm-probe/pub"))
        probe.close()
        svc = TwinService(s_twin, cfg).start()
        # the twin's first status comes after its subscriber's declaration on the same link
        assert up.wait(lambda s: len(s) > 0, timeout=30)
        up.close()
        s = publish(s_pub, GOLDEN / "run.mcap", rate=None, topics=["hqm/*/obs"])
        assert s["sent"] == 180
        assert rec.wait_for({"hqm/stationary/policy": 180}, timeout=30)
        svc.stop()
        rec.stop()
    dump = _golden_dump()
    again: dict[str, list[str]] = {}
    for m in open_recording(tmp_path / "again.mcap").messages():
        if m.kind in ("pred", "params", "policy"):
            again.setdefault(m.topic, []).append(m.data.decode())
    assert again == dump
