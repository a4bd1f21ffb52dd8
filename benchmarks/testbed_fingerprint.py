"""Fingerprints of the SUMO testbed's output, to compare two commits byte for byte.

    .venv/bin/python benchmarks/testbed_fingerprint.py > after.txt   # on each commit, then diff
    .venv/bin/python benchmarks/testbed_fingerprint.py --upstream 1500   # the 1.5-km road

For each case (stationary and nonstationary at 900 s, with and without a binding headway,
the low-demand scenario, a 2-s publish step on a 4-lane road, a headway switched on live) it
runs the testbed and prints the sha256 of the concatenated encoded obs (plus, every 100
steps, the vehicles on the section and the platoon formation), of the outcomes, and of the
platoons and the summary. A change to the per-step collection must leave every line (but
the CPU seconds) unchanged. ``--upstream M`` sets road.upstream_m in every case (default:
each file's; the fingerprints of commits before the 9.5-km default are ``--upstream 1500``'s).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hqm_twin.publishers.scenario import SCENARIO_DIR, load_scenario
from hqm_twin.publishers.testbed import Testbed, outcomes_as_dicts

WIDE = """section = "wide"
duration_s = 600
seed = 3
headway_s = 6.0
[road]
lanes_up = 4
lanes_down = 2
length_m = 700
bottleneck_m = 80
[demand]
total_veh_per_h = 4000
cav_share = 0.3
platoon_size = 4
[sim]
dt_s = 2.0
"""


def cases(tmp: Path) -> list[tuple[str, dict[str, Any], int | None]]:
    wide = tmp / "wide.toml"
    wide.write_text(WIDE)
    return [
        ("stationary", {"duration_s": 900}, None),
        ("stationary", {"duration_s": 900, "headway_s": 12.0}, None),
        ("nonstationary", {"duration_s": 900}, None),
        (str(SCENARIO_DIR / "more" / "low.toml"), {"duration_s": 900, "headway_s": 8.0}, None),
        (str(wide), {}, None),
        ("stationary", {"duration_s": 400}, 150),  # headway 10 s switched on at step 150
    ]


def fingerprint(
    name: str, overrides: dict[str, Any], switch_at: int | None, upstream_m: float | None = None
) -> str:
    sc = load_scenario(name).with_overrides(**overrides, upstream_m=upstream_m)
    h = hashlib.sha256()
    n = 0
    c0 = time.process_time()
    with Testbed(sc) as tb:
        while not tb.done:
            if switch_at is not None and tb.t == switch_at:
                tb.set_headway(10.0)
            h.update(tb.step().encode())
            n += 1
            if tb.t % 100 == 0:
                h.update(repr(sorted(tb.on_section().items())).encode())
                h.update(repr(tb.platoon_check()).encode())
        out = json.dumps(outcomes_as_dicts(tb.outcomes()), default=str).encode()
        rest = json.dumps([tb.platoons(), tb.platoon_passing_times(), tb.summary()], default=str)
    return (
        f"{sc.section} {overrides} switch={switch_at} steps={n} "
        f"obs={h.hexdigest()[:16]} outcomes={hashlib.sha256(out).hexdigest()[:16]} "
        f"rest={hashlib.sha256(rest.encode()).hexdigest()[:16]}  "
        f"(cpu {time.process_time() - c0:.2f} s)"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m [m] (default: the scenario's)",
    )
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for case in cases(Path(d)):
            print(fingerprint(*case, upstream_m=a.upstream), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
