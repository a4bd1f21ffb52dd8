"""``hqm info`` on complete, recovered and damaged files; ``hqm recover``'s output read by
the ``mcap`` library's indexed reader (issue 15, point 3)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from mcap.reader import make_reader

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"
HQM = [sys.executable, "-m", "hqm_twin.cli"]


def hqm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*HQM, *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The golden run rewritten in many small chunks: complete, cut short, damaged."""
    d = tmp_path_factory.mktemp("info")
    golden = open_recording(GOLDEN)
    complete = d / "complete.mcap"
    with McapRecorder(
        complete,
        metadata=golden.metadata,
        attachments=[(n, data, mt) for n, mt, data in golden.attachments],
        chunk_size=16_000,
    ) as w:
        for m in golden.messages():
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    data = complete.read_bytes()
    rec = open_recording(complete)
    assert len(rec.chunk_offsets) > 5
    cut = d / "cut.mcap"  # a recorder killed in the middle of writing a chunk
    cut.write_bytes(data[: rec.chunk_offsets[-3] + 100])
    damaged = d / "damaged.mcap"  # bytes flipped inside the fourth chunk
    bad = bytearray(data)
    at = (rec.chunk_offsets[3] + rec.chunk_offsets[4]) // 2  # mid-chunk: the compressed data
    bad[at : at + 8] = b"\xff" * 8
    damaged.write_bytes(bytes(bad))
    return {"complete": complete, "cut": cut, "damaged": damaged}


def test_info_on_a_complete_file(files) -> None:
    p = hqm("info", str(files["complete"]))
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "state:        complete" in out
    assert "sim time:     t 0..179, dt 1 s: 0:00:00 – 0:03:00 (180 s)" in out
    assert "hqm/stationary/obs" in out and "hqm.obs [json]" in out
    assert "zstd:" in out and "chunks" in out
    assert "hqm.twin:" in out and "scenario/stationary.toml  application/toml" in out
    # the road the golden run drove (the 1.5-km road), from hqm.run's scenario config
    assert "road:         1500 m before the section (road.upstream_m), section 1028 m" in out
    info = json.loads(hqm("info", "--json", str(files["complete"])).stdout)[0]
    assert info["state"] == "complete" and info["messages"] == 722
    assert info["road"]["upstream_m"] == 1500.0
    assert info["channels"]["hqm/stationary/pred"]["messages"] == 180


def test_info_on_a_cut_file_says_recovered_and_what_it_cost(files) -> None:
    p = hqm("info", str(files["cut"]))
    assert p.returncode == 0, p.stderr
    assert "state:        recovered: no footer" in p.stdout
    assert "hqm recover" in p.stdout
    info = json.loads(hqm("info", "--json", str(files["cut"])).stdout)[0]
    assert info["state"] == "recovered"
    assert 0 < info["messages"] < 722 and info["bytes_unreadable"] > 0


def test_info_on_a_damaged_file_exits_1_and_names_the_problem(files) -> None:
    p = hqm("info", str(files["damaged"]), str(files["complete"]))
    assert p.returncode == 1
    assert "state:        damaged:" in p.stdout and "chunk" in p.stdout
    assert "state:        complete" in p.stdout  # the other file is still described


def test_info_on_no_recording_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "x.mcap").write_text("{}")
    p = hqm("info", str(tmp_path / "x.mcap"))
    assert p.returncode == 2 and "not an MCAP file" in p.stderr


def test_recover_writes_a_copy_the_mcap_indexed_reader_accepts(files, tmp_path: Path) -> None:
    cut = files["cut"]
    before = cut.read_bytes()
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - mcap's own error types
        list(make_reader(f).iter_messages())  # what third-party readers do with it: refuse
    ours = [
        (m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in open_recording(cut).messages()
    ]
    out = tmp_path / "fixed.mcap"
    p = hqm("recover", str(cut), "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert f"recovered {len(ours)} messages" in p.stdout
    assert cut.read_bytes() == before  # the input is never touched
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(ours)
        assert summary.chunk_indexes
        got = [
            (ch.topic, m.log_time, m.publish_time, m.data)
            for _s, ch, m in reader.iter_messages(log_time_order=False)
        ]
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
        atts = [a.name for a in reader.iter_attachments()]
    assert got == ours
    assert json.loads(meta["hqm.twin"]["config"])["seed"] == 1
    assert meta["hqm.recover"]["source_complete"] == "false"
    assert atts == ["scenario/stationary.toml"]
    # the copy is complete for us too, says where it came from, and verifies what it holds
    p = hqm("info", str(out))
    assert "made by hqm recover from" in p.stdout
    p = hqm("replay", str(out), "--verify")
    assert p.returncode == 0, p.stdout + p.stderr
    # not over itself, not over an existing file without --force
    assert hqm("recover", str(cut), "--out", str(cut)).returncode == 2
    assert hqm("recover", str(cut), "--out", str(out)).returncode == 2
    assert hqm("recover", str(cut), "--out", str(out), "--force").returncode == 0
