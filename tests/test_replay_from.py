"""``hqm replay FILE --from T``: start at the snapshots at or before T, found by seeking."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from hqm_twin.bus.session import open_session
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import publish, verify, verify_from, what_if_from
from hqm_twin.twin.core import PHASE_STEPS, TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from hqm_twin.twin.snapshot import SnapshotError
from hqm_twin.twin.trainer import TrainerConfig
from zenoh_util import Collector, loopback_pair

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "CI": "1"}
STEPS = 900


def make_recording(
    path: Path,
    cfg: TwinConfig,
    *,
    steps: int = STEPS,
    sections: int = 2,
    store_cfg=True,
    corrupt_at: dict[int, str] | None = None,
) -> Path:
    """A recording as hqm run writes it (obs, then the twin's outputs), 1 s of log time per
    step, so the writer closes a chunk about every step."""
    cor = make_corridor(sections, steps, 4)
    core = TwinCore(cfg)
    cfg_d = cfg.to_dict()
    if not store_cfg:
        del cfg_d["snapshot_s"]  # as stored before snapshots existed
    meta = {"hqm.twin": {"config": json.dumps(cfg_d, sort_keys=True), "seed": str(cfg.seed)}}
    with McapRecorder(path, metadata=meta) as w:
        for t in range(steps):
            ns = (t + 1) * 1_000_000_000
            for i, s in enumerate(cor):
                k, p = key_of(s.name, "obs"), s.obs(t, "rec").encode()
                w.write(k, p, ns + i, ns + i)
                for j, (ko, po) in enumerate(core.handle(k, p)):
                    if corrupt_at and corrupt_at.get(t) == ko:
                        po = po[:-1] + b" }"  # same JSON, other bytes
                    w.write(ko, po, ns + 100 + 10 * i + j, ns + 100 + 10 * i + j)
    return path


@pytest.fixture(scope="module")
def rec_path(tmp_path_factory) -> Path:
    # every section's snapshot on the period's boundary (t = 60, 120 ...: a twin before
    # snapshot phases); the default phase is tested below
    cfg = TwinConfig(snapshot_phase="boundary")
    return make_recording(tmp_path_factory.mktemp("from") / "run.mcap", cfg)


def test_from_T_with_each_section_at_its_own_phase(tmp_path: Path) -> None:
    """The default phase: each section starts from its own latest snapshot at or before T."""
    path = make_recording(tmp_path / "phase.mcap", TwinConfig(), steps=400)
    r = verify_from(path, 300)
    assert r.identical, r.difference and r.difference.describe()
    p = r.plan
    want = {}
    for sec in ("syn-0000", "syn-0001"):
        off = 60.0 * (zlib.crc32(sec.encode()) % PHASE_STEPS) / PHASE_STEPS
        want[sec] = max(t for t in range(1, 301) if 0 <= (t - off) % 60 < 1)
    assert p is not None and p.snap_t == want
    assert len(set(want.values())) == 2  # two phases, not one boundary


def test_from_T_starts_at_the_snapshot_and_verifies(rec_path: Path) -> None:
    full = verify(rec_path)
    assert full.identical
    r = verify_from(rec_path, 700)
    assert r.identical, r.difference and r.difference.describe()
    p = r.plan
    assert p is not None and p.snap_t == {"syn-0000": 660, "syn-0001": 660}
    n_chunks = len(open_recording(rec_path).chunk_offsets)
    assert n_chunks > 500
    assert n_chunks - p.start < 260  # ~240 steps read, not 900
    assert p.probes < 12 + 45  # binary search (log2 900) + the walk back to t=660
    # every output after the snapshot compared: 3 per step per section, + states at 720, 780..
    assert r.compared == 2 * 3 * (STEPS - 661) + 2 * 3
    assert full.compared > 3 * r.compared
    assert "t=660..660" in p.describe()


def test_from_before_the_first_snapshot_starts_from_the_beginning(rec_path: Path) -> None:
    r = verify_from(rec_path, 30)
    assert r.identical and r.plan is not None
    assert r.plan.start == 0 and sorted(r.plan.fresh) == ["syn-0000", "syn-0001"]
    assert r.compared == verify(rec_path).compared


def test_from_finds_a_difference_after_T_only(tmp_path: Path) -> None:
    path = make_recording(
        tmp_path / "bad.mcap",
        TwinConfig(),
        steps=400,
        corrupt_at={100: "hqm/syn-0000/pred", 350: "hqm/syn-0001/params"},
    )
    assert verify(path).difference.t == 100
    r = verify_from(path, 330)  # starts at the snapshot of t=300: the t=100 flaw is not read
    assert not r.identical and r.difference.t == 350
    assert r.difference.topic == "hqm/syn-0001/params"


def test_from_on_a_recording_without_snapshots_says_what_it_does(tmp_path: Path) -> None:
    path = make_recording(
        tmp_path / "old.mcap", TwinConfig(snapshot_s=0.0), steps=300, store_cfg=False
    )
    r = verify_from(path, 200)
    assert r.identical and r.plan is not None
    assert r.plan.start == 0 and "no snapshots" in r.plan.note
    assert r.compared == 2 * 3 * 100  # outputs of t >= 200
    cli = subprocess.run(
        [*HQM, "replay", str(path), "--verify", "--from", "200"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert cli.returncode == 0, cli.stderr
    assert "no snapshots" in cli.stderr and "replaying from the start" in cli.stderr
    assert cli.stdout.startswith("identical: 600 messages")


def test_cli_from(rec_path: Path) -> None:
    cli = subprocess.run(
        [*HQM, "replay", str(rec_path), "--verify", "--from", "700"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert cli.returncode == 0, cli.stderr
    assert "from t=700: 2 sections from their snapshots at t=660..660" in cli.stderr
    bad = subprocess.run(
        [*HQM, "replay", str(rec_path), "--verify", "--from", "-3"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert bad.returncode == 2 and "expected a step" in bad.stderr


def test_what_if_from_T(rec_path: Path, tmp_path: Path) -> None:
    cfg = TwinConfig(snapshot_phase="boundary")  # the recording's
    same, plan = what_if_from(rec_path, tmp_path / "same.mcap", cfg, 700)
    assert plan.snap_t == {"syn-0000": 660, "syn-0001": 660}
    orig = [
        (m.topic, m.data)
        for m in open_recording(rec_path).messages()
        if m.kind != "obs" and json.loads(m.data)["t"] > 660
    ]
    new = [(m.topic, m.data) for m in open_recording(tmp_path / "same.mcap").messages()]
    assert [x for x in new if not x[0].endswith("/obs")] == orig  # same config: same outputs
    assert same["messages"]["pred"] == 2 * (STEPS - 661)
    other = TwinConfig(trainer=TrainerConfig(objective="J1", window_s=300.0))
    s, _ = what_if_from(rec_path, tmp_path / "j1.mcap", other, 700)
    assert s["messages"]["pred"] == 2 * (STEPS - 661)
    first = next(
        json.loads(m.data)
        for m in open_recording(tmp_path / "j1.mcap").messages()
        if m.kind == "params"
    )
    assert first["objective"] == "J1" and first["t"] == 661
    exact = TwinConfig(trainer=TrainerConfig(mode="exact"))
    with pytest.raises(SnapshotError, match="cannot start from it"):
        what_if_from(rec_path, tmp_path / "x.mcap", exact, 700)


def test_publish_from_T(rec_path: Path) -> None:
    listen, connect = loopback_pair()
    with open_session(listen) as a, open_session(connect) as b:
        col = Collector(b, "hqm/**")
        s = publish(a, rec_path, rate=None, from_t=700, wait_subscribers_s=10)
        assert col.wait(lambda x: len(x) >= s["sent"], 30)
        col.close()
    got = col.samples
    ds = [json.loads(p) for _, p in got]
    assert min(d["t"] for d in ds) == 660  # from the snapshots' step on, their state included
    assert {d["section"] for d in ds if d["type"] == "state" and d["t"] == 660} == {
        "syn-0000",
        "syn-0001",
    }
    assert s["sent"] < 0.3 * open_recording(rec_path).message_count
