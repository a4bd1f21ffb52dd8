"""The road network: plain node/edge/connection XML, turned into a SUMO net by netconvert.

Generated at run time into a cache directory (``$HQM_CACHE_DIR`` or ``~/.cache/hqm-twin``),
keyed by a hash of the plain XML, so equal roads share one net. The edges, upstream to
downstream, along the x axis::

    cav_src ─ hum_src ─ approach ─┃ sec ══ lane drop ══ bn ┃─ down
    (CAVs     (humans   (free      ┃ lanes_up        lanes_down┃ (lanes_down,
     depart)   depart)   road)     ┃◀──────── section L ──────▶┃  exit)

- ``cav_src`` and ``hum_src``: the departure edges, CAV platoons on the first, humans on the
  second (separate departure edges, or SUMO's insertion queue holds platoon members behind
  a human it failed to insert, and splits the platoon). Both ``lanes_up`` lanes, 200 m each.
- ``approach``: ``upstream_m - 400`` m of free road, where platoons get their guideline speed.
- **The section** = edge ``sec`` (``lanes_up`` lanes) + the internal lanes of the lane-drop
  junction ``drop`` + edge ``bn`` (``lanes_down`` lanes, ``bottleneck_m`` long). Its entrance
  is the start of ``sec``; its end, the end of ``bn`` ("the end of the bottleneck"). The
  ``lanes_up - lanes_down`` rightmost lanes of ``sec`` end at the lane drop (no connection):
  their vehicles must merge left before it. The bottleneck point (where platoon headways are
  regulated and measured) is the lane drop, i.e. the end of ``sec``.
- ``down``: ``downstream_m`` m of ``lanes_down`` lanes, vehicles leave at its end.

Regenerate by hand (what :func:`build_network` runs)::

    netconvert --node-files road.nod.xml --edge-files road.edg.xml \\
        --connection-files road.con.xml --output-file road.net.xml \\
        --no-turnarounds true --offset.disable-normalization true
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from hqm_twin.publishers.scenario import CAV_SRC_M, Road

SRC_M = CAV_SRC_M  # length of each departure edge (a hard platoon must fit on cav_src)
SECTION_EDGES = ("sec", "bn")  # plus the internal edges of junction "drop"
DROP_NODE = "drop"
ROUTE_HUMAN = ("hum_src", "approach", "sec", "bn", "down")
ROUTE_CAV = ("cav_src", *ROUTE_HUMAN)


@dataclass(frozen=True)
class NetFiles:
    directory: Path
    net: Path
    nod: Path
    edg: Path
    con: Path


def plain_xml(road: Road, speed_ms: float) -> dict[str, str]:
    """The plain node/edge/connection XML of a road (deterministic text)."""
    approach = road.upstream_m - 2 * SRC_M
    x_sec = road.upstream_m
    x_drop = x_sec + road.length_m - road.bottleneck_m
    x_end = x_sec + road.length_m
    xs = {
        "n0": 0.0,
        "n1": SRC_M,
        "n2": 2 * SRC_M,
        "n3": 2 * SRC_M + approach,
        DROP_NODE: x_drop,
        "n5": x_end,
        "n6": x_end + road.downstream_m,
    }
    nod = ['<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">']
    for nid, x in xs.items():
        kind = "dead_end" if nid in ("n0", "n6") else "priority"
        nod.append(f'    <node id="{nid}" x="{x:.2f}" y="0.00" type="{kind}"/>')
    nod.append("</nodes>")
    up, dn = road.lanes_up, road.lanes_down
    edges = [
        ("cav_src", "n0", "n1", up),
        ("hum_src", "n1", "n2", up),
        ("approach", "n2", "n3", up),
        ("sec", "n3", DROP_NODE, up),
        ("bn", DROP_NODE, "n5", dn),
        ("down", "n5", "n6", dn),
    ]
    edg = ['<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">']
    for eid, a, b, lanes in edges:
        edg.append(
            f'    <edge id="{eid}" from="{a}" to="{b}" numLanes="{lanes}" '
            f'speed="{speed_ms:.4f}" priority="10" spreadType="center"/>'
        )
    edg.append("</edges>")
    con = ['<connections xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">']
    for i in range(dn):  # the rightmost up-dn lanes of sec end at the lane drop
        con.append(f'    <connection from="sec" to="bn" fromLane="{i + up - dn}" toLane="{i}"/>')
    con.append("</connections>")
    return {
        "road.nod.xml": "\n".join(nod) + "\n",
        "road.edg.xml": "\n".join(edg) + "\n",
        "road.con.xml": "\n".join(con) + "\n",
    }


def netconvert_binary() -> str:
    import sumo

    exe = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    if exe.is_file():
        return str(exe)
    found = shutil.which("netconvert")
    if not found:
        raise RuntimeError("netconvert not found (install the eclipse-sumo package)")
    return found


def cache_dir() -> Path:
    base = os.environ.get("HQM_CACHE_DIR")
    d = Path(base) if base else Path.home() / ".cache" / "hqm-twin"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:  # read-only home: fall back to the temp dir
        d = Path(tempfile.gettempdir()) / "hqm-twin-cache"
    return d


def build_network(road: Road, speed_ms: float, directory: Path | None = None) -> NetFiles:
    """Write the plain XML and run netconvert (once per distinct road; cached)."""
    files = plain_xml(road, speed_ms)
    h = hashlib.sha256("".join(files[k] for k in sorted(files)).encode()).hexdigest()[:16]
    out = (directory or cache_dir() / "nets") / h
    net = out / "road.net.xml"
    paths = NetFiles(out, net, out / "road.nod.xml", out / "road.edg.xml", out / "road.con.xml")
    if net.is_file():
        return paths
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{h}-", dir=out.parent))
    try:
        for name, text in files.items():
            (tmp / name).write_text(text)
        cmd = [
            netconvert_binary(),
            "--node-files", "road.nod.xml",
            "--edge-files", "road.edg.xml",
            "--connection-files", "road.con.xml",
            "--output-file", "road.net.xml",
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--no-warnings", "true",
        ]  # fmt: skip
        r = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, check=False)
        if r.returncode != 0 or not (tmp / "road.net.xml").is_file():
            raise RuntimeError(f"netconvert failed ({r.returncode}): {r.stderr.strip()}")
        try:
            os.replace(tmp, out)  # atomic: parallel builders of the same net are fine
        except OSError:
            if not net.is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return paths
