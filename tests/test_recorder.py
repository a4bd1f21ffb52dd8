"""Recorder against real zenoh sessions on loopback and real MCAP files."""

from __future__ import annotations

import json
import logging
import shutil
import threading
from pathlib import Path

import jsonschema
import pytest
import zenoh
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.recorder.service import Recorder, SeqTracker, scan_seq
from hqm_twin.recorder.writer import McapRecorder, RecorderError
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import (
    KINDS,
    Announce,
    Control,
    Obs,
    Params,
    Policy,
    Pred,
    State,
    Status,
    json_schema,
    schema_name,
)
from mcap.reader import make_reader
from zenoh_util import wait_matching, wait_until

RUN = "run-test"


def sample_messages(section: str = "s1", seq0: int = 0) -> dict[str, bytes]:
    """One valid payload of each kind, keyed by kind."""
    c = (RUN, section)
    msgs = [
        Obs(*c, seq0, 10, 1.0, a=3, b=4, m=20, n=8, l=4, v_free_kmh=100.0, L_m=1000.0),
        Pred(*c, seq0 + 1, 10, 1.0, 0, 19.5, 8.2, 20, 8, 0.0107, 1.25, (60,), (30.0,), (None,)),
        Params(
            *c, seq0 + 2, 10, 1.0, 0, 36.0, 36, 0.5, 1800.0, 1.2, 0.4, 3, 12, "J1", "fast", "paper"
        ),
        Policy(*c, seq0 + 3, 10, 1.0, 0, 2.5, True, "", 400.0, 1800.0, 1.2, 4),
        Control(*c, seq0 + 4, 10, 1.0, 2.5, "twin"),
        Status(*c, seq0 + 5, 10, 1.0, "twin", 1, 11, 10, {"nan": 1}, {"gap": 0}),
        Announce(*c, seq0 + 6, 10, 1.0, "twin", "0.1.0", "hqm/*/obs", 1, '{"seed": 1}'),
        State(
            *c,
            seq0 + 7,
            10,
            1.0,
            obs_seq=9,
            out_seq=10,
            l=4,
            last_total=28,
            accepted=10,
            config_sha256="0" * 64,
            theta0=(37.0, 0.9, 4000.0, 3.0),
            trainer_t=9,
            T_steps=37,
            rho=0.9,
            F_veh_per_h=4000.0,
            gamma=3.0,
            ring_size=2048,
            ring={"A": [1.0, 4.0], "D": [0.25, 0.5]},
            rng="1:2:0:0",
        ),
    ]
    return {m.KIND: m.encode() for m in msgs}


def peer_pair() -> tuple[zenoh.Session, zenoh.Session]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(BusOptions("peer", (), (ep,)))
    b = open_session(BusOptions("peer", (ep,), ()))
    return a, b


@pytest.fixture
def sessions():
    a, b = peer_pair()
    yield a, b
    b.close()
    a.close()


def test_every_sample_recorded_verbatim_with_schemas_metadata_attachments(tmp_path, sessions):
    rec_session, pub_session = sessions
    path = tmp_path / "run.mcap"
    toml = b'[scenario]\nname = "stationary"\n'
    twin_meta = {"config": json.dumps({"window": 600}), "seed": "7"}
    recorder = Recorder(
        rec_session,
        path,
        metadata={"hqm.run": {"scenario": "stationary", "seed": 7}, "hqm.twin": twin_meta},
        attachments=[("stationary.toml", toml)],
    ).start()

    payloads = sample_messages()
    sent: list[tuple[str, bytes]] = [(f"hqm/s1/{k}", p) for k, p in payloads.items()]
    sent += [(f"hqm/s2/{k}", p) for k, p in sample_messages("s2").items()]
    malformed = b'{"v":1,"type":"obs","run_id":"run-test","seq":6,"a":NaN'
    sent.append(("hqm/s1/obs", malformed))
    sent.append(("hqm/elsewhere", b"\x00\x01 not json"))
    pubs = {}
    for key, _ in sent:
        if key not in pubs:
            pubs[key] = pub_session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            wait_matching(pubs[key])
    for key, payload in sent:
        pubs[key].put(payload)
    expected_counts: dict[str, int] = {}
    for key, _ in sent:
        expected_counts[key] = expected_counts.get(key, 0) + 1
    assert recorder.wait_for(expected_counts, timeout=10)
    summary = recorder.stop()
    assert summary["messages"] == len(sent)
    assert summary["keys"]["hqm/elsewhere"]["no_seq"] == 1
    assert summary["error"] is None

    rec = open_recording(path)
    assert rec.complete
    got = [(m.topic, m.data) for m in rec.messages()]
    for key in expected_counts:  # per key in publish order, bytes verbatim
        assert [d for t, d in got if t == key] == [p for k, p in sent if k == key]
    assert sorted(got) == sorted(sent)
    # one channel per key, kind and section from the key
    by_topic = {c.topic: c for c in rec.channels.values()}
    assert set(by_topic) == set(expected_counts)
    assert by_topic["hqm/s2/params"].kind == "params"
    assert by_topic["hqm/s2/params"].section == "s2"
    assert by_topic["hqm/elsewhere"].kind is None
    assert rec.topic_counts == expected_counts
    # schemas: one per kind, the JSON Schema of twin.messages
    assert set(rec.schemas) == set(KINDS)
    for kind in KINDS:
        assert rec.schemas[kind] == json_schema(kind)
    # metadata and attachments
    assert rec.metadata["hqm.run"] == {"scenario": "stationary", "seed": "7"}
    assert rec.metadata["hqm.twin"] == twin_meta
    assert rec.metadata["hqm.versions"]["zenoh"] == "1.10.2"
    assert rec.metadata["hqm.recorder"]["messages"] == str(len(sent))
    assert rec.attachments == [("stationary.toml", "application/toml", toml)]
    # every valid message validates against the schema stored in the file
    for m in rec.messages():
        if m.data == malformed or m.kind is None:
            continue
        jsonschema.Draft202012Validator(rec.schemas[m.kind]).validate(json.loads(m.data))
    with pytest.raises(ValueError):
        json.loads(malformed)


def test_layout_as_seen_by_the_mcap_library(tmp_path, sessions):
    """The contract, checked with mcap's own reader rather than ours."""
    rec_session, pub_session = sessions
    path = tmp_path / "run.mcap"
    recorder = Recorder(rec_session, path).start()
    obs = sample_messages()["obs"]
    pub = pub_session.declare_publisher("hqm/s1/obs")
    other = pub_session.declare_publisher("hqm/s1/x/y")
    wait_matching(pub)
    wait_matching(other)
    for _ in range(3):
        pub.put(obs)
    other.put(b"raw")
    assert recorder.wait_for({"hqm/s1/obs": 3, "hqm/s1/x/y": 1}, timeout=10)
    recorder.stop()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 4
        chans = {c.topic: c for c in summary.channels.values()}
        obs_ch = chans["hqm/s1/obs"]
        assert obs_ch.message_encoding == "json"
        assert obs_ch.metadata == {"kind": "obs", "section": "s1"}
        schema = summary.schemas[obs_ch.schema_id]
        assert schema.name == schema_name("obs") == "hqm.obs"
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data) == json_schema("obs")
        assert chans["hqm/s1/x/y"].schema_id == 0
        msgs = list(reader.iter_messages(log_time_order=False))
        assert all(chunk.compression == "zstd" for chunk in summary.chunk_indexes)
    obs_msgs = [m for _s, c, m in msgs if c.topic == "hqm/s1/obs"]
    assert [m.sequence for m in obs_msgs] == [1, 2, 3]
    assert all(m.data == obs for m in obs_msgs)
    assert all(m.publish_time > 0 and m.log_time > 0 for m in obs_msgs)


def test_seq_gap_published_by_a_real_publisher_is_reported(tmp_path, sessions, caplog):
    rec_session, pub_session = sessions
    recorder = Recorder(rec_session, tmp_path / "gap.mcap").start()
    pub = pub_session.declare_publisher(
        "hqm/s1/obs", congestion_control=zenoh.CongestionControl.BLOCK
    )
    wait_matching(pub)
    base = Obs(RUN, "s1", 0, 0, 1.0, 0, 0, 5, 0, 4, 100.0, 1000.0)
    seqs = [0, 1, 2, 5, 6]
    with caplog.at_level(logging.WARNING, logger="hqm.recorder"):
        for s in seqs:
            pub.put(Obs(**{**base.__dict__, "seq": s, "t": s}).encode())
        assert recorder.wait_for({"hqm/s1/obs": len(seqs)}, timeout=10)
        summary = recorder.stop()
    k = summary["keys"]["hqm/s1/obs"]
    assert (k["gaps"], k["missing"], k["duplicates"], k["reorders"]) == (1, 2, 0, 0)
    assert (k["first_seq"], k["last_seq"]) == (0, 6)
    assert summary["gaps"] == 1
    gap_logs = [r.getMessage() for r in caplog.records if "gap" in r.getMessage()]
    assert gap_logs == [
        "hqm/s1/obs: gap: seq 2 -> 5 (2 missing); further gaps on this key are counted, not logged"
    ]
    # every sample is in the file regardless
    assert open_recording(tmp_path / "gap.mcap").message_count == len(seqs)


def _payload(seq: int, run: str = RUN) -> bytes:
    return Obs(run, "s1", seq, seq, 1.0, 0, 0, 1, 0, 4, 100.0, 1000.0).encode()


def test_seq_tracker_tells_gap_duplicate_reorder_restart():
    tr = SeqTracker()
    events = [tr.observe("k", _payload(s)) for s in (0, 1, 2, 5, 3, 6, 6, 4)]
    assert events == [None, None, None, "gap", "reorder", None, "duplicate", "reorder"]
    st = tr.keys["k"]
    assert (st.gaps, st.missing, st.reorders, st.duplicates) == (1, 0, 2, 1)
    # a new run_id restarts the numbering: not a gap, not a duplicate
    assert tr.observe("k", _payload(0, run="run-2")) == "restart"
    assert tr.observe("k", _payload(1, run="run-2")) is None
    assert (st.restarts, st.gaps, st.duplicates, st.run_id) == (1, 1, 1, "run-2")
    # the old run going on beside it (a replay next to a live run) is its own stream
    assert tr.observe("k", _payload(7)) is None
    assert tr.observe("k", _payload(2, run="run-2")) is None
    assert (st.restarts, st.gaps, st.duplicates, st.runs) == (1, 1, 1, 2)
    # a publisher restarted with the same run_id: seq back to 0
    assert tr.observe("k", _payload(0, run="run-2")) == "restart"
    assert tr.observe("k", _payload(1, run="run-2")) is None
    assert st.restarts == 2
    # unreadable seq: counted, never rejected
    assert tr.observe("k", b"not json at all") is None
    assert tr.observe("k", b'{"seq": -3}') is None
    assert tr.observe("k", b'{"seq": 2.5}') is None
    assert (st.no_seq, st.messages) == (3, 17)
    # other keys are separate streams
    assert tr.observe("other", _payload(7)) is None
    assert tr.keys["other"].gaps == 0


def test_scan_seq_reads_seq_not_obs_seq():
    pred = sample_messages()["pred"]
    assert scan_seq(pred) == (RUN.encode(), 1)
    assert scan_seq(b'{"obs_seq":4,"seq":9}') == (None, 9)
    assert scan_seq(b'{"obs_seq":4}') == (None, None)
    assert scan_seq(b'{"run_id":"a\\"b","seq" : 3 }') == (b'a\\"b', 3)


# --------------------------------------------------------------------------- writer


def test_writer_closes_a_chunk_every_flush_interval_of_log_time(tmp_path):
    """A copy of the file taken mid-recording (what kill -9 leaves) holds all but the open
    chunk, and that chunk holds at most flush_interval_s of messages."""
    path = tmp_path / "w.mcap"
    obs = sample_messages()["obs"]
    w = McapRecorder(path, flush_interval_s=1.0)
    t0 = 1_000_000_000_000
    rate = 100  # msg per s of log time
    n = 350
    for i in range(n):
        w.write("hqm/s1/obs", obs, t0 + i * 10_000_000, None)
    # no close: copy the file as a kill would leave it
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    rec = open_recording(cut)
    assert not rec.complete
    got = list(rec.messages())
    assert n - rate <= len(got) < n  # lost: the open chunk, at most 1 s of messages
    assert [m.sequence for m in got] == list(range(1, len(got) + 1))
    assert all(m.publish_time_ns == m.log_time_ns for m in got)
    assert rec.recovery.chunks == 3
    assert rec.recovery.tail_cut is False  # the file ends on a record boundary
    w.close()
    full = open_recording(path)
    assert full.complete and full.message_count == n


def test_writer_closes_a_chunk_when_it_is_full(tmp_path):
    path = tmp_path / "w.mcap"
    obs = sample_messages()["obs"]
    w = McapRecorder(path, chunk_size=10_000, flush_interval_s=3600)
    for i in range(100):
        w.write("hqm/s1/obs", obs, 1_000 + i, 1_000 + i)
    per_chunk = 10_000 // (len(obs) + 31) + 1
    assert w.chunks == 100 // per_chunk
    rec = open_recording(path)  # read while still open
    assert rec.message_count == w.chunks * per_chunk
    w.close()
    assert open_recording(path).message_count == 100


def test_tick_flushes_a_quiet_stream(tmp_path):
    path = tmp_path / "w.mcap"
    w = McapRecorder(path, flush_interval_s=0.05)
    w.write("hqm/s1/obs", b"{}", 5, 5)
    assert w.tick() is False  # too young
    done = wait_until(w.tick, timeout=5.0)
    assert done
    assert open_recording(path).message_count == 1
    assert w.tick() is False  # nothing open any more
    w.close()
    with pytest.raises(RecorderError, match="closed"):
        w.write("hqm/s1/obs", b"{}", 6, 6)


def test_writer_refuses_an_unwritable_path(tmp_path):
    with pytest.raises(RecorderError, match="cannot write"):
        McapRecorder(tmp_path / "no" / "such" / "dir.mcap")


def test_empty_recording_is_complete_and_readable(tmp_path):
    path = tmp_path / "empty.mcap"
    with McapRecorder(path, metadata={"hqm.run": {"scenario": "x"}}):
        pass
    rec = open_recording(path)
    assert rec.complete and rec.message_count == 0 and list(rec.messages()) == []
    assert rec.metadata["hqm.run"] == {"scenario": "x"}


def test_metadata_values_become_strings(tmp_path):
    path = tmp_path / "m.mcap"
    with McapRecorder(path, metadata={"hqm.run": {"seed": 3, "sections": ["s1", "s2"]}}):
        pass
    meta = open_recording(path).metadata["hqm.run"]
    assert meta == {"seed": "3", "sections": '["s1","s2"]'}


@pytest.mark.parametrize("kind", KINDS)
def test_sample_messages_are_valid_for_their_schema(kind):
    jsonschema.Draft202012Validator(json_schema(kind)).validate(json.loads(sample_messages()[kind]))


def test_stop_twice_returns_the_same_summary(tmp_path, sessions):
    rec_session, _ = sessions
    r = Recorder(rec_session, Path(tmp_path) / "s.mcap").start()
    first = r.stop()
    assert r.stop() is first
    assert first["messages"] == 0 and first["file_bytes"] > 0


def test_stop_drains_the_backlog_already_received(tmp_path, sessions):
    """stop() with samples queued in the FIFO but not yet written: they are written."""
    rec_session, pub_session = sessions
    path = tmp_path / "burst.mcap"
    recorder = Recorder(rec_session, path).start()
    # a second subscriber on the recorder's session tells when zenoh has delivered all
    probe = rec_session.declare_subscriber("hqm/**", zenoh.handlers.FifoChannel(1 << 16))
    pub = pub_session.declare_publisher(
        "hqm/s1/obs", congestion_control=zenoh.CongestionControl.BLOCK
    )
    wait_matching(pub)
    payload = sample_messages()["obs"]
    n = 5_000
    stopper = threading.Thread(target=recorder.stop)
    with recorder.writer._lock:  # the drain thread blocks on its first write: a backlog
        for _ in range(n):
            pub.put(payload)
        for _ in range(n):
            probe.recv()
        stopper.start()  # undeclares while the FIFO holds ~n samples
        assert wait_until(lambda: not recorder.receiving, 10)
        assert stopper.is_alive()  # waiting for the drain, which waits for the lock
    stopper.join(30)
    summary = recorder.stop()
    probe.undeclare()
    rec = open_recording(path)
    assert rec.complete
    assert summary["messages"] == rec.message_count == summary["messages_in_file"] == n
