"""The approach's length as a knob (``road.upstream_m``, ``--upstream M``): the net SUMO drives
is that long, the roadside unit (obs.up_eta_*) reaches as far (at most MAX_UP_BINS bins), the
override is validated like the file's value and reaches the publisher of ``hqm run``."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import libsumo
import pytest
from hqm_twin.bus import session as bus
from hqm_twin.publishers.network import SRC_M
from hqm_twin.publishers.scenario import (
    SCENARIO_DIR,
    UPSTREAM_MAX_M,
    ScenarioError,
    add_scenario_args,
    load_scenario,
    parse_scenario,
    shipped,
)
from hqm_twin.publishers.testbed import UP_BIN_S, Testbed
from hqm_twin.replay.reader import open_recording
from hqm_twin.run import RunOptions, run
from hqm_twin.twin.messages import MAX_UP_BINS, decode


def _bins(upstream_m: float, v_kmh: float = 100.0) -> int:
    return min(MAX_UP_BINS, int((upstream_m - SRC_M) / (v_kmh / 3.6) / UP_BIN_S))


def test_upstream_override_is_validated_and_recorded() -> None:
    sc = load_scenario("stationary")
    short = sc.with_overrides(upstream_m=1500)
    assert short.road.upstream_m == 1500.0 and sc.road.upstream_m == 9500.0
    assert dict(short.overrides) == {"road.upstream_m": 1500.0}
    assert short.to_dict()["road"]["upstream_m"] == 1500.0
    assert short.with_overrides(seed=3).road.upstream_m == 1500.0  # kept by later overrides
    for bad, why in ((599.0, ">= 600"), (UPSTREAM_MAX_M + 1, "<= 50000"), (float("inf"), "finite")):
        with pytest.raises(ScenarioError, match=why) as e:
            sc.with_overrides(upstream_m=bad)
        assert e.value.field == "road.upstream_m"
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    a = p.parse_args(["--upstream", "3000"])
    assert sc.with_args(a).road.upstream_m == 3000.0
    assert sc.with_args(p.parse_args([])) is sc  # no flag, no change


def test_a_long_approach_is_driven_and_seen_to_its_end() -> None:
    """3 km upstream: SUMO's approach edge is 2.6 km, every obs has the bins 2.8 km reach at
    100 km/h (20, not the 1.5-km road's 9), and humans inserted at t = 0 are seen far out
    (ETA beyond that road's 45 s) long before any reaches the section."""
    sc = load_scenario("stationary").with_overrides(duration_s=40, upstream_m=3000)
    k = _bins(3000)
    assert k == 20 > _bins(1500) == 9
    with Testbed(sc) as tb:
        assert libsumo.lane.getLength("approach_0") == pytest.approx(3000 - 2 * SRC_M)
        obs = list(tb)
    assert all(len(o.up_eta_a) == len(o.up_eta_b) == k for o in obs)
    assert sum(o.a for o in obs) == 0  # nothing has reached the section yet
    far = [sum(o.up_eta_a[9:]) + sum(o.up_eta_b[9:]) for o in obs]
    assert far[-1] >= 20  # ~40 s of 3730 veh/h of humans, all beyond the default reach


def test_the_shipped_default_road_reaches_300_s() -> None:
    """Every shipped scenario (and a file without the key) drives 9.5 km before the section,
    and the roadside unit then publishes the full MAX_UP_BINS = 64 bins of 5 s (320 s):
    9.3 km at 100 km/h (the shipped files' top speed) need 335 s."""
    files = [*shipped(), *sorted(str(p) for p in (SCENARIO_DIR / "more").glob("*.toml"))]
    assert len(files) >= 5
    for name in files:
        assert load_scenario(name).road.upstream_m == 9500.0, name
    assert parse_scenario('section = "x"\n').road.upstream_m == 9500.0
    assert _bins(9500) == MAX_UP_BINS == 64
    sc = load_scenario("stationary").with_overrides(duration_s=2)
    assert sc.overrides == (("duration_s", 2.0),)  # the road is the file's own
    with Testbed(sc) as tb:
        assert libsumo.lane.getLength("approach_0") == pytest.approx(9500 - 2 * SRC_M)
        obs = list(tb)
    assert [(len(o.up_eta_a), len(o.up_eta_b)) for o in obs] == [(64, 64)] * 2
    assert decode(obs[-1].encode()) == obs[-1]


def test_the_reach_is_capped_at_the_message_limit() -> None:
    sc = load_scenario("stationary").with_overrides(duration_s=2, upstream_m=20_000)
    with Testbed(sc) as tb:
        obs = list(tb)
    assert [len(o.up_eta_a) for o in obs] == [MAX_UP_BINS] * 2
    assert decode(obs[-1].encode()) == obs[-1]  # a capped obs is a valid obs


def test_hqm_run_passes_the_upstream_to_its_publisher(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    out = tmp_path / "run"
    run(
        RunOptions(
            scenario="stationary",
            duration_s=20,
            upstream_m=3000,
            out=out,
            progress=False,
            rrd=False,
            bus=bus.BusOptions(listen=(ep,)),
        )
    )
    rec = open_recording(out / "run.mcap")
    cfg = json.loads(rec.metadata["hqm.run"]["scenario_config"])
    assert cfg["road"]["upstream_m"] == 3000.0
    assert cfg["overrides"]["road.upstream_m"] == 3000.0
    obs = [decode(m.data) for m in rec.messages() if m.kind == "obs"]
    assert len(obs) == 20 and all(len(o.up_eta_a) == _bins(3000) for o in obs)


def test_upstream_is_refused_where_there_is_no_road() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hqm_twin.cli", "publish", "--synthetic", "1", "--upstream", "3000"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--upstream" in r.stderr and "synthetic" in r.stderr
