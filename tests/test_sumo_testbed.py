"""The SUMO testbed on real libsumo: exact counting, SUMO's own detector, headway regulation.

Each shipped scenario runs for 10 simulated minutes (about 1-2 s of wall time each).
"""

from __future__ import annotations

import dataclasses
import itertools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib
from hqm_twin.publishers import sumo_files
from hqm_twin.publishers.network import build_network
from hqm_twin.publishers.scenario import Scenario, load_scenario
from hqm_twin.publishers.testbed import Testbed, mean_delay

DURATION_S = 600.0


def _bn_length(sc: Scenario) -> float:
    """The length of ``bn`` as netconvert built it (the junction takes a few metres)."""
    net = sumolib.net.readNet(str(build_network(sc.road, sc.speed_kmh(0) / 3.6).net))
    return float(net.getLane("bn_0").getLength())


def _e3_file(tmp_path: Path, sc: Scenario) -> Path:
    """An E3 (multi-entry-exit) detector over the section: sec start to bn end.

    SUMO's E3 counts a vehicle in when its front passes an entry and out when its *back*
    passes an exit; our section holds a vehicle while its *front* is on it. So the exits
    sit one vehicle length (5 m, every vehicle) before the end of ``bn``.
    """
    bn_length = _bn_length(sc)
    entries = "".join(f'<detEntry lane="sec_{i}" pos="0"/>' for i in range(sc.road.lanes_up))
    exits = "".join(
        f'<detExit lane="bn_{i}" pos="{bn_length - 5.0:.2f}"/>' for i in range(sc.road.lanes_down)
    )
    p = tmp_path / "e3.add.xml"
    p.write_text(
        f'<additional><entryExitDetector id="e3" period="100000" '
        f'file="{tmp_path / "e3.out.xml"}">{entries}{exits}</entryExitDetector></additional>'
    )
    return p


@pytest.mark.parametrize("name", ["stationary", "nonstationary"])
def test_counts_conserve_match_sumo_e3_and_platoons_are_whole(name: str, tmp_path: Path) -> None:
    import libsumo

    sc = load_scenario(name).with_overrides(upstream_m=1500, duration_s=DURATION_S)
    l = sc.demand.platoon_size
    e3 = _e3_file(tmp_path, sc)
    cum_a = cum_b = 0
    peak = 0
    with Testbed(sc, additional_files=[e3]) as tb:
        assert tb.L_m == pytest.approx(sc.road.length_m, abs=1.0)
        assert tb.L_m / (100 / 3.6) == pytest.approx(37.0, abs=0.3)
        bn_len = libsumo.lane.getLength("bn_0")
        assert bn_len == pytest.approx(sc.road.bottleneck_m, abs=5)
        for t, obs in enumerate(tb):
            assert (obs.t, obs.seq) == (t, t)
            assert obs.run_id == f"{name}-s{sc.seed}"
            assert obs.b % l == 0, f"b={obs.b} at t={t} is not whole platoons"
            assert obs.l == l and obs.headway_s == 0.0
            assert obs.v_free_kmh == pytest.approx(sc.speed_kmh(t * sc.dt_s))
            cum_a += obs.a
            cum_b += obs.b
            # physical conservation: in - out = on, per class
            on = tb.on_section()
            assert sum(1 for v in on if v.startswith("h")) == obs.m
            assert sum(1 for v in on if v.startswith("p")) == obs.n
            assert cum_a - tb.cum_out["human"] == obs.m
            assert tb.cum_in["cav"] - tb.cum_out["cav"] == obs.n
            # batched conservation: whole platoons in - out = on + members still to come
            assert cum_b - tb.cum_out["cav"] == obs.n + tb.pending
            assert 0 <= tb.pending
            # SUMO's own measurement of the same stretch
            ids = libsumo.multientryexit.getLastStepVehicleIDs("e3")
            cav = sum(1 for v in ids if v.startswith("p"))
            assert (len(ids) - cav, cav) == (obs.m, obs.n), f"t={t}"
            peak = max(peak, obs.m + obs.n)
        s = tb.summary()
    assert s["steps"] == sc.steps == 600
    assert s["collisions"] == 0 and s["teleports"] == 0
    assert cum_b >= 5 * l and cum_a > 300  # the demand is really there
    assert peak > 40
    assert s["vehicles_in"]["human"] == cum_a
    outcomes = tb.outcomes()
    assert len(outcomes) == s["vehicles_out"]["human"] + s["vehicles_out"]["cav"]
    assert all(o.travel_time_s > 0 and o.free_flow_s > 0 for o in outcomes)
    assert all(o.t_bottleneck_s is not None for o in outcomes)
    d = mean_delay(outcomes)
    assert set(d) == {"human", "cav", "all"} and -5 < d["all"] < 120
    if name == "nonstationary":
        assert obs.v_free_kmh == pytest.approx(100 - 40 * (DURATION_S - 1) / 7200)


def _gaps(headway_s: float) -> tuple[np.ndarray, dict]:
    sc = load_scenario("stationary").with_overrides(
        upstream_m=1500, duration_s=DURATION_S, headway_s=headway_s
    )
    with Testbed(sc) as tb:
        for obs in tb:
            assert obs.headway_s == headway_s
        passing = np.array(tb.platoon_passing_times())
        return np.diff(passing), tb.summary()


GAP_TOLERANCE_S = 1.0  # two sub-steps: the passing time is known to 0.5 s


def test_headway_regulation_keeps_platoons_apart_at_the_bottleneck() -> None:
    delta = 12.0
    free, s0 = _gaps(0.0)
    assert len(free) >= 8
    assert (free < delta).any(), "unregulated platoons should come closer than Δ sometimes"
    regulated, s1 = _gaps(delta)
    assert len(regulated) >= 8
    assert (regulated >= delta - GAP_TOLERANCE_S).all(), regulated
    assert (regulated > 0).all()  # platoons pass in order
    for s in (s0, s1):
        assert s["collisions"] == 0 and s["teleports"] == 0


def _trips_obs_gaps(tmp_path: Path, headway_s: float) -> tuple[list, list, np.ndarray]:
    """A 5-min stationary run: SUMO's tripinfo lines, the obs (headway field cleared) and
    the platoon gaps at the lane drop."""
    sc = load_scenario("stationary").with_overrides(
        upstream_m=1500, duration_s=300.0, headway_s=headway_s
    )
    folder = tmp_path / f"d{headway_s:g}"
    with Testbed(sc, files_dir=folder, tripinfo=True) as tb:
        obs = [dataclasses.replace(o, headway_s=0.0).encode() for o in tb]
        gaps = np.diff(tb.platoon_passing_times())
    trips = [el.attrib for _e, el in ET.iterparse(folder / "tripinfo.xml") if el.tag == "tripinfo"]
    return trips, obs, gaps


def test_a_headway_that_binds_nowhere_leaves_the_run_of_no_headway(tmp_path: Path) -> None:
    """Δ = 2 s is below the gap at which two hard strings can arrive (one string's passing
    time, ~7.7 s): nothing is held, so SUMO's tripinfo and every obs are Δ = 0's exactly (a
    controller that capped every front at v_free changed them). Δ = 25 s does bind."""
    free_trips, free_obs, free_gaps = _trips_obs_gaps(tmp_path, 0.0)
    assert len(free_trips) > 100 and len(free_gaps) >= 5
    assert free_gaps.min() > 2.0 and (free_gaps < 25.0 - GAP_TOLERANCE_S).any()
    trips, obs, gaps = _trips_obs_gaps(tmp_path, 2.0)
    assert trips == free_trips
    assert obs == free_obs
    assert np.array_equal(gaps, free_gaps)
    trips, obs, gaps = _trips_obs_gaps(tmp_path, 25.0)
    assert trips != free_trips and obs != free_obs
    assert len(gaps) >= 5 and gaps.min() >= 25.0 - GAP_TOLERANCE_S, gaps


def _platoon_gaps(tb: Testbed) -> dict[int, tuple[float, float]]:
    """Follower platoon k -> (its departure, gap to platoon k-1 at the lane drop) [s]."""
    ps = [p for p in tb.platoons() if p["passed_s"] is not None]
    return {
        b["k"]: (b["departed_s"], b["passed_s"] - a["passed_s"])
        for a, b in itertools.pairwise(ps)
        if b["k"] == a["k"] + 1
    }


def test_headway_switched_on_live_regulates_the_platoons_still_upstream() -> None:
    delta, switch_s = 20.0, 200.0
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=DURATION_S)
    with Testbed(sc) as tb:
        for _ in tb:
            pass
        free = _platoon_gaps(tb)
    with Testbed(sc) as tb:
        for obs in tb:
            if obs.t == switch_s - 1:
                tb.set_headway(delta)
            assert obs.headway_s == (0.0 if obs.t < switch_s else delta)
        live = _platoon_gaps(tb)
    after = {k: g for k, (dep, g) in live.items() if dep > switch_s}
    assert len(after) >= 5
    assert min(after.values()) >= delta - GAP_TOLERANCE_S, after
    # the same platoons, unregulated, came closer than delta: the controller acted
    assert min(free[k][1] for k in after) < delta - GAP_TOLERANCE_S
    # before the switch nothing was regulated: those gaps are the free ones
    early = [k for k, (dep, _) in live.items() if dep + 90 < switch_s]  # passed before it
    assert early and all(live[k][1] == free[k][1] for k in early)


def test_set_headway_and_one_simulation_at_a_time() -> None:
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=3)
    with Testbed(sc, run_id="custom") as tb:
        with pytest.raises(RuntimeError, match="already running"), Testbed(sc):
            pass
        first = tb.step()
        tb.set_headway(4.5)
        second = tb.step()
        with pytest.raises(ValueError, match="headway_s"):
            tb.set_headway(float("nan"))
        assert [o.t for o in tb] == [2]
        with pytest.raises(RuntimeError, match="duration is over"):
            tb.step()
    assert (first.headway_s, second.headway_s) == (0.0, 4.5)
    assert first.run_id == "custom"
    with pytest.raises(RuntimeError, match="not running"):
        tb.step()


def test_the_sumocfg_is_written_beside_the_run_and_its_failure_is_raised(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """sumo.sumocfg is saved in a thread while libsumo starts: there once the run is closed;
    a failure to save it (injected here: write_config raises) is raised by close(), after
    libsumo was closed (the next run can start)."""
    import libsumo

    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=3)
    with Testbed(sc, files_dir=tmp_path / "ok") as tb:
        list(tb)
    cfg = (tmp_path / "ok" / "sumo.sumocfg").read_text()
    assert "<sumoConfiguration" in cfg and "hqm-twin: scenario stationary" in cfg

    def fail(*_args: object) -> None:  # fault injection: SUMO could not save the file
        raise RuntimeError("sumo --save-configuration failed: injected")

    monkeypatch.setattr(sumo_files, "write_config", fail)
    with (
        pytest.raises(RuntimeError, match="injected"),
        Testbed(sc, files_dir=tmp_path / "bad") as tb,
    ):
        list(tb)
    assert not libsumo.simulation.isLoaded()
    with Testbed(sc) as tb:
        assert len(list(tb)) == 3


@pytest.mark.parametrize("dt_s", [1.0, 2.0])
def test_other_lane_counts_lengths_platoon_sizes_and_steps(tmp_path: Path, dt_s: float) -> None:
    p = tmp_path / "wide.toml"
    p.write_text(
        'section = "wide"\nduration_s = 300\nseed = 3\n'
        "[road]\nlanes_up = 4\nlanes_down = 2\nlength_m = 700\nbottleneck_m = 80\n"
        "upstream_m = 1500\n"
        "[demand]\ntotal_veh_per_h = 4000\ncav_share = 0.3\nplatoon_size = 4\n"
        f"[sim]\ndt_s = {dt_s}\n"
    )
    sc = load_scenario(p)
    assert sc.steps == 300 / dt_s
    e3 = _e3_file(tmp_path, sc)
    import libsumo

    with Testbed(sc, additional_files=[e3]) as tb:
        assert tb.L_m == pytest.approx(700, abs=1.0)
        total_b = 0
        cum_a = 0
        for obs in tb:
            assert obs.b % 4 == 0 and obs.l == 4 and obs.dt_s == dt_s
            total_b += obs.b
            cum_a += obs.a
            ids = libsumo.multientryexit.getLastStepVehicleIDs("e3")
            cav = sum(1 for v in ids if v.startswith("p"))
            assert (len(ids) - cav, cav) == (obs.m, obs.n)
            assert cum_a - tb.cum_out["human"] == obs.m
            assert total_b - tb.cum_out["cav"] == obs.n + tb.pending
        assert total_b > 0
        assert tb.summary()["teleports"] == 0


def test_a_shorter_run_is_the_beginning_of_a_longer_one() -> None:
    sc = load_scenario("stationary")
    with Testbed(sc.with_overrides(upstream_m=1500, duration_s=240)) as tb:
        long = [o.encode() for o in tb]
    with Testbed(sc.with_overrides(upstream_m=1500, duration_s=150)) as tb:
        short = [o.encode() for o in tb]
    assert len(short) == 150 and short == long[:150]
    assert any(b'"b":10' in o for o in long[:150])  # platoons arrived in the prefix


def _hard_run(tmp_path: Path, headway_s: float, duration_s: float = 300.0) -> tuple:
    """A short stationary run with SUMO's lane-change output; per-step formations."""
    sc = load_scenario("stationary").with_overrides(
        upstream_m=1500, duration_s=duration_s, headway_s=headway_s
    )
    assert sc.platoons.hard and sc.step_s == 0.1
    lc = tmp_path / "lanechanges.xml"
    forms = []
    with Testbed(sc, sumo_args=["--lanechange-output", str(lc)]) as tb:
        for _ in tb:
            forms += tb.platoon_check()
        s = tb.summary()
        passed = len(tb.platoon_passing_times())
    changes = [
        el.attrib for _e, el in ET.iterparse(lc) if el.tag == "change"
    ]  # SUMO's own record of every lane change
    return forms, s, passed, changes


@pytest.mark.parametrize("headway_s", [0.0, 8.0])
def test_hard_platoons_stay_whole_in_one_lane_with_nobody_between(
    tmp_path: Path, headway_s: float
) -> None:
    """Integrity: in >= 99 % of the steps where >= 2 members of a platoon are on ``sec``
    (before the lane drop) they are in one lane, consecutive, in order and at the gap.
    Lane discipline: SUMO's lane-change output has no CAV change, and no other vehicle is
    ever between two members on ``sec`` (per-step lane lists). Regulated too (Δ = 8 s:
    the leader-only cap and the whole-platoon release)."""
    forms, s, passed, changes = _hard_run(tmp_path, headway_s)
    assert s["collisions"] == 0 and s["teleports"] == 0
    assert passed >= 5 and len(forms) > 200
    assert sum(f.ok for f in forms) / len(forms) >= 0.99
    assert all(f.one_lane and f.consecutive for f in forms)
    assert [c for c in changes if c["id"].startswith("p")] == []
    assert any(c["id"].startswith("h") for c in changes)  # humans do merge across them
