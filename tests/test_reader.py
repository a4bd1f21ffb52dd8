"""hqm_twin.replay.reader: complete files, files cut anywhere, and files that are not recordings."""

from __future__ import annotations

import io
import json

import pytest
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import MAGIC, RecordingError, open_recording
from hqm_twin.twin.messages import Obs, Pred
from mcap.writer import CompressionType, Writer

T0 = 1_700_000_000_000_000_000


def payloads(n: int) -> list[tuple[str, bytes]]:
    out = []
    for i in range(n):
        obs = Obs("r", "s1", i, i, 1.0, 1, 4, 10 + i % 5, 8, 4, 100.0, 1000.0)
        pred = Pred("r", "s1", i, i, 1.0, i, 10.0, 8.0, 10, 8, 0.01, 0.5)
        out.append(("hqm/s1/obs", obs.encode()))
        out.append(("hqm/s1/pred", pred.encode()))
    return out


@pytest.fixture
def recording(tmp_path):
    """A complete recording of 600 messages in several chunks, with the list written."""
    path = tmp_path / "good.mcap"
    sent = payloads(300)
    with McapRecorder(
        path,
        metadata={"hqm.run": {"scenario": "s"}},
        attachments=[("a.toml", b"x = 1\n")],
        chunk_size=8_000,
    ) as w:
        for i, (key, data) in enumerate(sent):
            w.write(key, data, T0 + i * 1_000_000, T0 + i * 1_000_000 - 5)
    return path, sent


def test_complete_file_reads_back_everything(recording):
    path, sent = recording
    rec = open_recording(path)
    assert rec.complete
    msgs = list(rec.messages())
    assert [(m.topic, m.data) for m in msgs] == sent
    assert [m.log_time_ns for m in msgs] == [T0 + i * 1_000_000 for i in range(len(sent))]
    assert all(m.publish_time_ns == m.log_time_ns - 5 for m in msgs)
    assert [m.sequence for m in msgs if m.kind == "obs"] == list(range(1, 301))
    assert {(m.kind, m.section) for m in msgs} == {("obs", "s1"), ("pred", "s1")}
    r = rec.recovery
    assert (r.complete, r.messages, r.tail_cut) == (True, 600, False)
    assert r.chunks > 5
    assert (r.first_log_time_ns, r.last_log_time_ns) == (T0, T0 + 599 * 1_000_000)
    assert rec.topic_counts == {"hqm/s1/obs": 300, "hqm/s1/pred": 300}
    assert [m.topic for m in rec.messages(topics=["hqm/s1/pred"])] == ["hqm/s1/pred"] * 300
    assert (r.first_t, r.last_t) == (0, 299)
    assert "complete: 600 messages" in r.describe() and "t 0..299" in r.describe()


def test_footerless_copy_reads_the_same_messages(recording, tmp_path):
    """The streaming path and the seeking path agree message for message."""
    path, sent = recording
    data = path.read_bytes()
    cut = tmp_path / "nofooter.mcap"
    cut.write_bytes(data[:-8])  # only the closing magic missing: the summary is unusable
    rec = open_recording(cut)
    assert not rec.complete
    assert [(m.topic, m.data) for m in rec.messages()] == sent
    assert rec.metadata["hqm.run"] == {"scenario": "s"}
    assert rec.attachments == [("a.toml", "application/toml", b"x = 1\n")]
    assert set(rec.schemas) == {"obs", "pred"}


def test_cut_anywhere_recovers_a_prefix_and_never_raises_anything_else(recording, tmp_path):
    path, sent = recording
    data = path.read_bytes()
    previous = -1
    cut = tmp_path / "cut.mcap"
    header_end = None
    for size in range(0, len(data), max(1, len(data) // 150)):
        cut.write_bytes(data[:size])
        try:
            rec = open_recording(cut)
        except RecordingError as e:
            assert header_end is None, f"cut at {size} raised after a readable cut: {e}"
            assert str(e).startswith(str(cut))
            continue
        header_end = size
        got = [(m.topic, m.data) for m in rec.messages()]
        assert got == sent[: len(got)]  # a prefix: nothing invented, nothing reordered
        assert len(got) >= previous  # more file, never fewer messages
        assert rec.recovery.messages == len(got)
        if got:  # the payloads' t: the last recovered one is the report's last_t
            assert rec.recovery.last_t == json.loads(got[-1][1])["t"]
        previous = len(got)
    assert header_end is not None and previous > 500


def test_corrupt_chunk_is_skipped_and_reported(recording, tmp_path):
    # like `mcap recover`: a chunk whose content is corrupt but whose framing is intact is
    # skipped (offset, byte range, the messages its indexes list) and the scan goes on
    path, sent = recording
    data = bytearray(path.read_bytes())
    rec = open_recording(path)
    third = rec.chunk_offsets[2]  # the third chunk record
    data[third + 9 + 60] ^= 0xFF  # a byte inside its compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data[:-8]))  # no footer: force the scan
    rec = open_recording(bad)
    got = [m.data for m in rec.messages()]
    assert [s.offset for s in rec.skipped] == [third]
    lost = rec.skipped[0].messages
    assert lost
    assert len(got) + lost == len(sent)
    assert set(got) <= {d for _k, d in sent}
    assert rec.recovery.chunks == len(open_recording(path).chunk_offsets) - 1
    assert "corrupt chunk" in rec.describe_skipped()[0]


def test_a_foreign_unchunked_mcap_reads(tmp_path):
    """Another tool's MCAP: no chunks, no hqm schema. Still readable, kind None."""
    buf = io.BytesIO()
    w = Writer(buf, use_chunking=False, compression=CompressionType.NONE)
    w.start("ros2", "other")
    sid = w.register_schema("pkg/Msg", "ros2msg", b"int32 x")
    cid = w.register_channel("/chatter", "cdr", sid)
    for i in range(3):
        w.add_message(cid, i, bytes([i]), i, i)
    w.finish()
    p = tmp_path / "foreign.mcap"
    p.write_bytes(buf.getvalue())
    rec = open_recording(p)
    got = list(rec.messages())
    assert [(m.topic, m.kind, m.data) for m in got] == [
        ("/chatter", None, bytes([i])) for i in range(3)
    ]
    assert rec.header_profile == "ros2"
    assert rec.schemas == {}  # ros2msg is not a JSON Schema


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"", "empty file"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 100, "not an MCAP file (it looks like a PNG image)"),
        (MAGIC[:4], "cut short inside the MCAP magic"),
        (b'{"v": 1}\n', "not an MCAP file (it looks like JSON text)"),
        (b"hello world, not mcap", "not an MCAP file (it starts with"),
        (MAGIC, "no readable header"),
        (MAGIC + b"\x05" + (30).to_bytes(8, "little") + b"\x00" * 30, "no header after the magic"),
        (MAGIC + bytes(range(256)) * 4, "invalid record"),
    ],
    ids=["empty", "png", "cut-magic", "json", "text", "magic-only", "no-header", "garbage"],
)
def test_foreign_or_corrupt_files_raise_recording_error(tmp_path, content, needle):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError) as e:
        open_recording(p)
    msg = str(e.value)
    assert needle in msg
    assert msg.startswith(str(p)) and "\n" not in msg


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        open_recording(tmp_path / "nope.mcap")
    with pytest.raises(RecordingError, match="is a directory"):
        open_recording(tmp_path)


def test_corrupt_summary_falls_back_to_the_scan(recording, tmp_path):
    path, sent = recording
    data = bytearray(path.read_bytes())
    # the footer's summary_start points somewhere useless: the seeking reader fails
    footer_at = len(data) - 8 - 29
    data[footer_at + 9 : footer_at + 17] = (len(data) - 20).to_bytes(8, "little")
    p = tmp_path / "badsummary.mcap"
    p.write_bytes(bytes(data))
    rec = open_recording(p)
    assert [(m.topic, m.data) for m in rec.messages()] == sent
    assert rec.complete  # the footer is there; only the index could not be used


def test_payload_bytes_are_not_reencoded(tmp_path):
    odd = [b'{"seq":1,  "a": 1.0e0}', b"\xff\xfe binary", b"", json.dumps({"x": "é"}).encode()]
    p = tmp_path / "odd.mcap"
    with McapRecorder(p) as w:
        for i, d in enumerate(odd):
            w.write("hqm/s1/obs", d, T0 + i)
    assert [m.data for m in open_recording(p).messages()] == odd


def test_a_wrong_chunk_crc_is_caught(recording, tmp_path):
    path, _sent = recording
    data = bytearray(path.read_bytes())
    chunk_at = open_recording(path).chunk_offsets[0]
    crc_at = chunk_at + 9 + 24  # start, end, uncompressed size (3 x u64), then the crc
    assert int.from_bytes(data[crc_at : crc_at + 4], "little") != 0
    data[crc_at] ^= 0x01
    p = tmp_path / "crc.mcap"
    p.write_bytes(bytes(data))
    rec = open_recording(p)
    list(rec.messages())  # complete file: found while reading, skipped, reported
    assert [s.offset for s in rec.skipped] == [chunk_at]
    assert "CRC mismatch" in rec.skipped[0].reason
    p.write_bytes(bytes(data[:-8]))
    rec = open_recording(p)  # no footer: the scan skips the bad chunk
    assert [s.offset for s in rec.skipped] == [chunk_at]
    assert "CRC mismatch" in rec.skipped[0].reason


def test_a_summary_without_channels_is_read_by_scanning(tmp_path):
    """Writers may skip repeating channels in the summary; then only a scan knows them."""
    buf = io.BytesIO()
    w = Writer(buf, repeat_channels=False, repeat_schemas=False)
    w.start("", "other")
    cid = w.register_channel("hqm/s9/obs", "json", 0, {"kind": "obs", "section": "s9"})
    for i in range(5):
        w.add_message(cid, T0 + i, b'{"seq":%d}' % i, T0 + i, i + 1)
    w.finish()
    p = tmp_path / "norepeat.mcap"
    p.write_bytes(buf.getvalue())
    rec = open_recording(p)
    assert rec.complete
    assert [(m.kind, m.section, m.data) for m in rec.messages()] == [
        ("obs", "s9", b'{"seq":%d}' % i) for i in range(5)
    ]
