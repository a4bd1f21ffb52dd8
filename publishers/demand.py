"""Seeded random demand: a route file of humans and CAV platoons.

Humans (non-CAVs) depart as a Poisson process at ``human_veh_per_h`` on ``hum_src``; CAV
platoons depart as a Poisson process at ``cav_veh_per_h / l`` platoons per hour on
``cav_src``, all ``l`` members of a platoon with the same departure time (SUMO inserts them
one after another as room allows, spread over the lanes: a soft platoon). Randomness comes
only from ``numpy.random.SeedSequence(seed)`` (one stream per class), so a seed fixes the
file byte for byte, and the demand of a shorter run is the beginning of a longer one's.

Vehicle ids carry the class: humans ``h<i>``, CAVs ``p<k>.<j>`` (member j of platoon k).
Humans use Krauss car following and LC2013 with SUMO's defaults.

CAVs depend on the scenario's ``[cav] platoons``:

- ``"soft"`` (the first build's): Krauss with the CAV headway ``tau`` and desired-speed
  spread, LC2013 defaults, members inserted one after another on any free lane.
- ``"hard"``: SUMO's ``CACC`` car-following model (time gap ``tau``, minGap 2 m, gap-closing
  gains 0.2/0.2) with its lane-change wishes off (lcStrategic -1, cooperative, speed-gain
  and keep-right 0, lcOvertakeRight 1 so the string does not brake for a slower lane on its
  right, lcCooperativeSpeed 0 so it does not slow down to let mergers in). The whole
  platoon is inserted in one step as a string in ``lane`` (at the fastest safe speed: the
  free-flow speed unless a queue reaches the departure edge), member j
  ``j * (length + minGap + tau*v + 0.5 m)`` behind the front one, which starts 1 m before
  the end of ``cav_src``. The testbed also sets laneChangeMode 0 on every CAV at departure.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hqm_twin.publishers.network import ROUTE_CAV, ROUTE_HUMAN
from hqm_twin.publishers.scenario import (
    CACC_MIN_GAP_M,
    CAV_SRC_M,
    VEH_LENGTH_M,
    Scenario,
    platoon_spacing_m,
)

HUMAN_TYPE = "human"
CAV_TYPE = "cav"
# the CACC vType's attributes beyond the common ones (see the module docstring)
CACC_ATTRS = (
    f'minGap="{CACC_MIN_GAP_M}" gapClosingControlGainGap="0.2" '
    'gapClosingControlGainGapDot="0.2" lcStrategic="-1" lcCooperative="0" lcSpeedGain="0" '
    'lcKeepRight="0" lcOvertakeRight="1" lcCooperativeSpeed="0"'
)
MAX_SPEED_MS = 55.55


@dataclass(frozen=True)
class Demand:
    human_departs: tuple[float, ...]  # departure times [s]
    platoon_departs: tuple[float, ...]
    platoon_size: int

    @property
    def vehicles(self) -> int:
        return len(self.human_departs) + len(self.platoon_departs) * self.platoon_size


def _poisson_times(rng: np.random.Generator, rate_per_s: float, horizon_s: float) -> list[float]:
    out: list[float] = []
    if rate_per_s <= 0:
        return out
    t = 0.0
    while True:
        t += float(rng.exponential(1.0 / rate_per_s))
        if t >= horizon_s:
            return out
        out.append(round(t, 2))


def draw(scenario: Scenario) -> Demand:
    """The departure times of one run (pure function of the scenario and its seed)."""
    # one independent stream per class, so a shorter run's demand is a prefix of a longer one
    rng_h, rng_p = (
        np.random.default_rng(s) for s in np.random.SeedSequence(scenario.seed).spawn(2)
    )
    d = scenario.demand
    humans = _poisson_times(rng_h, d.human_veh_per_h / 3600.0, scenario.duration_s)
    platoons = _poisson_times(rng_p, d.cav_veh_per_h / d.platoon_size / 3600.0, scenario.duration_s)
    return Demand(tuple(humans), tuple(platoons), d.platoon_size)


def _cav_depart(scenario: Scenario, t: float, j: int) -> str:
    """departLane/Speed/Pos of platoon member j departing at t."""
    if not scenario.platoons.hard:
        return 'departLane="free" departSpeed="max" departPos="base"'
    v = scenario.speed_kmh(t) / 3.6
    pos = CAV_SRC_M - 1.0 - j * platoon_spacing_m(scenario.cav.tau_s, v)
    if pos < VEH_LENGTH_M:  # the scenario's check makes this unreachable
        raise ValueError(f"platoon member {j} does not fit on cav_src ({pos:.1f} m)")
    return f'departLane="{scenario.platoons.lane}" departSpeed="max" departPos="{pos:.2f}"'


def route_xml(scenario: Scenario, demand: Demand) -> str:
    h, c = scenario.human, scenario.cav
    hard = scenario.platoons.hard
    lines = [
        "<routes>",
        f'    <vType id="{HUMAN_TYPE}" vClass="passenger" carFollowModel="Krauss" '
        f'laneChangeModel="LC2013" length="{VEH_LENGTH_M}" maxSpeed="{MAX_SPEED_MS}" '
        f'tau="{h.tau_s}" speedDev="{h.speed_dev}" color="1,0,0"/>',
        f'    <vType id="{CAV_TYPE}" vClass="passenger" '
        f'carFollowModel="{"CACC" if hard else "Krauss"}" '
        f'laneChangeModel="LC2013" length="{VEH_LENGTH_M}" maxSpeed="{MAX_SPEED_MS}" '
        f'tau="{c.tau_s}" speedDev="{c.speed_dev}" color="1,1,0"'
        + (f" {CACC_ATTRS}/>" if hard else "/>"),
        f'    <route id="r_h" edges="{" ".join(ROUTE_HUMAN)}"/>',
        f'    <route id="r_c" edges="{" ".join(ROUTE_CAV)}"/>',
    ]
    events: list[tuple[float, int, str]] = []
    for i, t in enumerate(demand.human_departs):
        events.append(
            (
                t,
                0,
                f'    <vehicle id="h{i}" type="{HUMAN_TYPE}" route="r_h" depart="{t:.2f}" '
                'departLane="free" departSpeed="max" departPos="base"/>',
            )
        )
    for k, t in enumerate(demand.platoon_departs):
        for j in range(demand.platoon_size):
            events.append(
                (
                    t,
                    1,
                    f'    <vehicle id="p{k}.{j}" type="{CAV_TYPE}" route="r_c" depart="{t:.2f}" '
                    f"{_cav_depart(scenario, t, j)}/>",
                )
            )
    events.sort(key=lambda e: (e[0], e[1]))  # stable: platoon members stay in order
    lines += [e[2] for e in events]
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def write_routes(scenario: Scenario, path: Path) -> Demand:
    demand = draw(scenario)
    path.write_text(route_xml(scenario, demand))
    return demand
