"""SUMO files a user can open (issue 15, point 4): every run folder holds the net, the routes,
a ``sumo.sumocfg`` and SUMO's log; the recording attaches them; ``sumo`` running the written
``.sumocfg`` reaches the same vehicles as the run."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from hqm_twin.publishers.testbed import sumo_binary
from hqm_twin.replay.reader import open_recording

HQM = [sys.executable, "-m", "hqm_twin.cli"]
TRIP = re.compile(r'<tripinfo id="([^"]+)" depart="([^"]+)".*? arrival="([^"]+)"')


def trips(path: Path) -> list[tuple[str, str, str]]:
    return TRIP.findall(path.read_text())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # soft platoons: a hard platoon's laneChangeMode 0 is set through libsumo at departure,
    # which a bare `sumo -c sumo.sumocfg` cannot repeat (see publishers/sumo_files.py)
    base = tmp_path_factory.mktemp("sumo")
    scen = base / "soft.toml"
    scen.write_text('section = "stationary"\n[cav]\nplatoons = "soft"\n[sim]\nstep_s = 0.5\n')
    out = base / "run"
    p = subprocess.run(
        [*HQM, "run", "--scenario", str(scen), "--upstream", "1500", "--duration", "240",
         "--tripinfo", "--no-rrd", "--quiet", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    return out


def test_run_folder_holds_the_sumo_files_and_the_recording_attaches_them(run_dir) -> None:
    names = {p.name for p in run_dir.iterdir()}
    assert {"road.net.xml", "demand.rou.xml", "sumo.sumocfg", "sumo.log", "tripinfo.xml"} <= names
    cfg = (run_dir / "sumo.sumocfg").read_text()
    assert '<net-file value="road.net.xml"/>' in cfg  # relative: the folder can move
    assert '<route-files value="demand.rou.xml"/>' in cfg
    assert '<end value="240"/>' in cfg and '<error-log value="sumo.log"/>' in cfg
    assert "no-warnings" not in cfg
    att = {name: data for name, _mt, data in open_recording(run_dir / "run.mcap").attachments}
    assert att["sumo/sumo.sumocfg"] == (run_dir / "sumo.sumocfg").read_bytes()
    assert att["sumo/road.net.xml"] == (run_dir / "road.net.xml").read_bytes()
    assert att["sumo/demand.rou.xml"] == (run_dir / "demand.rou.xml").read_bytes()


def test_sumo_running_the_sumocfg_reaches_the_same_vehicles(run_dir, tmp_path: Path) -> None:
    again = tmp_path / "tripinfo.xml"
    p = subprocess.run(
        [sumo_binary(), "-c", str(run_dir / "sumo.sumocfg"), "--tripinfo-output", str(again),
         "--error-log", str(tmp_path / "sumo.log")],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    ran, replayed = trips(run_dir / "tripinfo.xml"), trips(again)
    assert len(ran) > 100
    assert replayed == ran  # the same vehicles, departing and arriving at the same times
