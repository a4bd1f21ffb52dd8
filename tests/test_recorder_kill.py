"""``hqm record`` as a real subprocess: SIGTERM/SIGINT close the file, kill -9 loses <= ~1 s."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import Obs
from mcap.reader import make_reader
from zenoh_util import wait_until

HQM = [sys.executable, "-m", "hqm_twin.cli"]
RATE = 1000  # msg/s published while the recorder is signalled
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


class PacedPublisher:
    """Publishes obs seq 0, 1, 2 ... at RATE msg/s on its own thread until stopped."""

    def __init__(self, session: zenoh.Session, key: str = "hqm/s1/obs") -> None:
        self.pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent = 0
        self.sent_at: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> PacedPublisher:
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            i = self.sent
            obs = Obs("kill-run", "s1", i, i, 1.0, 0, 0, i % 50, 0, 4, 100.0, 1000.0)
            self.pub.put(obs.encode())
            self.sent = i + 1
            self.sent_at.append(time.monotonic())
            delay = t0 + self.sent / RATE - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(10)
        return self.sent


def start_recorder(tmp_path: Path, port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            *HQM,
            "record",
            "--out",
            str(tmp_path / "run.mcap"),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--summary-json",
            str(tmp_path / "summary.json"),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=ENV,
        text=True,
    )


@pytest.fixture
def publisher_session():
    port = free_port()
    session = open_session(BusOptions("peer", (f"tcp/127.0.0.1:{port}",), ()))
    yield port, session
    session.close()


def connected_publisher(proc: subprocess.Popen, session: zenoh.Session) -> PacedPublisher:
    pub = PacedPublisher(session)
    matched = wait_until(lambda: pub.pub.matching_status.matching or proc.poll() is not None, 30)
    if not (matched and proc.poll() is None):
        proc.kill()
        _out, err = proc.communicate()
        pytest.fail(f"recorder never subscribed (rc={proc.returncode}): {err}")
    return pub


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_mid_stream_leaves_an_indexed_complete_file(tmp_path, publisher_session, sig):
    port, session = publisher_session
    proc = start_recorder(tmp_path, port)
    pub = connected_publisher(proc, session).start()
    assert wait_until(lambda: pub.sent >= RATE, 10)  # ~1 s of stream
    proc.send_signal(sig)  # while the publisher keeps going
    out, err = proc.communicate(timeout=30)
    sent = pub.stop()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert f"stopped by {sig.name}" in out

    path = tmp_path / "run.mcap"
    with open(path, "rb") as f:  # mcap's seeking reader: footer, summary, indexes all there
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        n_lib = sum(1 for _ in reader.iter_messages())
    assert summary.statistics.message_count == n_lib
    rec = open_recording(path)
    assert rec.complete
    seqs = [json.loads(m.data)["seq"] for m in rec.messages()]
    assert seqs == list(range(len(seqs)))  # a gap-free prefix of what was sent
    assert RATE <= len(seqs) <= sent
    stats = json.loads((tmp_path / "summary.json").read_text())
    assert stats["messages"] == len(seqs) == n_lib
    assert stats["gaps"] == 0 and stats["stopped_by"] == sig.name


def test_kill_9_loses_at_most_about_one_second(tmp_path, publisher_session):
    port, session = publisher_session
    proc = start_recorder(tmp_path, port)
    pub = connected_publisher(proc, session).start()
    assert wait_until(lambda: pub.sent >= int(2.5 * RATE), 15)
    sent_before_kill = pub.sent
    t_kill = time.monotonic()
    proc.kill()  # SIGKILL: no handler runs, no footer is written
    proc.communicate(timeout=10)
    pub.stop()

    rec = open_recording(tmp_path / "run.mcap")
    assert not rec.complete
    seqs = [json.loads(m.data)["seq"] for m in rec.messages()]
    assert seqs == list(range(len(seqs)))
    lost = sent_before_kill - len(seqs)
    # Lost: the open chunk (closed once its oldest message is 1 s old, checked every 0.1 s)
    # plus what was in flight. Everything sent 1.5 s before the kill must be on disk.
    older = sum(1 for t in pub.sent_at[:sent_before_kill] if t <= t_kill - 1.5)
    assert older > RATE // 2
    assert len(seqs) >= older, f"lost {lost} of {sent_before_kill}"
    assert lost <= 1.5 * RATE
    assert rec.recovery.messages == len(seqs)
    assert rec.metadata["hqm.run"]["key_expr"] == "hqm/**"
    print(f"kill -9: sent {sent_before_kill}, recovered {len(seqs)}, lost {lost}")


def test_duration_meta_and_attachments(tmp_path, publisher_session):
    port, session = publisher_session
    scenario = tmp_path / "stationary.toml"
    scenario.write_bytes(b'name = "stationary"\nseed = 1\n')
    proc = start_recorder(
        tmp_path,
        port,
        "--duration",
        "2",
        "--meta",
        "scenario=stationary",
        "--meta",
        "seed=1",
        "--attach",
        str(scenario),
    )
    pub = connected_publisher(proc, session).start()
    out, err = proc.communicate(timeout=30)
    pub.stop()
    assert proc.returncode == 0, err
    assert "stopped by duration" in out
    rec = open_recording(tmp_path / "run.mcap")
    assert rec.complete and rec.message_count > 0
    assert rec.metadata["hqm.run"] == {
        "key_expr": "hqm/**",
        "scenario": "stationary",
        "seed": "1",
        "duration": "2",
    }
    assert rec.attachments == [
        ("stationary.toml", "application/toml", b'name = "stationary"\nseed = 1\n')
    ]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*HQM, *args], capture_output=True, text=True, env=ENV, timeout=60)


def test_user_errors_are_one_line(tmp_path):
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"keep me")
    cases = [
        (["record", "--out", str(existing)], "exists (use --force"),
        (["record", "--out", str(tmp_path / "a.mcap"), "--meta", "novalue"], "expected KEY=VALUE"),
        (["record", "--out", str(tmp_path / "a.mcap"), "--attach", "/no/such"], "--attach"),
        (["record", "--out", str(tmp_path / "a.mcap"), "--key", "hqm//x"], "--key"),
        (["record", "--out", str(tmp_path / "nodir" / "a.mcap")], "does not exist"),
        (["record", "--out", str(tmp_path / "a.mcap"), "--duration", "0"], "positive"),
    ]
    for args, needle in cases:
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert existing.read_bytes() == b"keep me"
    assert not (tmp_path / "a.mcap").exists()


def test_write_failure_mid_stream_is_one_line_and_never_stalls_the_bus(tmp_path, publisher_session):
    """A file size limit (RLIMIT_FSIZE: writes fail with EFBIG, as on a full disk) hit
    mid-stream: the recorder says so in one line and exits 1, the publisher is never blocked,
    and what was written before reads back."""
    import resource

    port, session = publisher_session
    limit = 64_000

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = subprocess.Popen(
        [*HQM, "record", "--out", str(tmp_path / "run.mcap"), "--listen",
         f"tcp/127.0.0.1:{port}", "--quiet", "--flush-interval", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, text=True,
        preexec_fn=limit_file_size,
    )  # fmt: skip
    pub = connected_publisher(proc, session)
    noise = os.urandom(150).hex()  # incompressible: the limit is reached quickly
    t0 = time.monotonic()
    for i in range(3000):
        pub.pub.put(json.dumps({"seq": i, "run_id": "full", "pad": noise}).encode())
    put_s = time.monotonic() - t0
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert "Traceback" not in err
    assert "NOT in the file" in out and "stopped by error" in out, out
    assert "gap" not in err  # the samples that could not be written were still counted
    lines = [line for line in err.splitlines() if line.startswith("hqm record: cannot")]
    assert len(lines) == 1 and "File too large" in lines[0], err
    assert put_s < 10  # BLOCK congestion control never stalled on a broken recorder
    rec = open_recording(tmp_path / "run.mcap")
    assert (tmp_path / "run.mcap").stat().st_size <= limit
    seqs = [json.loads(m.data)["seq"] for m in rec.messages()]
    assert seqs == list(range(len(seqs))) and len(seqs) > 0
    assert f"wrote {tmp_path / 'run.mcap'}: {len(seqs)} messages" in out  # says the truth


def test_zenoh_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    for cfg in (bad, tmp_path / "missing.json5"):
        r = run_cli("record", "--out", str(tmp_path / "a.mcap"), "--zenoh-config", str(cfg))
        assert r.returncode == 1, r.stderr
        assert r.stderr.startswith(f"hqm record: zenoh config {cfg}")
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "a.mcap").exists()
