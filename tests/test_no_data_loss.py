"""No verb loses or mixes data (issue 15, point 1): one test per trap.

- ``hqm replay X --out X`` is refused and X survives byte for byte; an existing output is
  refused without ``--force`` and replaced with it.
- a run folder survives a failed ``hqm run --force`` (the viewer cannot start), and an existing
  run folder is refused without ``--force``;
- two concurrent ``hqm run``s and a stray ``hqm publish --synthetic`` on the shared default
  port stay apart (each run's recording holds its own steps once, nothing else);
- ``hqm record --force`` over an existing recording replaces it only when it succeeds.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from hqm_twin.bus.session import free_port
from hqm_twin.replay.reader import open_recording

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"
HQM = [sys.executable, "-m", "hqm_twin.cli"]


def hqm(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*HQM, *args], capture_output=True, text=True, timeout=300, env=env)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_replay_out_equal_to_input_is_refused_and_the_input_survives(tmp_path: Path) -> None:
    rec = tmp_path / "x.mcap"
    shutil.copy(GOLDEN, rec)
    before = rec.read_bytes()
    (tmp_path / "link.mcap").symlink_to(rec)
    for out in (str(rec), str(tmp_path / "." / "x.mcap"), str(tmp_path / "link.mcap")):
        p = hqm("replay", str(rec), "--out", out, "--force")
        assert p.returncode == 2, p.stderr
        assert "is the input" in p.stderr and "Traceback" not in p.stderr
    assert rec.read_bytes() == before
    assert open_recording(rec).message_count > 0


def test_replay_out_refuses_an_existing_output_without_force(tmp_path: Path) -> None:
    out = tmp_path / "whatif" / "w.mcap"
    out.parent.mkdir()
    out.write_bytes(b"precious")
    p = hqm("replay", str(GOLDEN), "--out", str(out), "--set", "objective=J1")
    assert p.returncode == 2 and "--force" in p.stderr, p.stderr
    assert out.read_bytes() == b"precious"
    p = hqm("replay", str(GOLDEN), "--out", str(out), "--set", "objective=J1", "--force")
    assert p.returncode == 0, p.stderr
    assert open_recording(out).complete
    assert json.loads((out.parent / "summary.json").read_text())["messages"]["pred"] > 0
    assert not [q for q in out.parent.iterdir() if q.name.endswith(".partial")]


def test_run_refuses_an_existing_run_folder_without_force(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    p = hqm("run", "--duration", "20", "--out", str(out))
    assert p.returncode == 2 and "--force" in p.stderr, p.stderr
    assert snapshot(out) == {"summary.json": b"{}"}


def test_a_failed_run_leaves_the_folder_as_it_was(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(GOLDEN, out / "run.mcap")
    (out / "run.rrd").write_bytes(b"old rrd")
    (out / "summary.json").write_text('{"old": true}')
    before = snapshot(out)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    # no display: spawning the viewer fails after the recorder has started
    args = ("run", "--upstream", "1500", "--duration", "20", "--viewer", "--force", "--out")
    p = hqm(*args, str(out), env=env)
    assert p.returncode != 0
    assert "display" in p.stderr, p.stderr
    assert snapshot(out) == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["run"]  # no partial folder left


@pytest.mark.slow
def test_concurrent_runs_and_a_stray_publisher_stay_apart(tmp_path: Path) -> None:
    # a stray synthetic publisher on the shared default (7447, as `hqm publish` in another
    # terminal would be), started first so that it is there when the runs start
    stray = subprocess.Popen(
        [*HQM, "publish", "--synthetic", "2", "--duration", "600", "--realtime", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        runs = []
        for seed in (1, 2):
            cmd = [*HQM, "run", "--upstream", "1500", "--duration", "60", "--no-rrd", "--quiet",
                   "--seed", str(seed),
                   "--out", str(tmp_path / f"r{seed}")]  # fmt: skip
            runs.append(
                subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            )
        results = [r.communicate(timeout=300) for r in runs]
        for r, (out, err) in zip(runs, results, strict=True):
            assert r.returncode == 0, out + err
    finally:
        stray.send_signal(signal.SIGINT)
        try:
            stray.wait(timeout=20)
        except subprocess.TimeoutExpired:
            stray.kill()
            stray.wait()
    for seed in (1, 2):
        s = json.loads((tmp_path / f"r{seed}" / "summary.json").read_text())
        assert all(s["checks"].values()), s["checks"]
        rec = open_recording(tmp_path / f"r{seed}" / "run.mcap")
        sections = {m.section for m in rec.messages() if m.kind == "obs"}
        assert sections == {"stationary"}
        run_ids = {json.loads(m.data)["run_id"] for m in rec.messages() if m.kind == "obs"}
        assert run_ids == {f"stationary-s{seed}"}
        assert rec.topic_counts["hqm/stationary/obs"] == 60


def test_record_force_keeps_the_old_file_until_the_new_one_is_done(tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    shutil.copy(GOLDEN, out)
    before = out.read_bytes()
    port = free_port()
    p = hqm("record", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}")
    assert p.returncode == 2 and "--force" in p.stderr
    proc = subprocess.Popen(
        [*HQM, "record", "--out", str(out), "--force", "--quiet",
         "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        # while it records, the old file is untouched
        line = proc.stderr.readline()
        assert "recording" in line, line
        assert out.read_bytes() == before
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=20)
    assert out.read_bytes() == before  # killed: the old recording is still there
    for q in tmp_path.glob(".live.mcap.*.partial"):
        q.unlink()
    proc = subprocess.Popen(
        [*HQM, "record", "--out", str(out), "--force", "--quiet",
         "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert "recording" in proc.stderr.readline()
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=30)
    assert proc.returncode == 0
    rec = open_recording(out)
    assert rec.complete and rec.message_count == 0  # the new, empty recording replaced it
    assert not list(tmp_path.glob("*.partial"))


def test_view_save_refuses_an_existing_rrd_and_its_input(tmp_path: Path) -> None:
    rrd = tmp_path / "v.rrd"
    rrd.write_bytes(b"old rrd")
    p = hqm("view", str(GOLDEN), "--save", str(rrd))
    assert p.returncode == 2 and "--force" in p.stderr
    assert rrd.read_bytes() == b"old rrd"
    rec = tmp_path / "x.mcap"
    shutil.copy(GOLDEN, rec)
    p = hqm("view", str(rec), "--save", str(rec), "--force")
    assert p.returncode == 2 and "is the input" in p.stderr
    assert rec.read_bytes() == GOLDEN.read_bytes()
    p = hqm("view", str(GOLDEN), "--save", str(rrd), "--force")
    assert p.returncode == 0, p.stderr
    assert rrd.read_bytes()[:3] == b"RRF"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["v.rrd", "x.mcap"]
    plain = tmp_path / "plain"
    plain.write_bytes(b"")  # the mode a plain open() gives, not the temporary file's 0600
    assert rrd.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
