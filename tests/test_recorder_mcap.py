"""hqm_twin.recorder.mcap_format against the MCAP spec, checked with mcap's own readers."""

from __future__ import annotations

import io
import struct
import zlib

import zstandard
from hqm_twin.recorder.writer import McapRecorder
from mcap.data_stream import ReadDataStream
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Message,
    MessageIndex,
    Schema,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk

T0 = 1_800_000_000_000_000_000
KEYS = ["hqm/s1/obs", "hqm/s1/pred", "hqm/s2/obs", "elsewhere/raw"]


def written(tmp_path):
    path = tmp_path / "spec.mcap"
    sent = []
    with McapRecorder(
        path,
        metadata={"hqm.run": {"scenario": "x"}, "hqm.twin": {"seed": "1"}},
        attachments=[("a.toml", b"a = 1\n"), ("b.bin", b"\x00\x01", "application/x-test")],
        chunk_size=4_000,
    ) as w:
        for i in range(900):
            key = KEYS[i % 4] if i % 7 else KEYS[0]
            data = b'{"seq":%d,"pad":"%s"}' % (i, b"x" * (i % 50))
            t = T0 + i * 1_000 - (500 if i % 11 == 0 else 0)  # a few out-of-order log times
            w.write(key, data, t, t - 3)
            sent.append((key, data, t))
    return path, sent


def test_mcap_readers_with_crc_checks_read_it_all(tmp_path):
    path, sent = written(tmp_path)
    with open(path, "rb") as f:
        r = SeekingReader(f, validate_crcs=True)
        s = r.get_summary()
        assert s is not None
        st = s.statistics
        assert st.message_count == len(sent)
        assert (st.schema_count, st.channel_count, st.attachment_count) == (2, 4, 2)
        assert st.metadata_count == 3  # hqm.run, hqm.twin, hqm.versions
        assert st.chunk_count == len(s.chunk_indexes) > 10
        assert st.message_start_time == min(t for *_, t in sent)
        assert st.message_end_time == max(t for *_, t in sent)
        topics = {c.id: c.topic for c in s.channels.values()}
        by_topic = {topics[c]: n for c, n in st.channel_message_counts.items()}
        assert by_topic == {k: sum(1 for s_ in sent if s_[0] == k) for k in KEYS}
        got = [(c.topic, m.data, m.log_time) for _s, c, m in r.iter_messages(log_time_order=False)]
        assert got == sent
        ordered = [m.log_time for _s, _c, m in r.iter_messages(log_time_order=True)]
        assert ordered == sorted(t for *_, t in sent)
        atts = [(a.name, a.media_type, a.data) for a in r.iter_attachments()]
        assert atts == [
            ("a.toml", "application/toml", b"a = 1\n"),
            ("b.bin", "application/x-test", b"\x00\x01"),
        ]
        assert {m.name for m in r.iter_metadata()} == {"hqm.run", "hqm.twin", "hqm.versions"}
    with open(path, "rb") as f:  # the whole stream, chunk CRCs checked
        streamed = [
            (c.topic, m.data, m.log_time)
            for _s, c, m in NonSeekingReader(f, validate_crcs=True).iter_messages(
                log_time_order=False
            )
        ]
    assert streamed == sent


def test_message_indexes_point_at_their_messages(tmp_path):
    path, _sent = written(tmp_path)
    blob = path.read_bytes()
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None
    total = 0
    for ci in summary.chunk_indexes:
        body = blob[ci.chunk_start_offset + 9 : ci.chunk_start_offset + ci.chunk_length]
        start, end, usize, crc = struct.unpack_from("<QQQI", body, 0)
        (clen,) = struct.unpack_from("<I", body, 28)
        assert body[32 : 32 + clen] == b"zstd" == ci.compression.encode()
        (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
        assert dlen == ci.compressed_size
        raw = zstandard.ZstdDecompressor().decompress(body[40 + clen :], max_output_size=usize)
        assert len(raw) == usize == ci.uncompressed_size and zlib.crc32(raw) == crc
        assert (start, end) == (ci.message_start_time, ci.message_end_time)
        index_end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
        assert all(
            ci.chunk_start_offset + ci.chunk_length <= off < index_end
            for off in ci.message_index_offsets.values()
        )
        times = []
        for cid, off in ci.message_index_offsets.items():
            assert blob[off] == 0x07
            idx = MessageIndex.read(ReadDataStream(io.BytesIO(blob[off + 9 :])))
            assert idx.channel_id == cid
            for log_time, rec_off in idx.records:
                assert raw[rec_off] == 0x05  # a message record starts there
                ch, _seq, lt = struct.unpack_from("<HIQ", raw, rec_off + 9)
                assert (ch, lt) == (cid, log_time)
                times.append(lt)
                total += 1
        assert min(times) == start and max(times) == end
    assert total == summary.statistics.message_count


def test_summary_offsets_and_footer_crc(tmp_path):
    path, _sent = written(tmp_path)
    blob = path.read_bytes()
    assert blob[:8] == blob[-8:] == b"\x89MCAP0\r\n"
    footer = Footer.read(ReadDataStream(io.BytesIO(blob[-8 - 20 : -8])))
    assert blob[-8 - 29] == 0x02
    crc = zlib.crc32(blob[footer.summary_start : len(blob) - 8 - 4])
    assert crc == footer.summary_crc
    offsets = [
        r
        for r in StreamReader(
            io.BytesIO(blob[footer.summary_offset_start :]), skip_magic=True
        ).records
        if isinstance(r, SummaryOffset)
    ]
    assert {o.group_opcode for o in offsets} == {0x03, 0x04, 0x0B, 0x08, 0x0A, 0x0D}
    for o in offsets:
        pos = o.group_start
        while pos < o.group_start + o.group_length:
            op, length = struct.unpack_from("<BQ", blob, pos)
            assert op == o.group_opcode
            pos += 9 + length
        assert pos == o.group_start + o.group_length


def test_schemas_and_channels_precede_their_messages_outside_chunks(tmp_path):
    """Read one record at a time (as a reader of a cut file does), every message's channel
    and schema are already known: they are written outside chunks, before their messages."""
    path, sent = written(tmp_path)
    schemas: set[int] = set()
    channels: set[int] = set()
    seen = 0
    data_section = True
    for r in StreamReader(io.BytesIO(path.read_bytes()), emit_chunks=True).records:
        if isinstance(r, DataEnd):
            data_section = False
        elif isinstance(r, Schema) and data_section:
            schemas.add(r.id)
        elif isinstance(r, Channel) and data_section:
            assert r.schema_id == 0 or r.schema_id in schemas
            channels.add(r.id)
        elif isinstance(r, Chunk):
            inner = breakup_chunk(r, validate_crc=True)
            assert all(isinstance(m, Message) for m in inner)  # nothing but messages inside
            assert {m.channel_id for m in inner} <= channels
            seen += len(inner)
    assert seen == len(sent) and len(channels) == 4 and len(schemas) == 2
