"""Scenario files that ``hqm report`` writes into ``DIR/scenarios/`` beside the shipped two.

- ``moderate``: the paper's road at PAPER.md's "moderate" 3700 + 1400 veh/h (on this testbed
  it queues about as often as the shipped stationary case: a second demand near saturation).
- ``low``: 3240 + 1260 veh/h, clearly below saturation (no standing queue).
- ``long``: a case the paper does not have (longer section, lower speed, smaller platoons,
  more CAVs), run with the same trainer defaults to show that nothing is tuned per scenario.
"""

from __future__ import annotations

from pathlib import Path

MODERATE = """\
# PAPER.md's "moderate" demand: the paper's road with about 3700 veh/h of non-CAVs and
# 1400 veh/h of CAVs in platoons of 10 (5100 veh/h in all, CAV share 0.2745). On this testbed
# a queue forms at the lane drop in 6-42 % of the steps (the shipped stationary case: 5-20 %),
# so it is a second demand near saturation, not below it. Written by `hqm report` for the
# headway sweep. Keys and defaults: publishers/scenario.py.
section = "moderate"
duration_s = 7200
seed = 1
headway_s = 0.0

[road]
lanes_up = 3
lanes_down = 2
length_m = 1028.0
bottleneck_m = 100.0
upstream_m = 1500.0
downstream_m = 500.0

[demand]
total_veh_per_h = 5100.0
cav_share = 0.2745      # 1400 veh/h of CAVs, 3700 veh/h of non-CAVs
platoon_size = 10

[cav]
tau_s = 0.5

[speed]
profile_kmh = [[0, 100.0]]

[sim]
step_s = 0.5
dt_s = 1.0
"""

LONG = """\
# Not one of the paper's cases, to show the defaults need no per-scenario tuning: a longer
# section (1600 m), a lower speed limit (90 km/h: nominal traverse 64 s), smaller platoons
# (5 CAVs) and a larger CAV share (30 % of 5400 veh/h). Written by `hqm report`.
section = "long"
duration_s = 7200
seed = 1
headway_s = 0.0

[road]
lanes_up = 3
lanes_down = 2
length_m = 1600.0
bottleneck_m = 100.0
upstream_m = 1500.0
downstream_m = 500.0

[demand]
total_veh_per_h = 5400.0
cav_share = 0.3         # 1620 veh/h of CAVs, 3780 veh/h of non-CAVs
platoon_size = 5

[cav]
tau_s = 0.5

[speed]
profile_kmh = [[0, 90.0]]

[sim]
step_s = 0.5
dt_s = 1.0
"""

LOW = """\
# Low demand, below saturation: the paper's road with 3240 veh/h of non-CAVs and 1260 veh/h
# of CAVs in platoons of 10 (4500 veh/h in all, CAV share 0.28). No standing queue at the lane
# drop: the third demand of the headway sweep. Written by `hqm report`.
section = "low"
duration_s = 7200
seed = 1
headway_s = 0.0

[road]
lanes_up = 3
lanes_down = 2
length_m = 1028.0
bottleneck_m = 100.0
upstream_m = 1500.0
downstream_m = 500.0

[demand]
total_veh_per_h = 4500.0
cav_share = 0.28        # 1260 veh/h of CAVs, 3240 veh/h of non-CAVs
platoon_size = 10

[cav]
tau_s = 0.5

[speed]
profile_kmh = [[0, 100.0]]

[sim]
step_s = 0.5
dt_s = 1.0
"""

EXTRA = {"moderate": MODERATE, "low": LOW, "long": LONG}


def write_scenarios(directory: Path) -> dict[str, Path]:
    """Write the extra scenario files; returns name -> path."""
    directory.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, text in EXTRA.items():
        p = directory / f"{name}.toml"
        if not p.is_file() or p.read_text(encoding="utf-8") != text:
            p.write_text(text, encoding="utf-8")
        out[name] = p
    return out
