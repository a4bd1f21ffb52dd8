"""Scenario files: the shipped ones load; bad ones get an error naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest
from hqm_twin.publishers.scenario import ScenarioError, load_scenario, parse_scenario, shipped


def test_shipped_scenarios_load_with_the_paper_figures() -> None:
    assert {"stationary", "nonstationary"} <= set(shipped())
    st = load_scenario("stationary")
    assert st.section == "stationary"
    assert st.duration_s == 7200
    assert (st.road.lanes_up, st.road.lanes_down) == (3, 2)
    assert st.demand.platoon_size == 10
    assert st.demand.cav_veh_per_h == pytest.approx(1270, abs=1)
    assert st.road.length_m / (100 / 3.6) == pytest.approx(37, abs=0.1)
    assert st.speed_kmh(0) == st.speed_kmh(7200) == 100
    assert 'section = "stationary"' in st.source_text
    ns = load_scenario("nonstationary")
    assert ns.speed_kmh(0) == 100
    assert ns.speed_kmh(3600) == pytest.approx(80)
    assert ns.speed_kmh(7200) == pytest.approx(60)
    assert ns.speed_kmh(9000) == pytest.approx(60)
    # hard platoons by default in every shipped scenario (and the three in more/), at 0.1 s
    more = sorted((Path(st.source).parent / "more").glob("*.toml"))
    assert len(more) == 3
    for sc in [st, ns, *map(load_scenario, more)]:
        assert (sc.platoons.kind, sc.platoons.lane, sc.step_s) == ("hard", 1, 0.1), sc.source
    # a file without the key keeps the first build's soft platoons
    old = parse_scenario('section = "old"\n')
    assert (old.platoons.kind, old.step_s) == ("soft", 0.5)


def test_load_by_path_and_overrides(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text('section = "mine"\n[road]\nlanes_up = 4\nlanes_down = 3\n')
    sc = load_scenario(p)
    assert sc.section == "mine" and sc.road.lanes_up == 4 and sc.road.lanes_down == 3
    sc2 = sc.with_overrides(duration_s=60, seed=7, headway_s=4.5)
    assert (sc2.duration_s, sc2.seed, sc2.headway_s) == (60, 7, 4.5)
    assert sc2.to_dict()["overrides"] == {"duration_s": 60.0, "seed": 7, "headway_s": 4.5}
    assert sc2.source_text == sc.source_text
    assert sc.duration_s == 7200  # frozen original untouched
    with pytest.raises(ScenarioError) as e:
        sc.with_overrides(headway_s=-1)
    assert e.value.field == "headway_s"


@pytest.mark.parametrize(
    ("text", "field", "words"),
    [
        ('section = "x"\nduration_s = [', "<toml>", "malformed TOML"),
        ('section = "x"\ncolour = 3\n', "colour", "unknown key"),
        ('section = "x"\n[road]\nlanes = 3\n', "road.lanes", "unknown key"),
        ('section = "x"\n[road]\nlanes_up = "three"\n', "road.lanes_up", "expected an integer"),
        ('section = "x"\nduration_s = -5\n', "duration_s", "out of range"),
        ('section = "x"\n[demand]\ncav_share = 1.5\n', "demand.cav_share", "out of range"),
        ('section = "x"\n[demand]\nplatoon_size = 0\n', "demand.platoon_size", "out of range"),
        ('section = "x"\n[road]\nlanes_up = 2\nlanes_down = 3\n', "road.lanes_down", "impossible"),
        (
            'section = "x"\n[road]\nlength_m = 100\nbottleneck_m = 90\n',
            "road.bottleneck_m",
            "impossible",
        ),
        ('section = "x"\n[sim]\nstep_s = 0.4\ndt_s = 1.0\n', "sim.dt_s", "multiple"),
        ('section = "x"\n[cav]\ntau_s = 0.2\n', "cav.tau_s", "impossible"),
        (
            'section = "x"\n[speed]\nprofile_kmh = [[0, 100], [0, 60]]\n',
            "speed.profile_kmh[1][0]",
            "increase",
        ),
        (
            'section = "x"\n[speed]\nprofile_kmh = [[0, -1]]\n',
            "speed.profile_kmh[0][1]",
            "out of range",
        ),
        ('section = "x"\n[cav]\nplatoons = "rigid"\n', "cav.platoons", "expected one of"),
        ('section = "x"\n[cav]\nplatoons = "hard"\n', "sim.step_s", "impossible"),
        (
            'section = "x"\n[cav]\nplatoons = "hard"\nlane = 0\n[sim]\nstep_s = 0.1\n',
            "cav.lane",
            "out of range",
        ),
        (
            'section = "x"\n[cav]\nplatoons = "hard"\nlane = 3\n[sim]\nstep_s = 0.1\n',
            "cav.lane",
            "out of range",
        ),
        ('section = "x"\n[cav]\nlane = 1\n', "cav.lane", "only meaningful"),
        (
            'section = "x"\n[demand]\nplatoon_size = 12\n[cav]\nplatoons = "hard"\n'
            "[sim]\nstep_s = 0.1\n",
            "demand.platoon_size",
            "departure edge",
        ),
        ('section = "a b"\n', "section", "expected 1-64"),
        ("duration_s = 60\n", "section", "missing"),
        ('section = "x"\nroad = 3\n', "road", "expected a table"),
    ],
)
def test_bad_scenarios_name_the_field(text: str, field: str, words: str, tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert e.value.field == field
    assert words in e.value.reason
    assert field in str(e.value) and str(p) in str(e.value)


def test_unknown_name_lists_the_shipped_ones() -> None:
    with pytest.raises(ScenarioError) as e:
        load_scenario("no-such-scenario")
    assert "stationary" in str(e.value)
    with pytest.raises(ScenarioError):
        parse_scenario("section = 5")


def test_hqm_publish_rejects_a_bad_scenario_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hqm_twin.cli import main

    p = tmp_path / "bad.toml"
    p.write_text('section = "x"\n[road]\nlanes_up = 2\nlanes_down = 3\n')
    assert main(["publish", "--scenario", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "road.lanes_down" in err and "impossible" in err
    assert main(["publish", "--headway", "-2", "--no-progress"]) == 2
    assert "headway_s" in capsys.readouterr().err
