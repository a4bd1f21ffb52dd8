"""SUMO files a user can open: a run folder with the net, the routes and a ``.sumocfg``.

``prepare(command, scenario, net, routes, folder, ...)`` copies the net beside the routes,
points the SUMO command at those copies, sends SUMO's warnings and errors to ``sumo.log``
instead of switching them off, adds the optional outputs (``--fcd-output fcd.xml``,
``--tripinfo-output tripinfo.xml``), and has SUMO itself save the configuration of that command
as ``sumo.sumocfg`` with relative paths (``sumo --save-configuration``), so

    sumo-gui -c runs/<run>/sumo.sumocfg

shows the run's road and demand, and ``sumo -c`` runs them to the same vehicles. What the file
cannot hold is said in a comment at its top: the platoon headway controller and a changing
free-flow speed act through libsumo during the run, and so does a hard platoon's
laneChangeMode 0 (set on every CAV at departure; SUMO has no route-file attribute for it).
A scenario with soft platoons, Δ = 0 and one speed is reproduced exactly; a hard-platoon run
is not (its CAVs are left to the vType's lane-change parameters).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

from hqm_twin.publishers.scenario import Scenario

NET, ROUTES, CONFIG, LOG = "road.net.xml", "demand.rou.xml", "sumo.sumocfg", "sumo.log"
FCD, TRIPINFO = "fcd.xml", "tripinfo.xml"
# every file a run folder may get from here (hqm run removes stale ones with --force)
FILES = (NET, ROUTES, CONFIG, LOG, FCD, TRIPINFO)


def _set(cmd: list[str], option: str, value: str) -> list[str]:
    """``cmd`` with ``option``'s value replaced (or the pair appended)."""
    out = list(cmd)
    if option in out:
        out[out.index(option) + 1] = value
    else:
        out += [option, value]
    return out


def _drop(cmd: list[str], option: str) -> list[str]:
    out = list(cmd)
    if option in out:
        i = out.index(option)
        del out[i : i + 2]
    return out


def prepare(
    command: Sequence[str],
    scenario: Scenario,
    net: Path,
    folder: Path,
    *,
    fcd: bool = False,
    tripinfo: bool = False,
    config: bool = True,
) -> list[str]:
    """The SUMO command of a run whose files live in ``folder`` (routes already written to
    ``folder / ROUTES``); writes the net copy and (``config``) ``sumo.sumocfg`` there.
    ``config=False``: the caller writes ``sumo.sumocfg`` itself with :func:`write_config`
    of the command returned (the testbed does, while libsumo starts)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(net, folder / NET)
    cmd = _set(list(command), "--net-file", str(folder / NET))
    cmd = _set(cmd, "--route-files", str(folder / ROUTES))
    cmd = _drop(cmd, "--no-warnings")  # warnings go to the log instead
    cmd = _set(cmd, "--error-log", str(folder / LOG))
    if fcd:
        cmd = _set(cmd, "--fcd-output", str(folder / FCD))
    if tripinfo:
        cmd = _set(cmd, "--tripinfo-output", str(folder / TRIPINFO))
    if config:
        write_config(cmd, scenario, folder / CONFIG)
    return cmd


def write_config(cmd: Sequence[str], scenario: Scenario, path: Path) -> None:
    """SUMO saves the configuration of ``cmd`` (plus ``--end``) to ``path``, relative paths.

    ``sumo --save-configuration`` exits once the file is written: it opens neither the net,
    the routes nor the ``--error-log`` file, so it may run while libsumo runs the same
    command (the testbed starts it in a thread beside ``libsumo.start``)."""
    save = [
        *cmd,
        "--end",
        f"{scenario.duration_s:g}",
        "--save-configuration",
        str(path),
        "--save-configuration.relative",
        "true",
    ]
    r = subprocess.run(save, capture_output=True, text=True, check=False)
    if r.returncode != 0 or not path.is_file():
        raise RuntimeError(f"sumo --save-configuration failed: {r.stderr.strip()[-500:]}")
    text = path.read_text()
    note = (
        f"<!-- hqm-twin: scenario {scenario.name}, seed {scenario.seed}, "
        f"{scenario.duration_s:g} s. Open with: sumo-gui -c {path.name}. This file holds the road "
        f"and the demand of the run; the platoon headway controller (headway "
        f"{scenario.headway_s:g} s at the start) and the free-flow speed profile act through "
        f"libsumo during the run and are not in it"
        + (
            ", nor is the laneChangeMode 0 the run sets on every CAV (hard platoons)"
            if scenario.platoons.hard
            else ""
        )
        + ". -->\n"
    )
    head, sep, rest = text.partition("?>\n")
    path.write_text(head + sep + note + rest if sep else note + text)
