"""``hqm run`` end to end: real libsumo, real zenoh, real MCAP and .rrd."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import zlib
from dataclasses import replace
from pathlib import Path

import jsonschema
import pytest
from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import dumps, summarize
from hqm_twin.replay.verb import verify
from hqm_twin.run import RunOptions, run
from hqm_twin.twin.core import PHASE_STEPS
from hqm_twin.twin.messages import decode
from hqm_twin.twin.trainer import TrainerConfig

DURATION = 240


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run")
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    s = run(
        RunOptions(
            scenario="stationary",
            upstream_m=1500,
            duration_s=DURATION,
            seed=2,
            out=out,
            progress=False,
            bus=bus.BusOptions(listen=(ep,)),
        )
    )
    return out, s


def test_summary_has_every_field_with_sane_values(short_run) -> None:
    out, _ = short_run
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["scenario"] == "stationary" and on_disk["seed"] == 2
    assert on_disk["duration_s"] == DURATION
    # the road SUMO drove (pinned to 1.5 km here; the shipped default is 9.5 km)
    assert on_disk["road"]["upstream_m"] == 1500.0 and on_disk["road"]["lanes_up"] == 3
    e = on_disk["error"]
    for k in (
        "whole_run",
        "after_warmup",
        "warmup_s",
        "forecast_60s",
        "forecast_300s",
        "persistence_300s",
    ):
        assert k in e
    assert 0 < e["whole_run"] < 0.5
    assert e["after_warmup"] is None  # 240 s is inside the 400-s warm-up
    # forecasts are scored after the warm-up too: none in a 240-s run, hindcasts are
    assert e["forecast_60s"] is None and e["persistence_60s"] is None
    assert 0 < e["hindcast_60s"] < 1.0
    th = on_disk["theta"]
    assert 2 <= th["T_s"] <= 200 and 0.05 <= th["rho"] <= 1
    assert 720 <= th["F_veh_per_h"] <= 18000 and 1 <= th["gamma"] <= 6
    assert on_disk["delta_star_s"] is None or 0 < on_disk["delta_star_s"] < 60
    assert on_disk["messages"] == {
        "obs": DURATION,
        "pred": DURATION,
        "params": DURATION,
        "policy": DURATION,
    } | {
        k: v for k, v in on_disk["messages"].items() if k not in ("obs", "pred", "params", "policy")
    }
    assert on_disk["wall_s"] > 0
    assert all(on_disk["checks"].values()), on_disk["checks"]
    # at full speed the publisher is credit-paced by the twin's and the recorder's acks
    flow = on_disk["publisher"]["flow"]
    assert flow["paced"] and flow["consumers"] == 2, flow
    assert flow["consumers_lost"] == flow["consumer_dropped"] == flow["outstanding"] == 0
    assert on_disk["recorder"]["overflow"] == 0 and on_disk["twin"]["dropped"] == 0
    assert on_disk["checks"]["nothing_dropped"] is True
    # the timeline: SUMO starts before the barrier and the consumers' acks (it overlaps
    # the roles coming up), the first put waits for both consumers, phases in order
    tl = on_disk["timeline_s"]
    order = [
        "start",
        "session",
        "publisher_spawned",
        "publisher.publish",
        "publisher.sumo_started",
        "publisher.barrier",
        "publisher.consumers",
        "publisher.last_put",
        "publisher.drained",
        "publisher_done",
        "recorded",
        "attached",
        "twin_stopped",
        "viewer_stopped",
        "stopped",
        "closed",
        "read_back",
        "summary_verified",  # the live summary held: the read-back has the same payloads
        "summarized",
    ]
    assert set(order) | {"roles_up"} == set(tl), tl
    assert [tl[k] for k in order] == sorted(tl[k] for k in order), tl
    assert tl["roles_up"] <= tl["publisher.barrier"], tl
    assert "timeline" not in on_disk["publisher"]  # moved into timeline_s
    assert on_disk["publisher"]["collisions"] == 0 and on_disk["publisher"]["teleports"] == 0


def test_live_summary_is_the_read_back_summary(short_run) -> None:
    # summary.json's figures were summed up live (LiveSummary) and used because the
    # recording holds the same payloads: they are those of summarize() on the read-back
    out, _ = short_run
    on_disk = json.loads((out / "summary.json").read_text())
    msgs = [(m.kind or "", m.data) for m in open_recording(out / "run.mcap").messages()]
    again = json.loads(dumps(summarize(msgs, scenario="stationary", duration_s=DURATION, seed=2)))
    assert "summary_verified" in on_disk["timeline_s"]
    assert {k: on_disk[k] for k in again} == again


def test_recording_holds_every_step_once_and_validates(short_run) -> None:
    out, _ = short_run
    rec = open_recording(out / "run.mcap")
    assert rec.complete
    validators = {k: jsonschema.Draft202012Validator(s) for k, s in rec.schemas.items()}
    by_kind: dict[str, list] = {}
    for m in rec.messages():
        assert m.kind is not None, m.topic
        validators[m.kind].validate(json.loads(m.data))
        by_kind.setdefault(m.kind, []).append(decode(m.data, expected=m.kind))
    for kind in ("obs", "pred", "params", "policy"):
        msgs = by_kind[kind]
        assert [x.t for x in msgs] == list(range(DURATION)), kind
        assert [x.seq for x in msgs] == list(range(DURATION)), kind
    assert {x.obs_seq for x in by_kind["pred"]} == {x.seq for x in by_kind["obs"]}
    meta = rec.metadata
    assert meta["hqm.run"]["scenario"] == "stationary" and meta["hqm.run"]["seed"] == "2"
    assert "config" in meta["hqm.twin"] and "sumo" in json.dumps(meta["hqm.versions"]).lower()
    assert any(name.endswith(".toml") for name, _, _ in rec.attachments)


def test_live_recording_replays_identically(short_run) -> None:
    out, _ = short_run
    r = verify(out / "run.mcap")
    assert r.identical, r.difference and r.difference.describe()
    # hqm run snapshots every 60 s, at the section's own phase of the period
    off = 60.0 * (zlib.crc32(b"stationary") % PHASE_STEPS) / PHASE_STEPS
    states = sum(1 for t in range(1, DURATION) if 0 <= (t - off) % 60 < 1)
    assert states >= 1
    assert r.compared == 3 * DURATION + states
    assert sum(n for k, n in r.recorded.items() if k.endswith("/state")) == states


def test_rrd_written_and_verified(short_run) -> None:
    out, s = short_run
    rrd = out / "run.rrd"
    assert rrd.stat().st_size > 10_000
    p = subprocess.run(
        [str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert s["viewer"]["logged"]["pred"] == DURATION


def test_cli_bad_scenario_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('section = "x"\nduration_s = -5\n')
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "hqm_twin.cli",
            "run",
            "--scenario",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2
    assert "duration_s" in p.stderr and "Traceback" not in p.stderr


def _loop_run(tmp_path: Path, close_loop: bool, decision: str, duration_s: float = 200, **trainer):
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    return run(
        RunOptions(
            trainer=replace(TrainerConfig(), **trainer),
            scenario="stationary",
            upstream_m=1500,
            duration_s=duration_s,
            seed=4,
            out=tmp_path,
            progress=False,
            rrd=False,
            close_loop=close_loop,
            decision=decision,
            bus=bus.BusOptions(listen=(ep,)),
        )
    )


def test_close_loop_applies_the_twins_headway(tmp_path: Path) -> None:
    """Control messages reach the controller and change the measured headways: the closed
    form's Δ* (decision closed_form) is what the publisher applies, and the platoons' gaps
    at the lane drop (hard platoons) are no shorter than it once it is on, where the same
    seed without control has shorter ones. The twin's F is held at most 2000 veh/h and γ at 1
    (Δ* 18-50 s), so that its Δ* exceeds a hard platoon's own passing time (7.7 s), below
    which a head-to-head headway changes nothing (the learned Δ* is about 4 s here)."""
    bounds = {"theta0": (37.0, 0.5, 2000.0, 1.0), "F_max_veh_per_h": 2000.0, "gamma_max": 1.0}
    s = _loop_run(tmp_path / "loop", True, "closed_form", 600, **bounds)
    assert all(s["checks"].values())
    rec = open_recording(tmp_path / "loop" / "run.mcap")
    controls = [decode(m.data) for m in rec.messages() if m.kind == "control"]
    obs = [decode(m.data) for m in rec.messages() if m.kind == "obs"]
    assert len(controls) > 100
    assert all(c.source == "twin" and c.headway_s > 0 for c in controls)
    applied = [o.headway_s for o in obs]
    assert applied[0] == 0.0  # nothing commanded before the first obs
    commanded = {round(c.headway_s, 9) for c in controls}
    late = [round(h, 9) for h in applied[-50:]]
    assert all(h in commanded for h in late), "the publisher applies the twin's Δ*"
    # the measured headways: consecutive platoons at the lane drop, after 60 s of control
    free = _loop_run(tmp_path / "free", False, "closed_form", 600)
    lo = min(c.headway_s for c in controls[60:])

    def gaps(summary: dict) -> list[float]:
        p = [t for t in summary["publisher"]["platoon_passing_s"] if t > 120]
        return [b - a for a, b in itertools.pairwise(p)]

    assert len(gaps(s)) >= 5 and len(gaps(free)) >= 5
    assert min(gaps(s)) >= lo - 1.0, (gaps(s), lo)
    assert min(gaps(free)) < lo - 1.0, (gaps(free), lo)


def test_guarded_close_loop_keeps_zero_while_unsure(tmp_path: Path) -> None:
    s = _loop_run(tmp_path, True, "guarded", 200)
    assert all(s["checks"].values())
    rec = open_recording(tmp_path / "run.mcap")
    controls = [decode(m.data) for m in rec.messages() if m.kind == "control"]
    policy = [decode(m.data) for m in rec.messages() if m.kind == "policy"]
    obs = [decode(m.data) for m in rec.messages() if m.kind == "obs"]
    assert len(controls) > 100 and all(c.headway_s == 0.0 for c in controls)
    assert all(p.applied_s == 0.0 and p.decision != "sure" for p in policy)
    assert {p.decision for p in policy} <= {"warm_up", "F_le_b"}  # 200 s < the 300-s window
    assert all(o.headway_s == 0.0 for o in obs)


def test_live_summary_is_used_only_for_the_same_payloads_in_order() -> None:
    from hqm_twin.run import LiveSummary
    from hqm_twin.twin.messages import Obs, key_of

    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    obs = [
        Obs(run_id="r", section="s1", seq=t, t=t, dt_s=1.0, a=1, b=0, m=t, n=0, l=5,
            v_free_kmh=100.0, L_m=1000.0).encode()
        for t in range(3)
    ]  # fmt: skip
    with bus.open_session(bus.BusOptions(listen=(ep,))) as s:
        live = LiveSummary(s, "s1")
        pub = s.declare_publisher(key_of("s1", "obs"))
        for p in obs:
            pub.put(p)
        assert live.wait_for({"obs": 3}, timeout=10.0)
        live.close()
        pub.undeclare()
    same = [("status", b"{}")] + [("obs", p) for p in obs]  # other kinds do not count
    assert live.matches(same)
    assert not live.matches([("obs", p) for p in reversed(obs)])  # another order
    assert not live.matches([("obs", p) for p in obs[:2]])  # one missing
    changed = obs[2].replace(b'"m":2', b'"m":3')
    assert not live.matches([("obs", obs[0]), ("obs", obs[1]), ("obs", changed)])
