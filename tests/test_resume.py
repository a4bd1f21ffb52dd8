"""``hqm twin --resume``: kill -9 a live twin (a real process on real zenoh) at several steps,
start it again with ``--resume run.mcap`` (the file a live ``hqm record`` is writing), and the
whole output stream is byte for byte that of a twin that never stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import PHASE_STEPS, TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from zenoh_util import Collector, PacedCorridor, loopback_pair, wait_until

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", "CI": "1"}
STEPS = 330
RATE = 10.0  # steps per second: a resumed twin is live again within ~40 steps
SECTIONS = 2
KILL_AT = (0, 58, 121, 200)  # first step; just before 60 and after 120 (snapshots); mid-window
OUTS = ("pred", "params", "policy", "state")


def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*HQM, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, text=True
    )


def Paced(session: zenoh.Session) -> PacedCorridor:
    return PacedCorridor(session, SECTIONS, STEPS, 11, RATE, "resume-run")


def _max_t(col: Collector) -> int:
    ts = [json.loads(p)["t"] for p in col.of("/pred")]
    return max(ts, default=-1)


@pytest.fixture
def bus_port():
    port = free_port()
    yield port


@pytest.mark.parametrize("source", ["file", "bus"])
def test_kill_9_and_resume_is_byte_identical(tmp_path: Path, bus_port: int, source: str) -> None:
    port = bus_port
    mcap = tmp_path / "run.mcap"
    rec = _spawn("record", "--out", str(mcap), "--listen", f"tcp/127.0.0.1:{port}", "--quiet")
    session = open_session(BusOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    procs: list[subprocess.Popen] = [rec]
    try:
        status = Collector(session, "hqm/_twin/status")
        preds = Collector(session, "hqm/*/pred")
        # --shed-lag off: the outputs are compared with a core that never sheds (a loaded
        # machine would otherwise shed, and the recording would hold other, recorded, levels)
        twin_args = (
            "twin", "--connect", f"tcp/127.0.0.1:{port}", "--status-interval", "0.2",
            "--shed-lag", "off",
        )  # fmt: skip

        def start_twin(*extra: str) -> subprocess.Popen:
            n = len(status.samples)
            p = _spawn(*twin_args, *extra)
            procs.append(p)
            up = status.wait(lambda s: len(s) > n, 60)
            assert up and p.poll() is None, p.communicate()[1] if p.poll() is not None else ""
            return p

        twin = start_twin()
        assert wait_until(mcap.exists, 30) and rec.poll() is None, rec.communicate()
        pub = Paced(session)
        assert wait_until(lambda: pub.pubs[-1].matching_status.matching, 30)
        pub.start()
        killed_at = []
        reports: list[str] = []
        for k in KILL_AT:
            assert preds.wait(lambda _s, k=k: _max_t(preds) >= k, 60), f"no pred at t={k}"
            twin.send_signal(signal.SIGKILL)
            reports.append(twin.communicate(timeout=10)[0])
            killed_at.append(_max_t(preds))
            twin = start_twin(*(("--resume", str(mcap)) if source == "file" else ("--resume-bus",)))
        assert preds.wait(lambda _s: _max_t(preds) >= STEPS - 1, 120)
        pub.join(30)
        # every section's last step answered, then stop twin and recorder properly
        wait_until(lambda: len(preds.of("/pred")) >= SECTIONS * STEPS, 30)
        twin.send_signal(signal.SIGTERM)
        out, err = twin.communicate(timeout=30)
        assert twin.returncode == 0, err
        assert "resumed" in out
        reports.append(out)
    finally:
        for p in procs:
            if p.poll() is None and p is not rec:
                p.kill()
            if p is not rec and p.stdout is not None and not p.stdout.closed:
                p.communicate(timeout=10)
        status.close()
        preds.close()
        session.close()
    rec.send_signal(signal.SIGTERM)
    rec.communicate(timeout=30)

    r = open_recording(mcap)
    obs = [(m.topic, m.data) for m in r.messages() if m.kind == "obs"]
    assert len(obs) == SECTIONS * STEPS
    want: dict[str, list[bytes]] = {}
    core = TwinCore(TwinConfig())
    for k, p in obs:
        for ko, po in core.handle(k, p):
            want.setdefault(ko, []).append(po)
    got: dict[str, dict[int, bytes]] = {}
    dups = 0
    dup_t: list[int] = []
    for m in r.messages():
        if m.kind in OUTS:
            seq = json.loads(m.data)["seq"]
            old = got.setdefault(m.topic, {}).get(seq)
            assert old is None or old == m.data, f"{m.topic} seq {seq} published twice, differing"
            dups += old is not None
            if old is not None:
                dup_t.append(json.loads(m.data)["t"])
            got[m.topic][seq] = m.data
    assert sorted(got) == sorted(want)
    for topic, payloads in want.items():
        seqs = sorted(got[topic])
        missing = sorted(set(range(len(payloads))) - set(seqs))
        lines = [x for r in reports for x in r.splitlines() if "resumed" in x]
        assert not missing, f"{topic}: missing seqs {missing[:20]} ({len(missing)}) {lines}"
        assert [got[topic][s] for s in seqs] == payloads, topic
    n_state = sum(len(v) for k, v in want.items() if k.endswith("/state"))
    assert n_state >= SECTIONS * 5
    print(f"killed after t={killed_at}; duplicates {dups}; {sum(map(len, want.values()))} outputs")
    lines = [x for r in reports for x in r.splitlines() if "resumed" in x]
    assert dups == 0, (sorted(set(dup_t))[:10], sorted(set(dup_t))[-10:], lines)


def test_resume_refuses_another_config(tmp_path: Path) -> None:
    cor = make_corridor(1, 130, 3)
    core = TwinCore(TwinConfig())
    path = tmp_path / "r.mcap"
    with McapRecorder(path, metadata={}) as w:
        for t in range(130):
            k, p = key_of(cor[0].name, "obs"), cor[0].obs(t, "x").encode()
            w.write(k, p, t + 1, t + 1)
            for ko, po in core.handle(k, p):
                w.write(ko, po, t + 1, t + 1)
    r = subprocess.run(
        [*HQM, "twin", "--resume", str(path), "--seed", "7", "--duration", "1"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert r.returncode == 1
    assert "another twin config" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _last_state_t(section: str, steps: int, period: float = 60.0) -> int:
    """The t of a section's last snapshot in t < steps (at its own phase of the period)."""
    off = period * (zlib.crc32(section.encode()) % PHASE_STEPS) / PHASE_STEPS
    return max(t for t in range(1, steps) if 0 <= (t - off) % period < 1)


def _all_last(samples, cor, steps: int) -> bool:
    seen = {(str(k).split("/")[1], json.loads(p)["t"]) for k, p in samples}
    return all((s.name, _last_state_t(s.name, steps)) in seen for s in cor)


def test_a_live_twin_answers_its_latest_snapshots() -> None:
    listen, connect = loopback_pair()
    cor = make_corridor(2, 130, 2)
    with open_session(listen) as a, open_session(connect) as b:
        svc = TwinService(a, TwinConfig()).start()
        states = Collector(b, "hqm/*/state")
        pubs = [b.declare_publisher(key_of(s.name, "obs")) for s in cor]
        assert wait_until(lambda: all(p.matching_status.matching for p in pubs), 30)
        for t in range(130):
            for s, p in zip(cor, pubs, strict=True):
                p.put(s.obs(t, "q").encode())
        # two sections, each at least at its phase and 60 s later
        assert states.wait(lambda x: len(x) >= 4 and _all_last(x, cor, 130), 30)
        got = {
            str(r.ok.key_expr): r.ok.payload.to_bytes()
            for r in b.get("hqm/*/state", timeout=10)
            if r.ok is not None
        }
        one = [r.ok for r in b.get("hqm/syn-0001/state", timeout=10) if r.ok is not None]
        svc.stop()
        states.close()
    last = {k: p for k, p in states.samples}
    want = {key_of(s.name, "state"): _last_state_t(s.name, 130) for s in cor}
    assert got == last and {k: json.loads(p)["t"] for k, p in got.items()} == want
    assert [str(r.key_expr) for r in one] == ["hqm/syn-0001/state"]
