"""Damaged files handled like ``mcap recover`` would (issue 16, point 6).

A real multi-chunk recording (the twin's own outputs, many small chunks) with one chunk's
content corrupted (its framing intact), one cut at 70 %, and one cut to 100 bytes. Verify,
publish and view skip the bad chunk, say which (byte range, message count) and go on; a
truncated file is called truncated; no traceback from any of them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import TwinConfig, TwinCore

HQM = [sys.executable, "-m", "hqm_twin.cli"]
STEPS = 400


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("damaged")
    good = d / "good.mcap"
    cfg = TwinConfig(seed=2)
    core = TwinCore(cfg)
    s = make_corridor(1, STEPS, seed=3)[0]
    meta = {"hqm.twin": {"config": json.dumps(cfg.to_dict(), sort_keys=True), "seed": "2"}}
    with McapRecorder(good, metadata=meta, chunk_size=8192) as w:
        for t in range(STEPS):
            o = replace(s.obs(t, "r1"), section="s1")
            ns = 1_000_000_000 * (t + 1)
            w.write(o.key(), o.encode(), ns)
            for k, p in core.handle(o.key(), o.encode()):
                w.write(k, p, ns)
    rec = open_recording(good)
    offsets = rec.chunk_offsets
    assert len(offsets) >= 8, "the fixture needs many chunks"
    data = good.read_bytes()
    bad = bytearray(data)
    at = offsets[len(offsets) // 2] + 120  # inside the chunk's compressed records
    for i in range(32):
        bad[at + i] ^= 0xA5
    (d / "badchunk.mcap").write_bytes(bytes(bad))
    (d / "cut.mcap").write_bytes(bytes(bad[: int(len(bad) * 0.7)]))  # and no footer
    (d / "tiny.mcap").write_bytes(data[:100])
    return {
        "good": good,
        "bad": d / "badchunk.mcap",
        "cut": d / "cut.mcap",
        "tiny": d / "tiny.mcap",
    }


def _hqm(*argv: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        HQM + list(argv),
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "CI": "1"},
        cwd=cwd,
    )


def test_reader_skips_the_bad_chunk_and_says_what_it_held(files) -> None:
    good = open_recording(files["good"])
    n_good = sum(1 for _ in good.messages())
    for name in ("bad", "cut"):
        rec = open_recording(files[name])
        got = sum(1 for _ in rec.messages())
        assert len(rec.skipped) == 1, name
        sk = rec.skipped[0]
        assert sk.messages and sk.messages > 0
        assert sk.end > sk.offset
        if name == "bad":  # complete file: everything but the skipped chunk is read
            assert got == n_good - sk.messages
        assert f"bytes {sk.offset}..{sk.end}" in rec.describe_skipped()[0]


def test_verify_reports_the_skip_and_fails(files) -> None:
    ok = _hqm("replay", str(files["good"]), "--verify")
    assert ok.returncode == 0 and "identical" in ok.stdout, ok.stderr
    for name in ("bad", "cut"):
        r = _hqm("replay", str(files[name]), "--verify")
        assert r.returncode == 1, r.stdout + r.stderr
        assert "skipped (" in r.stderr and "messages): corrupt chunk" in r.stderr
        assert "Traceback" not in r.stderr


def test_truncated_file_is_called_truncated(files) -> None:
    r = _hqm("replay", str(files["tiny"]), "--verify")
    assert r.returncode == 1
    assert "truncated" in r.stderr and "Traceback" not in r.stderr


def test_view_converts_what_is_readable(files, tmp_path: Path) -> None:
    for name in ("bad", "cut", "tiny"):
        out = tmp_path / f"{name}.rrd"
        r = _hqm("view", str(files[name]), "--save", str(out))
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr
        assert out.exists()
        if name != "tiny":
            assert "skipped (" in r.stderr


def test_publish_sends_the_rest_and_fails(files) -> None:
    rec = open_recording(files["bad"])
    expected = sum(1 for _ in rec.messages())
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    got = []
    cv = threading.Condition()

    def on(s: zenoh.Sample) -> None:
        with cv:
            got.append(str(s.key_expr))
            cv.notify_all()

    with zenoh.open(bus.make_config(bus.BusOptions(listen=(ep,)))) as s:
        s.declare_subscriber("hqm/**", on)
        r = _hqm("replay", str(files["bad"]), "--publish", "--rate", "max", "--connect", ep)
        with cv:
            cv.wait_for(lambda: len(got) >= expected, timeout=30)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "skipped (" in r.stderr
    assert f"published {expected} messages" in r.stdout
    assert len(got) == expected
