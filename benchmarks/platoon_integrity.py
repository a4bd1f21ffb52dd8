"""Hard-platoon integrity and lane discipline over one testbed run.

    nice python benchmarks/platoon_integrity.py --scenario stationary --seed 1 [--headway 8]

Integrity: the share of (step, platoon) pairs with >= 2 members on ``sec`` (before the lane
drop) in which they are in one lane, consecutive (nobody between them), in order and at the
gap (|gap - (minGap + tau v)| <= max(1 m, 0.3 s v)) - :meth:`Testbed.platoon_check`. Lane
discipline: CAV lane changes in SUMO's lanechange output. Plus SUMO's collisions and
teleports.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import Testbed


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="stationary")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--headway", type=float, default=None)
    ap.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m [m] (default: the scenario's)",
    )
    a = ap.parse_args()
    sc = load_scenario(a.scenario).with_overrides(
        seed=a.seed, duration_s=a.duration, headway_s=a.headway, upstream_m=a.upstream
    )
    fail: Counter[str] = Counter()
    n = ok = 0
    with tempfile.TemporaryDirectory() as d:
        lc = Path(d) / "lc.xml"
        with Testbed(sc, sumo_args=["--lanechange-output", str(lc)]) as tb:
            for _ in tb:
                for f in tb.platoon_check():
                    n += 1
                    ok += f.ok
                    if not f.one_lane:
                        fail["lanes"] += 1
                    elif not f.consecutive:
                        fail["not_consecutive"] += 1
                    elif not f.at_gap:
                        fail["gap"] += 1
            s = tb.summary()
        ch = Counter()
        for _e, el in ET.iterparse(lc):
            if el.tag == "change":
                ch["cav" if el.get("id", "").startswith("p") else "human"] += 1
            el.clear()
    print(
        json.dumps(
            {
                "scenario": sc.section,
                "upstream_m": sc.road.upstream_m,
                "seed": sc.seed,
                "headway_s": sc.headway_s,
                "eligible_steps": n,
                "integrity": ok / n if n else None,
                "failures": dict(fail),
                "lane_changes": dict(ch),
                "collisions": s["collisions"],
                "teleports": s["teleports"],
                "platoons_passed": len(tb.platoon_passing_times()),
            }
        )
    )


if __name__ == "__main__":
    main()
