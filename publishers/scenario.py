"""Scenario files: TOML in, a frozen, validated :class:`Scenario` out.

A scenario fixes everything the SUMO testbed needs: the road (lanes up/down, section
length, bottleneck length, road before and after the section), the demand (total flow,
CAV share, platoon size), the vehicle classes (CAV in-platoon headway), the free-flow speed
profile, duration, seed and the platoon headway Delta. The shipped files live in
``publishers/scenarios/`` and are loaded by name (``stationary``, ``nonstationary``); any
other argument is read as a path.

Every problem raises :class:`ScenarioError` naming the field (dotted, e.g. ``road.lanes_down``)
and the reason: malformed TOML, unknown key, wrong type, out of range, impossible
combinations (``lanes_down > lanes_up``, ``bottleneck_m >= length_m`` ...).

Example (all keys; every key but ``section`` has the default shown)::

    section = "mine"              # the <section> of hqm/<section>/<kind>
    duration_s = 7200             # simulated time [s]
    seed = 1                      # demand and SUMO seed
    headway_s = 0.0               # platoon headway Delta at the bottleneck [s]; 0 = off

    [road]
    lanes_up = 3                  # lanes upstream of the bottleneck
    lanes_down = 2                # lanes at and after the bottleneck
    length_m = 1028.0             # section length L: entrance to end of the bottleneck
    bottleneck_m = 100.0          # the lanes_down stretch at the end of the section
    upstream_m = 9500.0           # road before the section (incl. the departure edges);
                                  # 600..50000, or --upstream M. The roadside unit
                                  # (obs.up_eta_*) reaches upstream_m - 200 m (all but
                                  # the CAV departure edge), at most 64 bins of 5 s:
                                  # 9500 sees the full 320 s at 100 km/h, 1500 (the
                                  # first builds' road) 9 bins, 45 s
    downstream_m = 500.0          # road after the section

    [demand]
    total_veh_per_h = 5000.0      # all vehicles
    cav_share = 0.254             # fraction of CAVs (in vehicles)
    platoon_size = 10             # l, CAVs per platoon

    [cav]
    tau_s = 0.5                   # in-platoon headway of the CAV car-following model [s]
    speed_dev = 0.0               # CAV desired-speed spread (0 keeps platoons together)
    platoons = "soft"             # "hard": SUMO's CACC, one lane, no lane changes, inserted
                                  # as one string; needs step_s <= 0.1 (CACC's gains are per
                                  # 0.1-s step). "soft": Krauss, any free lane (the first
                                  # build's platoons). The shipped scenarios say "hard".
    lane = 1                      # hard only: the platoons' lane, 0 = the ending (rightmost)
                                  # lane; must continue through the drop:
                                  # lanes_up - lanes_down <= lane <= lanes_up - 1
                                  # (default: lanes_up - lanes_down, next to the ending lane)

    [human]
    tau_s = 1.0                   # SUMO defaults for passenger cars
    speed_dev = 0.1

    [speed]
    profile_kmh = [[0, 100.0]]    # piecewise-linear (t_s, km/h) points, held beyond the ends

    [sim]
    step_s = 0.5                  # SUMO sub-step [s]
    dt_s = 1.0                    # publish step [s]; a multiple of step_s
"""

from __future__ import annotations

import argparse
import itertools
import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.messages import DT_MAX_S, DT_MIN_S, MAX_HEADWAY_S, SECTION_RE

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(UsageError, ValueError):
    """A scenario that cannot be run. ``field`` names the culprit, ``reason`` says why."""

    def __init__(self, field: str, reason: str, source: str | None = None) -> None:
        self.field = field
        self.reason = reason
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field}: {reason}")


@dataclass(frozen=True)
class Road:
    lanes_up: int = 3
    lanes_down: int = 2
    length_m: float = 1028.0
    bottleneck_m: float = 100.0
    upstream_m: float = 9500.0
    downstream_m: float = 500.0


@dataclass(frozen=True)
class Demand:
    total_veh_per_h: float = 5000.0
    cav_share: float = 0.254
    platoon_size: int = 10

    @property
    def cav_veh_per_h(self) -> float:
        return self.total_veh_per_h * self.cav_share

    @property
    def human_veh_per_h(self) -> float:
        return self.total_veh_per_h - self.cav_veh_per_h


@dataclass(frozen=True)
class VClass:
    tau_s: float = 1.0
    speed_dev: float = 0.1


PLATOON_KINDS = ("hard", "soft")
HARD_STEP_MAX_S = 0.1  # SUMO's CACC law is tuned per 0.1-s step (0.5 s: hundreds of collisions)
# hard platoons: CACC minGap and the slack added to each member's insertion gap [m]
CACC_MIN_GAP_M = 2.0
INSERT_SLACK_M = 0.5
CAV_SRC_M = 200.0  # the CAV departure edge (publishers/network.SRC_M; the string must fit)
VEH_LENGTH_M = 5.0


@dataclass(frozen=True)
class Platoons:
    """How CAV platoons travel: ``kind`` "hard" (CACC string in ``lane``) or "soft"."""

    kind: str = "soft"
    lane: int = 1

    @property
    def hard(self) -> bool:
        return self.kind == "hard"


def platoon_spacing_m(tau_s: float, v_ms: float) -> float:
    """Front-to-front spacing of a hard platoon's members at speed ``v_ms``."""
    return VEH_LENGTH_M + CACC_MIN_GAP_M + tau_s * v_ms + INSERT_SLACK_M


@dataclass(frozen=True)
class Scenario:
    section: str
    duration_s: float = 7200.0
    seed: int = 1
    headway_s: float = 0.0
    road: Road = field(default_factory=Road)
    demand: Demand = field(default_factory=Demand)
    cav: VClass = field(default_factory=lambda: VClass(tau_s=0.5, speed_dev=0.0))
    human: VClass = field(default_factory=VClass)
    platoons: Platoons = field(default_factory=Platoons)
    profile_kmh: tuple[tuple[float, float], ...] = ((0.0, 100.0),)
    step_s: float = 0.5
    dt_s: float = 1.0
    source_text: str = field(default="", compare=False, repr=False)
    source: str = field(default="", compare=False)
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def name(self) -> str:
        return self.section

    @property
    def steps(self) -> int:
        """Publish steps in the run."""
        return math.floor(self.duration_s / self.dt_s + 1e-9)

    @property
    def substeps(self) -> int:
        """SUMO steps per publish step."""
        return round(self.dt_s / self.step_s)

    def speed_kmh(self, t_s: float) -> float:
        """Free-flow speed at simulated time ``t_s`` (piecewise linear, held at the ends)."""
        pts = self.profile_kmh
        if t_s <= pts[0][0]:
            return pts[0][1]
        for (t0, v0), (t1, v1) in itertools.pairwise(pts):
            if t_s <= t1:
                return v0 + (v1 - v0) * (t_s - t0) / (t1 - t0)
        return pts[-1][1]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source_text")
        d["profile_kmh"] = [list(p) for p in self.profile_kmh]
        d["overrides"] = dict(self.overrides)
        return d

    def with_args(self, args: argparse.Namespace) -> Scenario:
        """A copy with the flags of :func:`add_scenario_args` applied (those given)."""
        return self.with_overrides(
            duration_s=getattr(args, "duration", None),
            seed=getattr(args, "seed", None),
            headway_s=getattr(args, "headway", None),
            upstream_m=getattr(args, "upstream", None),
        )

    def with_overrides(
        self,
        *,
        duration_s: float | None = None,
        seed: int | None = None,
        headway_s: float | None = None,
        upstream_m: float | None = None,
    ) -> Scenario:
        """A copy with some top-level values (and ``road.upstream_m``) replaced, validated
        like the file's. The overrides are recorded by name (``road.upstream_m`` dotted)."""
        changes: dict[str, Any] = {}
        if duration_s is not None:
            changes["duration_s"] = _top("duration_s", duration_s, self.dt_s)
        if seed is not None:
            changes["seed"] = _top("seed", seed, self.dt_s)
        if headway_s is not None:
            changes["headway_s"] = _top("headway_s", headway_s, self.dt_s)
        ov = dict(self.overrides)
        ov.update(changes)
        if upstream_m is not None:
            up = _upstream(upstream_m)
            ov["road.upstream_m"] = up
            changes["road"] = replace(self.road, upstream_m=up)
        if not changes:
            return self
        return replace(self, overrides=tuple(sorted(ov.items())), **changes)


def add_scenario_args(
    parser: argparse.ArgumentParser,
    *,
    seed_default: int | None = None,
    seed_help: str = "demand and SUMO seed (default: the scenario's)",
    headway: bool = True,
    upstream: bool = True,
) -> None:
    """The scenario flags, declared once for every verb that runs the testbed:
    ``--scenario NAME|FILE``, ``--duration S`` (simulated seconds), ``--seed N``, (with
    ``headway``) ``--headway S`` and (with ``upstream``) ``--upstream M``. They override the
    file's values, with its limits."""
    parser.add_argument(
        "--scenario",
        default="stationary",
        metavar="NAME|FILE",
        help=f"a shipped scenario ({', '.join(shipped())}) or a TOML file",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's)",
    )
    parser.add_argument("--seed", type=int, default=seed_default, help=seed_help)
    if headway:
        parser.add_argument(
            "--headway",
            type=float,
            default=None,
            metavar="S",
            help="platoon headway Δ [s], 0 = off (default: the scenario's)",
        )
    if upstream:
        parser.add_argument(
            "--upstream",
            type=float,
            default=None,
            metavar="M",
            help=f"road.upstream_m: the road before the section, departure edges included "
            f"[m] ({UPSTREAM_MIN_M:g}..{UPSTREAM_MAX_M:g}); the roadside unit (obs.up_eta_*) "
            f"sees all of it but the CAV departure edge (default: the scenario's)",
        )


# --------------------------------------------------------------------------- validation


# The top-level limits, one place for the file and the flags that override it.
DURATION_MAX_S = 7 * 86400
SEED_MAX = 2**31 - 1
HEADWAY_MAX_S = MAX_HEADWAY_S


def _top(name: str, x: Any, dt_s: float) -> Any:
    """One top-level value (``duration_s``, ``seed``, ``headway_s``), from the file or a flag,
    checked against the same limits. A duration must make at least one publish step."""
    if name == "seed":
        return _int("seed", x, ge=0, le=SEED_MAX)
    if name == "headway_s":
        return _num("headway_s", x, ge=0, le=HEADWAY_MAX_S)
    d = _num("duration_s", x, gt=0, le=DURATION_MAX_S)
    if math.floor(d / dt_s + 1e-9) < 1:
        raise ScenarioError("duration_s", f"out of range: {d} s is less than one step ({dt_s} s)")
    return d


check_top = _top  # the flags of the synthetic corridor share these limits

# road.upstream_m: two departure edges and at least 200 m of approach; at most 50 km
UPSTREAM_MIN_M = 3 * CAV_SRC_M
UPSTREAM_MAX_M = 50_000.0


def _upstream(x: Any) -> float:
    """road.upstream_m, from the file or ``--upstream``, with the same limits."""
    return _num("road.upstream_m", x, ge=UPSTREAM_MIN_M, le=UPSTREAM_MAX_M)


def check_realtime(x: float | None, flag: str = "--realtime") -> float | None:
    """A pacing factor: None (as fast as possible) or a finite factor in (0, 1e6]."""
    if x is None:
        return None
    if not (math.isfinite(x) and 0 < x <= 1e6):
        raise ScenarioError(flag, f"expected a factor in (0, 1e6], got {x!r}")
    return x


def _int(name: str, x: Any, *, ge: int | None = None, le: int | None = None) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise ScenarioError(name, f"expected an integer, got {type(x).__name__} {x!r}")
    if ge is not None and x < ge:
        raise ScenarioError(name, f"out of range: {x} (must be >= {ge})")
    if le is not None and x > le:
        raise ScenarioError(name, f"out of range: {x} (must be <= {le})")
    return x


def _num(
    name: str,
    x: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ScenarioError(name, f"expected a number, got {type(x).__name__} {x!r}")
    x = float(x)
    if not math.isfinite(x):
        raise ScenarioError(name, f"not a finite number: {x!r}")
    if ge is not None and x < ge:
        raise ScenarioError(name, f"out of range: {x} (must be >= {ge})")
    if gt is not None and x <= gt:
        raise ScenarioError(name, f"out of range: {x} (must be > {gt})")
    if le is not None and x > le:
        raise ScenarioError(name, f"out of range: {x} (must be <= {le})")
    return x


_TOP = {"section", "duration_s", "seed", "headway_s"}
_TABLES: dict[str, set[str]] = {
    "road": {f for f in Road.__dataclass_fields__},
    "demand": {f for f in Demand.__dataclass_fields__},
    "cav": {"tau_s", "speed_dev", "platoons", "lane"},
    "human": {"tau_s", "speed_dev"},
    "speed": {"profile_kmh"},
    "sim": {"step_s", "dt_s"},
}


def _table(d: dict[str, Any], name: str) -> dict[str, Any]:
    t = d.get(name, {})
    if not isinstance(t, dict):
        raise ScenarioError(name, f"expected a table [{name}], got {type(t).__name__}")
    for k in t:
        if k not in _TABLES[name]:
            known = ", ".join(sorted(_TABLES[name]))
            raise ScenarioError(f"{name}.{k}", f"unknown key (known: {known})")
    return t


def _profile(x: Any) -> tuple[tuple[float, float], ...]:
    name = "speed.profile_kmh"
    if not isinstance(x, list) or not x:
        raise ScenarioError(name, "expected a non-empty list of [t_s, km/h] pairs")
    pts: list[tuple[float, float]] = []
    for i, p in enumerate(x):
        if not isinstance(p, list) or len(p) != 2:
            raise ScenarioError(f"{name}[{i}]", f"expected a [t_s, km/h] pair, got {p!r}")
        t = _num(f"{name}[{i}][0]", p[0], ge=0)
        v = _num(f"{name}[{i}][1]", p[1], gt=0, le=250)
        if pts and t <= pts[-1][0]:
            raise ScenarioError(f"{name}[{i}][0]", f"times must increase ({t} after {pts[-1][0]})")
        pts.append((t, v))
    return tuple(pts)


def from_dict(d: dict[str, Any], *, source_text: str = "", source: str = "") -> Scenario:
    """Validate a parsed TOML document and build its :class:`Scenario`."""
    for k in d:
        if k not in _TOP and k not in _TABLES:
            known = ", ".join(sorted(_TOP | set(_TABLES)))
            raise ScenarioError(k, f"unknown key (known: {known})")
    if "section" not in d:
        raise ScenarioError("section", "missing (the section name is required)")
    section = d["section"]
    if not isinstance(section, str):
        raise ScenarioError("section", f"expected a string, got {type(section).__name__}")

    if not SECTION_RE.match(section):
        raise ScenarioError("section", f"{section!r}: expected 1-64 characters of [A-Za-z0-9_-]")
    dflt = Scenario(section=section)

    r, r0 = _table(d, "road"), Road()
    road = Road(
        lanes_up=_int("road.lanes_up", r.get("lanes_up", r0.lanes_up), ge=1, le=8),
        lanes_down=_int("road.lanes_down", r.get("lanes_down", r0.lanes_down), ge=1, le=8),
        length_m=_num("road.length_m", r.get("length_m", r0.length_m), gt=0, le=50_000),
        bottleneck_m=_num(
            "road.bottleneck_m", r.get("bottleneck_m", r0.bottleneck_m), ge=40, le=50_000
        ),
        upstream_m=_upstream(r.get("upstream_m", r0.upstream_m)),
        downstream_m=_num("road.downstream_m", r.get("downstream_m", r0.downstream_m), ge=100),
    )
    if road.lanes_down > road.lanes_up:
        raise ScenarioError(
            "road.lanes_down",
            f"impossible: {road.lanes_down} lanes at the bottleneck but only "
            f"{road.lanes_up} upstream (lanes_down must be <= lanes_up)",
        )
    if road.bottleneck_m > road.length_m - 50:
        raise ScenarioError(
            "road.bottleneck_m",
            f"impossible: {road.bottleneck_m} m bottleneck in a {road.length_m} m section "
            "(the section needs at least 50 m before the lane drop)",
        )

    dm, d0 = _table(d, "demand"), Demand()
    demand = Demand(
        total_veh_per_h=_num(
            "demand.total_veh_per_h",
            dm.get("total_veh_per_h", d0.total_veh_per_h),
            ge=0,
            le=30_000,
        ),
        cav_share=_num("demand.cav_share", dm.get("cav_share", d0.cav_share), ge=0, le=1),
        platoon_size=_int(
            "demand.platoon_size", dm.get("platoon_size", d0.platoon_size), ge=1, le=100
        ),
    )

    def vclass(name: str, dv: VClass) -> VClass:
        t = _table(d, name)
        return VClass(
            tau_s=_num(f"{name}.tau_s", t.get("tau_s", dv.tau_s), gt=0, le=10),
            speed_dev=_num(f"{name}.speed_dev", t.get("speed_dev", dv.speed_dev), ge=0, le=1),
        )

    cav, human = vclass("cav", dflt.cav), vclass("human", dflt.human)
    ct = _table(d, "cav")
    kind = ct.get("platoons", "soft")
    if kind not in PLATOON_KINDS:
        raise ScenarioError("cav.platoons", f"expected one of {PLATOON_KINDS}, got {kind!r}")
    lane_lo, lane_hi = road.lanes_up - road.lanes_down, road.lanes_up - 1
    lane = _int("cav.lane", ct.get("lane", lane_lo), ge=0, le=7)
    if not lane_lo <= lane <= lane_hi:
        raise ScenarioError(
            "cav.lane",
            f"out of range: {lane} (the lanes that continue through the drop are "
            f"{lane_lo}..{lane_hi}; 0 = the rightmost, ending lane)",
        )
    if "lane" in ct and kind != "hard":
        raise ScenarioError("cav.lane", 'only meaningful with platoons = "hard"')
    platoons = Platoons(kind=kind, lane=lane)
    sp = _table(d, "speed")
    profile = _profile(sp["profile_kmh"]) if "profile_kmh" in sp else dflt.profile_kmh
    sm = _table(d, "sim")
    step = _num("sim.step_s", sm.get("step_s", dflt.step_s), gt=0, le=10)
    dt = _num("sim.dt_s", sm.get("dt_s", dflt.dt_s), ge=DT_MIN_S, le=DT_MAX_S)
    k = dt / step
    if abs(k - round(k)) > 1e-9 or round(k) < 1:
        raise ScenarioError(
            "sim.dt_s", f"impossible: publish step {dt} s is not a multiple of step_s {step} s"
        )
    if cav.tau_s < step:
        raise ScenarioError(
            "cav.tau_s",
            f"impossible: headway {cav.tau_s} s below the SUMO step {step} s "
            "(Krauss collides; see PAPER.md)",
        )
    if human.tau_s < step:
        raise ScenarioError("human.tau_s", f"impossible: {human.tau_s} s below step_s {step} s")
    if platoons.hard:
        if step > HARD_STEP_MAX_S + 1e-9:
            raise ScenarioError(
                "sim.step_s",
                f'impossible: {step} s with platoons = "hard" (SUMO\'s CACC is written for '
                f"steps <= {HARD_STEP_MAX_S} s; at 0.5 s it collides)",
            )
        v_max = max(v for _t, v in profile) / 3.6
        need = (demand.platoon_size - 1) * platoon_spacing_m(cav.tau_s, v_max) + VEH_LENGTH_M
        if need > CAV_SRC_M - 1.0:
            raise ScenarioError(
                "demand.platoon_size",
                f"impossible: a hard platoon of {demand.platoon_size} at "
                f"{v_max * 3.6:.0f} km/h needs {need:.0f} m, the CAV departure edge is "
                f"{CAV_SRC_M:.0f} m (fewer members, a smaller cav.tau_s, or soft platoons)",
            )
    duration = _top("duration_s", d.get("duration_s", dflt.duration_s), dt)
    seed = _top("seed", d.get("seed", dflt.seed), dt)
    headway = _top("headway_s", d.get("headway_s", dflt.headway_s), dt)
    return Scenario(
        section=section,
        duration_s=duration,
        seed=seed,
        headway_s=headway,
        road=road,
        demand=demand,
        cav=cav,
        human=human,
        platoons=platoons,
        profile_kmh=profile,
        step_s=step,
        dt_s=dt,
        source_text=source_text,
        source=source,
    )


def shipped() -> list[str]:
    """Names of the scenarios shipped in ``publishers/scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate TOML text."""
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("<toml>", f"malformed TOML: {e}", source) from None
    try:
        return from_dict(d, source_text=text, source=source)
    except ScenarioError as e:
        raise ScenarioError(e.field, e.reason, source) from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``stationary``) or a TOML file by path."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix != ".toml" and "/" not in s and (SCENARIO_DIR / f"{s}.toml").is_file():
        p = SCENARIO_DIR / f"{s}.toml"
    if not p.is_file():
        raise ScenarioError(
            "<scenario>",
            f"{s!r} is neither a shipped scenario ({', '.join(shipped())}) nor a file",
        )
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError("<scenario>", f"cannot read {p}: {e}") from None
    return parse_scenario(text, source=str(p))
