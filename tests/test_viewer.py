"""The rerun viewer: MCAP -> .rrd, read back with rerun's own reader; live zenoh -> .rrd.

Real components only: MCAP files written with mcap's writer in the recorder's layout, real
.rrd files checked with ``rerun rrd verify``/``compare``, read back with
``rerun.chunk.RrdReader``, real zenoh sessions on loopback. Rerun's CLI analytics are off:
rerun 0.41 reads no ``RERUN_ANALYTICS`` variable; its pipeline stops when ``CI`` is set, and
its config/data dirs are pointed into tmp so nothing is written under $HOME either.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from hqm_twin import cli
from hqm_twin.bus import session as bus
from hqm_twin.twin import messages as M
from hqm_twin.viewer.sink import PAPER_LEARNED, PAPER_NOMINAL, THETA
from hqm_twin.viewer.view import (
    LiveView,
    RerunSink,
    ViewerError,
    deterministic_recording_id,
    mcap_to_rrd,
    open_stream,
    read_mcap,
    rerun_executable,
    run_live,
)
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning
from synth_mcap import SynthRecording, write_synthetic
from zenoh_util import wait_matching

STEPS = 300


@pytest.fixture(autouse=True)
def _no_analytics(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    home = tmp_path_factory.mktemp("rerun_home")
    monkeypatch.setenv("CI", "1")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home / "config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(home / "data"))
    yield home


def rerun_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [rerun_executable(), *args], capture_output=True, text=True, timeout=60, check=False
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"rerun {' '.join(args)} failed: {proc.stderr[-2000:]}")
    return proc


# ------------------------------------------------------------------ reading .rrd back


def _ns(arr: pa.Array) -> list[int]:
    return arr.cast(pa.int64()).to_pylist()


def read_rrd(path: Path) -> dict[str, Any]:
    """Per entity: its non-static rows as (step, sim_ns, log_ns, values) and its static
    components; plus the recording's store ids and properties."""
    reader = RrdReader(path)
    recs = reader.recordings()
    assert len(recs) == 1
    rows: dict[str, list[tuple[int | None, int | None, int | None, tuple[float, ...]]]] = (
        defaultdict(list)
    )
    static: dict[str, dict[str, Any]] = defaultdict(dict)
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        cols = {n: rb.column(i) for i, n in enumerate(rb.schema.names)}
        ent = chunk.entity_path
        if chunk.is_static:
            for n, c in cols.items():
                if n != "rerun.controls.RowId":
                    static[ent][n] = c.to_pylist()[-1]
            continue
        step = cols["step"].to_pylist() if "step" in cols else [None] * rb.num_rows
        sim = _ns(cols["sim_time"]) if "sim_time" in cols else [None] * rb.num_rows
        log = _ns(cols["log_time"]) if "log_time" in cols else [None] * rb.num_rows
        vals = cols["Scalars:scalars"].to_pylist()
        for i in range(rb.num_rows):
            rows[ent].append((step[i], sim[i], log[i], tuple(vals[i] or ())))
    for ent in rows:
        rows[ent].sort(key=lambda r: (r[2] or 0, r[0] or 0))
    return {
        "rows": dict(rows),
        "static": dict(static),
        "recording_id": recs[0].recording_id,
        "blueprints": len(reader.blueprints()),
    }


def data_fingerprint(path: Path) -> list[tuple[str, bool, str]]:
    """Everything in the recording except row and chunk ids (which rerun makes unique)."""
    reader = RrdReader(path)
    out = []
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        cols = {}
        for i, n in enumerate(rb.schema.names):
            if n == "rerun.controls.RowId":
                continue
            c = rb.column(i)
            if pa.types.is_temporal(c.type):
                c = c.cast(pa.int64())
            cols[n] = c.to_pylist()
        out.append((chunk.entity_path, chunk.is_static, json.dumps(cols, default=str)))
    out.sort()
    return out


def blueprint_queries(path: Path) -> dict[str, list[str]]:
    """View name -> its contents queries, from the .rrd's latest blueprint (a live sink sends
    a new one whenever a section appears; the last one sent is the active one)."""
    reader = RrdReader(path)
    latest: tuple[int, dict[str, list[str]]] = (-1, {})
    for bp in reader.blueprints():
        names: dict[str, str] = {}
        queries: dict[str, list[str]] = {}
        sent = 0
        for chunk in reader.stream(store=bp):
            rb = chunk.to_record_batch()
            cols = dict(zip(rb.schema.names, rb.columns, strict=True))
            if "log_time" in cols:
                sent = max(sent, max(_ns(cols["log_time"])))
            ent = chunk.entity_path
            if "ViewBlueprint:display_name" in cols:
                names[ent] = cols["ViewBlueprint:display_name"].to_pylist()[-1][0]
            if "ViewContents:query" in cols:
                key = ent.removesuffix("/ViewContents")
                queries[key] = cols["ViewContents:query"].to_pylist()[-1]
        if sent > latest[0]:
            latest = (sent, {names[v]: q for v, q in queries.items() if v in names})
    return latest[1]


# ------------------------------------------------------------------ expected values


def expected_series(rec: SynthRecording, prefix: str = "") -> dict[str, list[tuple]]:
    """What the viewer must log for the synthetic recording, computed from the payloads."""
    exp: dict[str, list[tuple]] = defaultdict(list)
    err_state: dict[str, list[tuple[float, float]]] = defaultdict(list)
    rejected: dict[str, int] = defaultdict(int)
    root0 = f"{prefix}/" if prefix else ""
    obs_with_eta = any(t.endswith("/obs") and b"up_eta" in d for t, _, d in rec.messages)
    for topic, log_ns, data in rec.messages:
        section, kind = M.parse_key(topic)  # type: ignore[misc]
        try:
            msg = M.decode(data, expected=kind)
        except M.MessageError as e:
            rejected[e.code] += 1
            exp[f"/{root0}_viewer/rejected/{e.code}"].append(
                (None, None, log_ns, (float(rejected[e.code]),))
            )
            continue
        root = f"/{root0}{section}"
        idx = (msg.t, round(msg.t * msg.dt_s * 1e9), log_ns)

        def put(rel: str, v: float | None, root: str = root, idx: tuple = idx) -> None:
            exp[f"{root}/{rel}"].append((*idx, () if v is None else (float(v),)))

        if isinstance(msg, M.Obs):
            put("total/observed", msg.m + msg.n)
            put("m/observed", msg.m)
            put("n/observed", msg.n)
            put("theta/T_s/nominal", msg.L_m / (msg.v_free_kmh / 3.6))
            put("headway/applied", msg.headway_s)
            if obs_with_eta:  # v4: the approach (a gap on an obs without it)
                if msg.up_eta_bin_s is None:
                    put("approach/within_60s", None)
                    put("approach/all", None)
                else:
                    soon = int(60 // msg.up_eta_bin_s)
                    put("approach/within_60s", sum(msg.up_eta_a[:soon] + msg.up_eta_b[:soon]))
                    put("approach/all", sum(msg.up_eta_a) + sum(msg.up_eta_b))
        elif isinstance(msg, M.Pred):
            put("total/predicted", msg.m_hat + msg.n_hat)
            put("m/predicted", msg.m_hat)
            put("n/predicted", msg.n_hat)
            put("error/step", msg.error)
            now = msg.t * msg.dt_s
            if msg.error is not None:
                err_state[section].append((now, msg.error))
            e = [x for _, x in err_state[section]]
            put("error/time_average", sum(e) / len(e) if e else None)
            w = [x for t, x in err_state[section] if t > now - 300.0]
            put("error/rolling", sum(w) / len(w) if w else None)
            for k, h in enumerate(msg.forecast_h_s):  # logged at t+H, the time it is for
                tgt = msg.t + round(h / msg.dt_s)
                at = (tgt, round(tgt * msg.dt_s * 1e9), None)
                put(f"forecast/{h}s/forecast", msg.forecast_total[k], idx=at)
                if msg.forecast_lo:
                    put(f"forecast/{h}s/lo", msg.forecast_lo[k], idx=at)
                    put(f"forecast/{h}s/hi", msg.forecast_hi[k], idx=at)
        elif isinstance(msg, M.Params):
            for c in THETA:
                put(f"theta/{c}/learned", getattr(msg, c))
                put(f"theta/{c}/paper_nominal", PAPER_NOMINAL[c])
                put(f"theta/{c}/paper_learned", PAPER_LEARNED[c])
        elif isinstance(msg, M.Policy):
            put("headway/delta_star", msg.delta_star_s)
            if msg.applied_s is not None:  # v3: the twin's decision beside Δ*
                put("headway/decided", msg.applied_s)
            if msg.model_best_s is not None:  # v5: the model's least-delay candidate
                put("headway/model_best", msg.model_best_s)
        elif isinstance(msg, M.Control):
            put("headway/commanded", msg.headway_s)
        elif isinstance(msg, M.Status):
            put(f"rejected/{msg.role}/total", sum(msg.rejected.values()))
            for reason, count in msg.rejected.items():
                put(f"rejected/{msg.role}/{reason}", count)
    for ent in exp:
        exp[ent].sort(key=lambda r: (r[2] or 0, r[0] or 0))
    return dict(exp)


def assert_rows_equal(got: dict[str, list], exp: dict[str, list]) -> None:
    assert sorted(got) == sorted(exp)
    for ent, rows in exp.items():
        g = got[ent]
        assert len(g) == len(rows), ent
        for a, b in zip(g, rows, strict=True):
            assert a[:3] == b[:3], (ent, a, b)
            np.testing.assert_allclose(a[3], b[3], rtol=1e-12, atol=0, err_msg=ent)


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory: pytest.TempPathFactory) -> SynthRecording:
    d = tmp_path_factory.mktemp("mcap")
    # dt 2 s: 300 steps are 600 s, so the 300 s rolling error window slides
    return write_synthetic(d / "run.mcap", steps=STEPS, sections=("s1", "s2"), seed=3, dt_s=2.0)


@pytest.fixture(scope="module")
def converted(
    short_recording: SynthRecording, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("rrd") / "run.rrd"
    # the module-scoped fixture runs before the function-scoped env fixture: set it here too
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CI", "1")
        stats = mcap_to_rrd(short_recording.path, out)
    return out, stats


# ------------------------------------------------------------------ tests: files


def test_rrd_of_short_recording_passes_rerun_verify(converted, _no_analytics):
    rrd, stats = converted
    proc = rerun_cli("rrd", "verify", str(rrd))
    assert "verified without error" in (proc.stdout + proc.stderr)
    assert stats["complete"] is True
    assert stats["sections"] == ["s1", "s2"]
    # the CLI ran with analytics off: it wrote no analytics config or data
    assert not (_no_analytics / "config" / "rerun").exists()
    assert not (_no_analytics / "data" / "rerun").exists()


def test_entities_rows_and_values_equal_the_payloads(converted, short_recording):
    rrd, stats = converted
    got = read_rrd(rrd)
    exp = expected_series(short_recording)
    assert_rows_equal(got["rows"], exp)
    # exactly one row per step per series, for every stepped series
    for ent, rows in got["rows"].items():
        if "/_viewer/" in ent or ent.startswith("/_viewer"):
            continue
        steps = [r[0] for r in rows]
        assert len(steps) == len(set(steps)), ent
    assert len(got["rows"]["/s1/total/observed"]) == STEPS
    assert len(got["rows"]["/s2/theta/gamma/paper_learned"]) == STEPS
    assert got["rows"]["/s1/total/observed"][-1][:2] == (STEPS - 1, (STEPS - 1) * 2_000_000_000)
    # the running error forgets: it differs from the time average once the window slid
    roll = got["rows"]["/s1/error/rolling"][-1][3]
    avg = got["rows"]["/s1/error/time_average"][-1][3]
    assert roll and avg and abs(roll[0] - avg[0]) > 1e-9
    # a null delta_star is a gap (an empty row), never a zero
    delta = got["rows"]["/s1/headway/delta_star"]
    gaps = [r for r in delta if r[3] == ()]
    assert gaps and all(v > 0 for r in delta for v in r[3])
    # the viewer's own count of what it could not decode
    assert stats["rejected"] == {"negative": 2, "not_json": 2}
    assert got["rows"]["/_viewer/rejected/not_json"][-1][3] == (2.0,)
    # styling is static, one SeriesLines per series
    assert got["static"]["/s1/total/observed"]["SeriesLines:names"] == ["observed m+n"]
    assert got["blueprints"] == 1


def test_v3_policy_logs_the_decided_headway_beside_delta_star(tmp_path):
    rec = write_synthetic(tmp_path / "run.mcap", steps=120, seed=3, dt_s=2.0, decision=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CI", "1")
        stats = mcap_to_rrd(rec.path, tmp_path / "run.rrd")
    got = read_rrd(tmp_path / "run.rrd")
    assert_rows_equal(got["rows"], expected_series(rec))
    decided = got["rows"]["/s1/headway/decided"]
    assert len(decided) == len(got["rows"]["/s1/headway/delta_star"]) == 120
    assert all(r[3] for r in decided)  # applied_s is never null: 0 when the twin keeps none
    assert "wrong_type" not in stats["rejected"]


def test_v5_policy_and_the_approach_are_drawn(tmp_path):
    rec = write_synthetic(tmp_path / "run.mcap", steps=120, seed=4, dt_s=2.0, model=True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CI", "1")
        stats = mcap_to_rrd(rec.path, tmp_path / "run.rrd")
    got = read_rrd(tmp_path / "run.rrd")
    assert_rows_equal(got["rows"], expected_series(rec))
    best = got["rows"]["/s1/headway/model_best"]
    assert len(best) == 120 and all(r[3] for r in best)
    soon, seen = got["rows"]["/s1/approach/within_60s"], got["rows"]["/s1/approach/all"]
    assert len(soon) == len(seen) == 120
    # an obs without the roadside unit's view (every 50th step) is a gap, not a zero
    assert [r[0] for r in soon if r[3] == ()] == [0, 50, 100]
    assert all(a[3][0] <= b[3][0] for a, b in zip(soon, seen, strict=True) if a[3])
    assert any(a[3][0] < b[3][0] for a, b in zip(soon, seen, strict=True) if a[3])
    assert "wrong_type" not in stats["rejected"]
    q = blueprint_queries(tmp_path / "run.rrd")
    view = "s1: approach, vehicles the roadside unit sees arriving [veh]"
    assert q[view] == ["+ /s1/approach/**"]


def test_default_blueprint_lays_out_every_section(converted):
    rrd, _stats = converted
    q = blueprint_queries(rrd)
    for s in ("s1", "s2"):
        assert q[f"{s}: total m+n, observed vs predicted [veh]"] == [f"+ /{s}/total/**"]
        assert q[f"{s}: prediction error |Δ(m+n)|/(m+n)"] == [f"+ /{s}/error/**"]
    # the rejected view of each tab shows that section's counts and the viewer's own
    assert q["s1: rejected messages"] == ["+ /s1/rejected/**", "+ /_viewer/**"]
    # every logged series is shown by some view
    shown = {p[2:-3] for qs in q.values() for p in qs}
    for ent in read_rrd(rrd)["rows"]:
        assert any(ent == p or ent.startswith(p + "/") for p in shown), ent


def test_two_conversions_hold_identical_data(short_recording, tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    sa = mcap_to_rrd(short_recording.path, a)
    sb = mcap_to_rrd(short_recording.path, b)
    assert sa["recording_id"] == sb["recording_id"]
    assert sa["recording_id"] == deterministic_recording_id([short_recording.path])
    assert read_rrd(a)["recording_id"] == sa["recording_id"]
    fa, fb = data_fingerprint(a), data_fingerprint(b)
    assert fa == fb
    rerun_cli("rrd", "compare", str(a), str(b))
    # no wall clock: the recording's start time is the file's first log_time
    props = {e: c for e, _s, c in fa if e == "/__properties"}
    first_log = short_recording.messages[0][1]
    assert str(first_log) in props["/__properties"]


def test_several_recordings_side_by_side(tmp_path):
    (tmp_path / "orig").mkdir()
    (tmp_path / "whatif").mkdir()
    a = write_synthetic(tmp_path / "orig" / "run.mcap", steps=60, seed=1, malformed=False)
    b = write_synthetic(tmp_path / "whatif" / "run.mcap", steps=60, seed=2, malformed=False)
    out = tmp_path / "both.rrd"
    stats = mcap_to_rrd([a.path, b.path], out)
    assert [f["prefix"] for f in stats["files"]] == ["orig/run", "whatif/run"]
    got = read_rrd(out)
    exp = expected_series(a, "orig/run") | expected_series(b, "whatif/run")
    assert_rows_equal(got["rows"], exp)
    rerun_cli("rrd", "verify", str(out))
    # both in the same plots, told apart by name and colour
    sa = got["static"]["/orig/run/s1/total/predicted"]
    sb = got["static"]["/whatif/run/s1/total/predicted"]
    assert sa["SeriesLines:names"] == ["orig/run: predicted m̂+n̂"]
    assert sb["SeriesLines:names"] == ["whatif/run: predicted m̂+n̂"]
    assert sa["SeriesLines:colors"] != sb["SeriesLines:colors"]
    queries = blueprint_queries(out)
    assert queries["s1: total m+n, observed vs predicted [veh]"] == [
        "+ /orig/run/s1/total/**",
        "+ /whatif/run/s1/total/**",
    ]


def test_status_only_key_gets_no_tab_but_its_counts_are_shown(tmp_path):
    """The twin publishes its status on hqm/_twin/status: counts, not a section."""
    rec = write_synthetic(tmp_path / "run.mcap", steps=30, malformed=False, status_every=0)
    stream = open_stream("save", recording_id="st", path=tmp_path / "st.rrd")
    sink = RerunSink(stream.rec, flush_interval_s=None)
    for topic, log_ns, data in rec.messages:
        assert sink.log_payload(topic, data, log_ns)
    status = M.Status(
        run_id="_twin",
        section="_twin",
        seq=0,
        t=29,
        dt_s=1.0,
        role="twin",
        sections=1,
        received=120,
        accepted=120,
        rejected={"nan": 3},
    )
    assert sink.log_payload("hqm/_twin/status", status.encode(), 99)
    sink.close()
    stream.close()
    assert sink.data_sections == ["s1"] and sink.status_sections == ["_twin"]
    got = read_rrd(tmp_path / "st.rrd")["rows"]
    assert got["/_twin/rejected/twin/total"] == [(29, 29_000_000_000, 99, (3.0,))]
    assert got["/_twin/rejected/twin/nan"] == [(29, 29_000_000_000, 99, (3.0,))]
    q = blueprint_queries(tmp_path / "st.rrd")
    assert not any(name.startswith("_twin") for name in q)
    assert q["s1: rejected messages"] == [
        "+ /s1/rejected/**",
        "+ /_twin/rejected/**",
        "+ /_viewer/**",
    ]


def test_truncated_recording_converts_what_is_readable(tmp_path):
    rec = write_synthetic(tmp_path / "killed.mcap", steps=200, finish=False, chunk_size=4096)
    src = read_mcap(rec.path)
    readable = [(m.topic, m.log_time_ns, m.data) for m in src.messages()]
    assert src.complete is False
    assert 0 < len(readable) < len(rec.messages)
    assert readable == rec.messages[: len(readable)]
    stats = mcap_to_rrd(rec.path, tmp_path / "killed.rrd")
    assert stats["complete"] is False and stats["messages"] == len(readable)
    got = read_rrd(tmp_path / "killed.rrd")
    part = SynthRecording(rec.path, readable)
    assert_rows_equal(got["rows"], expected_series(part))
    rerun_cli("rrd", "verify", str(tmp_path / "killed.rrd"))


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ViewerError, match="no such file"):
        mcap_to_rrd(tmp_path / "missing.mcap", tmp_path / "x.rrd")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ViewerError, match="not an MCAP file"):
        mcap_to_rrd(tmp_path / "notes.txt", tmp_path / "x.rrd")
    assert cli.main(["view", str(tmp_path / "notes.txt"), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert cli.main(["view", "--save", str(tmp_path / "x.rrd")]) == 2
    assert not (tmp_path / "x.rrd").exists()


def test_cli_view_save(short_recording, tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    assert cli.main(["view", short_recording.path, "--save", str(out)]) == 0
    msg = capsys.readouterr().out
    assert "sections s1, s2" in msg and "rejected negative 2, not_json 2" in msg
    rerun_cli("rrd", "verify", str(out))
    assert read_rrd(out)["rows"].keys() == expected_series(short_recording).keys()


def test_sink_rejects_bad_keys_and_mismatches(tmp_path):
    stream = open_stream("save", recording_id="t", path=tmp_path / "s.rrd")
    sink = RerunSink(stream.rec, flush_interval_s=None)
    obs = M.Obs(
        run_id="r",
        section="s1",
        seq=0,
        t=0,
        dt_s=1.0,
        a=0,
        b=0,
        m=1,
        n=0,
        l=10,
        v_free_kmh=100.0,
        L_m=1000.0,
    )
    assert sink.log_payload("hqm/s1/obs", obs.encode(), 5) is True
    assert sink.log_payload("hqm/s2/obs", obs.encode(), 6) is False  # section mismatch
    assert sink.log_payload("other/s1/obs", obs.encode(), 7) is False
    assert sink.log_payload("hqm/s1/pred", obs.encode(), 8) is False  # wrong type on key
    assert sink.log_payload("hqm/s1/obs", b"\xff\xfe", 9) is False
    sink.close()
    stream.close()
    try:
        M.decode(obs.encode(), expected="pred")
    except M.MessageError as e:
        wrong_type = e.code
    assert sink.rejected == {"key_mismatch": 1, "bad_key": 1, wrong_type: 1, "not_json": 1}
    got = read_rrd(tmp_path / "s.rrd")["rows"]
    assert got["/s1/total/observed"] == [(0, 0, 5, (1.0,))]
    assert got["/_viewer/rejected/bad_key"] == [(None, None, 7, (1.0,))]


# ------------------------------------------------------------------ tests: live


def _publish(rec: SynthRecording, endpoint: str) -> None:
    """Publish the recording's payloads, in order, from a second zenoh session."""
    opts = bus.BusOptions(mode="peer", connect=(endpoint,))
    with bus.open_session(opts) as session:
        pubs: dict[str, Any] = {}
        for topic, _log, _data in rec.messages:
            if topic not in pubs:
                pubs[topic] = session.declare_publisher(topic)
                wait_matching(pubs[topic])
        for topic, _log, data in rec.messages:
            pubs[topic].put(data)


def test_live_zenoh_payloads_land_in_rrd(tmp_path):
    rec = write_synthetic(tmp_path / "src.mcap", steps=40, seed=5)
    port = bus.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "live.rrd"
    stream = open_stream("save", recording_id="live-test", path=out)
    sink = RerunSink(stream.rec, flush_interval_s=0.05)
    ready, stop = threading.Event(), threading.Event()
    result: dict[str, Any] = {}

    def viewer() -> None:
        opts = bus.BusOptions(mode="peer", listen=(endpoint,))
        result.update(
            run_live(
                sink, opts, max_messages=len(rec.messages), stop=stop, ready=ready, duration_s=60
            )
        )

    th = threading.Thread(target=viewer, daemon=True)
    th.start()
    assert ready.wait(15)
    try:
        _publish(rec, endpoint)
        th.join(30)
    finally:
        stop.set()
        th.join(10)
        stream.close()
    assert not th.is_alive()
    assert result["received"] == len(rec.messages)
    assert result["rejected"] == {"negative": 2, "not_json": 2}
    got = read_rrd(out)["rows"]
    exp = expected_series(rec)
    assert sorted(got) == sorted(exp)
    for ent, rows in exp.items():
        g = got[ent]
        # log_time is the receive time here; steps, sim times and values are the payloads'
        assert [r[0] for r in g] == [r[0] for r in rows], ent
        assert [r[1] for r in g] == [r[1] for r in rows], ent
        for a, b in zip(g, rows, strict=True):
            np.testing.assert_allclose(a[3], b[3], rtol=1e-12, err_msg=ent)
    rerun_cli("rrd", "verify", str(out))


def test_cli_view_live_save(tmp_path):
    rec = write_synthetic(tmp_path / "src.mcap", steps=20, seed=7, malformed=False)
    port = bus.free_port()
    out = tmp_path / "cli_live.rrd"
    hqm = Path(sys.executable).parent / "hqm"
    cmd = [str(hqm)] if hqm.exists() else [sys.executable, "-m", "hqm_twin.cli"]
    proc = subprocess.Popen(
        [
            *cmd,
            "view",
            "--live",
            "--save",
            str(out),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--max-messages",
            str(len(rec.messages)),
            "--duration",
            "60",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        _publish(rec, f"tcp/127.0.0.1:{port}")
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert f"{len(rec.messages)} samples received" in stdout
    got = read_rrd(out)["rows"]
    assert [r[0] for r in got["/s1/total/observed"]] == list(range(20))
    assert [r[3] for r in got["/s1/total/predicted"]] == [
        r[3] for r in expected_series(rec)["/s1/total/predicted"]
    ]


def test_cli_view_live_ends_cleanly_on_sigterm(tmp_path):
    rec = write_synthetic(tmp_path / "src.mcap", steps=20, seed=8, malformed=False)
    port = bus.free_port()
    out = tmp_path / "term.rrd"
    hqm = Path(sys.executable).parent / "hqm"
    cmd = [str(hqm)] if hqm.exists() else [sys.executable, "-m", "hqm_twin.cli"]
    proc = subprocess.Popen(
        [*cmd, "view", "--live", "--save", str(out), "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _publish(rec, f"tcp/127.0.0.1:{port}")  # returns once the viewer's subscriber matched
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "samples received" in stdout
    got = read_rrd(out)["rows"]  # a footer: no RerunWarning (filterwarnings=error)
    rows = got["/s1/total/observed"]
    exp = expected_series(rec)["/s1/total/observed"]
    # what arrived before SIGTERM is there, in order, with the payloads' values
    assert rows and [(r[0], r[3]) for r in rows] == [(r[0], r[3]) for r in exp[: len(rows)]]
    rerun_cli("rrd", "verify", str(out))


class HeadlessViewer:
    """A real rerun gRPC server on 127.0.0.1 that saves what it receives (``rerun --save``):
    stands in for a viewer where there is no display."""

    def __init__(self, path: Path) -> None:
        self.port = bus.free_port()
        self.path = path
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        self.proc = subprocess.Popen(
            [
                rerun_executable(),
                "--bind",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--save",
                str(path),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 20
        while not _listening(self.port) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _listening(self.port) <= {"0100007F"}, "the server must listen on 127.0.0.1"

    def stop(self) -> None:
        # let the server write out what it received: wait (bounded) until its file has
        # stopped growing for a second, then interrupt it
        deadline = time.monotonic() + 20
        last, stable_since = -1, time.monotonic()
        while time.monotonic() < deadline:
            size = self.path.stat().st_size if self.path.exists() else -1
            if size != last:
                last, stable_since = size, time.monotonic()
            elif size > 0 and time.monotonic() - stable_since >= 1.0:
                break
            time.sleep(0.05)
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def rows(self) -> dict[str, list]:
        # the server's own file has no footer (it was interrupted): rerun says so, reads it
        with pytest.warns(RerunWarning, match="no footer"):
            return read_rrd(self.path)["rows"]


def test_cli_view_connect_viewer_sends_the_recording(short_recording, tmp_path):
    """``--connect-viewer URL`` to a running rerun gRPC server: what arrives is the
    recording's data."""
    server = HeadlessViewer(tmp_path / "received.rrd")
    try:
        assert cli.main(["view", short_recording.path, "--connect-viewer", server.url]) == 0
    finally:
        server.stop()
    assert_rows_equal(server.rows(), expected_series(short_recording))


def test_live_view_to_a_viewer_and_a_file_at_once(tmp_path):
    """LiveView: one sink per output (viewer: short flushes; file: long ones), same data."""
    rec = write_synthetic(tmp_path / "src.mcap", steps=30, seed=9)
    server = HeadlessViewer(tmp_path / "viewer.rrd")
    try:
        view = LiveView(
            "connect",
            url=server.url,
            save=tmp_path / "file.rrd",
            recording_id="tee",
            display_flush_s=0.0,
            file_flush_s=3600.0,
        )
        for topic, log_ns, data in rec.messages:
            view.log_payload(topic, data, log_ns)
        view.count_rejected("overflow", 2)
        view.close()
    finally:
        server.stop()
    exp = expected_series(rec)
    file_rows = read_rrd(tmp_path / "file.rrd")["rows"]
    assert_rows_equal(file_rows, exp)
    assert_rows_equal(server.rows(), exp)
    assert view.stats()["rejected"] == {"negative": 2, "not_json": 2, "overflow": 2}


def _listening(port: int) -> set[str]:
    """Local addresses listening on ``port`` (IPv4 and IPv6), from /proc/net."""
    addrs = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(name):
            continue
        with open(name) as f:
            next(f)
            for line in f:
                parts = line.split()
                local, state = parts[1], parts[3]
                host, p = local.rsplit(":", 1)
                if state == "0A" and int(p, 16) == port:
                    addrs.add(host)
    return addrs


def test_serve_web_listens_on_loopback_only_and_tees_to_rrd(tmp_path):
    stream = open_stream("serve-web", recording_id="web-test", path=tmp_path / "tee.rrd")
    try:
        g = int(stream.url.split(":")[2].split("/")[0])
        w = int(stream.web_url.split(":")[2].split("/")[0])
        sink = RerunSink(stream.rec)
        obs = M.Obs(
            run_id="r",
            section="s1",
            seq=0,
            t=0,
            dt_s=1.0,
            a=0,
            b=0,
            m=1,
            n=0,
            l=10,
            v_free_kmh=100.0,
            L_m=1000.0,
        )
        assert sink.log_payload("hqm/s1/obs", obs.encode(), 1)
        sink.close()
        deadline = time.monotonic() + 10
        while not _listening(w) and time.monotonic() < deadline:
            time.sleep(0.05)
        for port in (g, w):
            addrs = _listening(port)
            assert addrs, port
            # 0100007F is 127.0.0.1; anything else (00000000 = 0.0.0.0) is a leak
            assert addrs <= {"0100007F", "0000000000000000FFFF00000100007F"}, (port, addrs)
    finally:
        stream.close()
    assert stream.process is not None and stream.process.poll() is not None
    assert read_rrd(tmp_path / "tee.rrd")["rows"]["/s1/total/observed"] == [(0, 0, 1, (1.0,))]


def test_rerun_cli_is_available():
    assert shutil.which(rerun_executable()) or Path(rerun_executable()).is_file()


def test_shedding_shows_as_series_per_section_and_twin(tmp_path):
    """A twin that shed work (params.shed, status.load: schema 5): the level applied per obs
    under the section, the twin's lag, backlog and level under its status key, in one plot."""
    from hqm_twin.publishers.synthetic import make_corridor
    from hqm_twin.twin.core import TwinConfig, TwinCore

    core = TwinCore(TwinConfig(snapshot_s=0.0))
    cor = make_corridor(1, 12, seed=2)
    stream = open_stream("save", recording_id="shed", path=tmp_path / "shed.rrd")
    sink = RerunSink(stream.rec, flush_interval_s=None)
    levels = [0, 0, 3, 3, 1, 0, 3, 2, 2, 0, 0, 3]
    applied = []
    for t, lv in enumerate(levels):
        obs = cor[0].obs(t, "r")
        assert sink.log_payload(f"hqm/{obs.section}/obs", obs.encode(), t)
        for k, p in core.handle(f"hqm/{obs.section}/obs", obs.encode(), lv):
            assert sink.log_payload(k, p, t)
            if k.endswith("/params"):
                applied.append(float(json.loads(p).get("shed", 0)))
    status = M.Status(
        run_id="_twin", section="_twin", seq=0, t=11, dt_s=1.0, role="twin", sections=1,
        received=12, accepted=12, v=5,
        load={"lag_s": 0.7, "backlog": 40, "level": 2, "shed": {"0": 5, "3": 4}},
    )  # fmt: skip
    assert sink.log_payload("hqm/_twin/status", status.encode(), 99)
    sink.close()
    stream.close()
    sec = cor[0].name
    got = read_rrd(tmp_path / "shed.rrd")["rows"]
    assert [r[3][0] for r in got[f"/{sec}/load/shed"]] == applied  # every obs, 0s too
    assert applied[2] == 3.0 and applied[4] == 1.0
    assert got["/_twin/load/lag_s"] == [(11, 11_000_000_000, 99, (0.7,))]
    assert got["/_twin/load/backlog"][0][3] == (40.0,)
    q = blueprint_queries(tmp_path / "shed.rrd")
    name = f"{sec}: overload (shed level applied; twin lag [s], backlog, level)"
    assert q[name] == [f"+ /{sec}/load/**", "+ /_twin/load/**"]


def test_what_the_twin_shed_and_dropped_shows_beside_its_lag(tmp_path):
    """status.load's obs trained per shed level and status.rejected's overflow (the obs the
    twin dropped at its full inbox, schema 6 lists which) are series under the twin's status
    key, in the overload plot: read back from the .rrd, one row per status, as published."""
    stream = open_stream("save", recording_id="drops", path=tmp_path / "drops.rrd")
    sink = RerunSink(stream.rec, flush_interval_s=None)
    rows = [  # (t, obs per level, overflow, drops)
        (5, {"0": 40, "1": 0, "2": 0, "3": 0, "4": 0}, 0, {}),
        (9, {"0": 52, "1": 8, "2": 0, "3": 3, "4": 0}, 6,
         {"ranges": {"s1": [["r", 60, 65]]}, "obs": 6, "unlisted": 0}),
        (14, {"0": 52, "1": 8, "2": 1, "3": 9, "4": 30}, 11,
         {"ranges": {"s1": [["r", 90, 94]]}, "obs": 11, "unlisted": 0}),
    ]  # fmt: skip
    for i, (t, shed, over, drops) in enumerate(rows):
        status = M.Status(
            run_id="_twin", section="_twin", seq=i, t=t, dt_s=1.0, role="twin", sections=1,
            received=100, accepted=100, rejected={"overflow": over} if over else {},
            v=6 if drops else 5, drops=drops,
            load={"lag_s": 0.1 * i, "backlog": 3 * i, "level": i, "shed": shed},
        )  # fmt: skip
        assert sink.log_payload("hqm/_twin/status", status.encode(), 100 + i)
    sink.close()
    stream.close()
    got = read_rrd(tmp_path / "drops.rrd")["rows"]
    for k in range(5):
        assert [r[3][0] for r in got[f"/_twin/load/trained/{k}"]] == [
            float(shed[str(k)]) for _t, shed, _o, _d in rows
        ], k
    assert [r[3][0] for r in got["/_twin/load/dropped"]] == [0.0, 6.0, 11.0]
    assert [r[0] for r in got["/_twin/load/dropped"]] == [5, 9, 14]  # on the step timeline
    assert [r[3][0] for r in got["/_twin/load/level"]] == [0.0, 1.0, 2.0]
    # the rejected view has the overflow too (as every rejection reason)
    assert [r[3][0] for r in got["/_twin/rejected/twin/overflow"]] == [6.0, 11.0]
