"""The SUMO testbed: one libsumo simulation of a scenario, counted per publish step.

``Testbed(scenario)`` is a context manager that owns the (one per process) libsumo
simulation: it builds the net (:mod:`hqm_twin.publishers.network`), draws the demand
(:mod:`hqm_twin.publishers.demand`), starts SUMO at ``step_s`` sub-steps (0.1 s for hard
platoons) and, per publish step of ``dt_s`` (1 s), returns one :class:`hqm_twin.twin.messages.Obs`.

Counting (exact bookkeeping). A vehicle is *on the section* while its front is on a lane
of ``sec``, of the lane-drop junction's internal edges, or of ``bn`` (see
:mod:`hqm_twin.publishers.network`). The testbed reads those edges' vehicle lists at the end of
every publish step (every sub-step if dt > 1 s, so that no vehicle can cross the whole
section unseen); a vehicle is *in* at the first reading that finds it on the section and
*out* at the first that does not any more (it went on to ``down``, or was teleported
away); entry and exit times in :meth:`Testbed.outcomes` have that resolution (1 s). The
lane-drop passing times are read every sub-step. Step t covers simulated time
(t·dt, (t+1)·dt]; obs.t = t starts at 0.

- ``a(t)``: non-CAVs in during step t; ``m(t)``: non-CAVs on the section at its end.
- ``n(t)``: CAVs physically on the section at the end of step t.
- ``b(t)``: whole platoons. A platoon is counted, all ``l`` members at once, in the step
  where its first member (whichever member enters first) enters the section. The other
  members follow over the next seconds, so n(t) ramps up while a platoon enters.

So two conservation laws hold at every step, exactly:

- physical: Σa − (non-CAVs out) = m and (CAVs in) − (CAVs out) = n;
- batched:  Σb − (CAVs out) = n + pending(t), where pending(t) ≥ 0 is the number of
  members of already-announced platoons not yet on the section (:attr:`Testbed.pending`;
  0 whenever no platoon is part-way in).

Headway regulation (Δ > 0): when a platoon departs, its target time at the bottleneck
(the lane drop, end of ``sec``) is ``max(own nominal arrival, leader's expected arrival + Δ)``
where the nominal arrival is now + distance / free-flow speed and the leader is the
platoon that departed before it (its actual passing time once it passed). A platoon is
*held* while its target is later than its free arrival (now + distance / free-flow speed)
by more than ``HOLD_TOL_S``; then, every publish step, the guideline speed
distance/(target − now) (at most the free-flow speed, at least 1 m/s) is applied as the
maximum speed of its members, and once nothing binds any more (or it passes the lane drop)
the cap is lifted. A platoon that nothing holds is never touched, so a Δ that never binds
gives the run of Δ = 0 exactly. (A cap at the free-flow speed is not neutral in SUMO: the
network's lane speed is rounded to 0.01 m/s, so a capped front drives 27.7778 instead of
27.78 m/s and gets a singular vType; capping every front so, whenever Δ > 0, changed the
low-demand delays by about −0.19 s at any Δ.) A Δ below a hard string's own passing time
(~7.7 s) can still bind for a moment when the platoon ahead is slowed on the section, since
its free arrival is an optimistic estimate: at Δ = 4 s on a 1-h low-demand run, 41 capped
steps, trip delays changed by 0.0001 s.
Targets are refreshed each step with the current Δ, so a live change (``set_headway``,
from ``control`` messages) acts on the platoons still upstream. A platoon's passing time
is the first instant one of its members is past the lane drop, so measured head-to-head
gaps between consecutive platoons are ≥ Δ up to the 0.5-s sub-step and the car following.
Δ = 0 switches the regulation off (all platoons at the free-flow speed).

Hard platoons (``[cav] platoons = "hard"``, see :mod:`hqm_twin.publishers.demand`): every CAV
gets laneChangeMode 0 at departure (no lane change of its own, so members keep their lane
and order), the guideline speed caps only the platoon's front member (CACC followers keep
their own free speed and track it; capping them all disables CACC's gap closing), and the
whole platoon is released when its first member passes the lane drop (else the released
front runs away from the still-capped members and the string breaks). SUMO also checks
collisions on junctions (``--collision.check-junctions``). :meth:`Testbed.platoon_check`
reads the formation of the platoons before the lane drop (one lane, consecutive, in order,
at the gap) from SUMO's per-step lane lists.
"""

from __future__ import annotations

import itertools
import math
import shutil
import tempfile
import threading
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hqm_twin.publishers import demand as demand_mod
from hqm_twin.publishers import sumo_files
from hqm_twin.publishers.network import DROP_NODE, ROUTE_CAV, SRC_M, build_network
from hqm_twin.publishers.scenario import Scenario
from hqm_twin.twin.messages import MAX_UP_BINS, Obs

_ACTIVE: list[Testbed] = []
QUEUE_SPEED_SHARE = 0.6  # a step "has a queue" when sec's mean speed is below 60 % of v_free
# a hard platoon's pair is "at the gap" when |gap - (minGap + tau v)| <= max(1 m, 0.3 s * v)
GAP_TOL_M = 1.0
GAP_TOL_S = 0.3
# a platoon is held (its front capped) only while its target arrival at the lane drop is later
# than its free arrival (now + distance / v_free) by more than this; one SUMO step
HOLD_TOL_S = 0.1
# The roadside unit on the approach (obs.up_eta_*): every vehicle upstream of ``sec`` at the end
# of a step, binned by its distance to the section entrance / its own speed then (at least
# UP_MIN_SPEED_MS), in bins of UP_BIN_S; as many bins as a vehicle inserted now at the
# free-flow speed needs to reach the section from the human departure edge (SUMO's insertion
# point of non-CAVs, the nearer one), so that every bin published is complete up to the
# vehicles faster than the free-flow speed; at most MAX_UP_BINS.
UP_BIN_S = 5.0
UP_MIN_SPEED_MS = 0.5
UP_EDGES = ("cav_src", "hum_src", "approach")


@dataclass(frozen=True)
class Formation:
    """One platoon with >= 2 members on ``sec`` (before the lane drop), at one step."""

    k: int
    members: int  # members on sec
    one_lane: bool
    consecutive: bool  # no other vehicle between them in that lane, and in member order
    worst_gap_err_m: float  # max |gap - (minGap + tau v)| over consecutive pairs (nan if split)
    at_gap: bool

    @property
    def ok(self) -> bool:
        return self.one_lane and self.consecutive and self.at_gap


@dataclass(frozen=True)
class Outcome:
    """One vehicle's trip through the section (times are simulated seconds)."""

    vid: str
    cls: str  # "human" or "cav"
    platoon: int  # platoon index, -1 for humans
    t_in_s: float
    t_out_s: float
    t_bottleneck_s: float | None
    travel_time_s: float
    free_flow_s: float  # L / own desired free-flow speed at entry

    @property
    def delay_s(self) -> float:
        return self.travel_time_s - self.free_flow_s


def mean_delay(outcomes: Sequence[Outcome]) -> dict[str, float]:
    """Mean delay (travel time − free-flow travel time) [s] by class and over all.

    Keys ``human``, ``cav``, ``all``; NaN where a class has no vehicle.
    """
    out: dict[str, float] = {}
    for cls in ("human", "cav", "all"):
        sel = [o.delay_s for o in outcomes if cls == "all" or o.cls == cls]
        out[cls] = sum(sel) / len(sel) if sel else math.nan
    return out


@dataclass
class _Platoon:
    k: int
    members: list[str]
    departed_s: float | None = None
    nominal_s: float | None = None  # nominal arrival at the lane drop, set at departure
    target_s: float | None = None
    passed_s: float | None = None
    entered: set[str] = field(default_factory=set)
    announced: bool = False


def _parse_vid(vid: str) -> tuple[str, int, int]:
    if vid.startswith("p"):
        k, j = vid[1:].split(".")
        return "cav", int(k), int(j)
    return "human", -1, -1


class _InThread:
    """``fn(*args)`` in a thread started now; ``join()`` waits and raises what it raised."""

    def __init__(self, fn: Any, *args: Any) -> None:
        self._error: BaseException | None = None

        def run() -> None:
            try:
                fn(*args)
            except BaseException as e:  # handed to join()
                self._error = e

        self._thread = threading.Thread(target=run, name="hqm-sumocfg", daemon=True)
        self._thread.start()

    def join(self) -> None:
        self._thread.join()
        e, self._error = self._error, None
        if e is not None:
            raise e


def _sub_step_calls(libsumo: Any) -> tuple[Any, ...]:
    """The calls ``step()`` makes every SUMO sub-step, bound once: (step, time, colliding
    vehicles, starting teleports, departed ids, an edge's vehicle ids). The SWIG functions
    themselves where libsumo has them (what its Python wrappers call; ``simulationStep``'s
    wrapper adds only the step listeners, which the testbed never adds), else the wrappers."""
    raw = getattr(libsumo, "_libsumo", None)
    names = (
        ("simulation_step", libsumo.simulation.step),
        ("simulation_getTime", libsumo.simulation.getTime),
        ("simulation_getCollidingVehiclesNumber", libsumo.simulation.getCollidingVehiclesNumber),
        ("simulation_getStartingTeleportNumber", libsumo.simulation.getStartingTeleportNumber),
        ("simulation_getDepartedIDList", libsumo.simulation.getDepartedIDList),
        ("edge_getLastStepVehicleIDs", libsumo.edge.getLastStepVehicleIDs),
    )
    return tuple(getattr(raw, n, wrapper) for n, wrapper in names)


def _vehicle_calls(libsumo: Any) -> tuple[Any, Any, Any]:
    """(driving distance, speed, lane position) of a vehicle, bound once (the SWIG functions
    if there)."""
    raw = getattr(libsumo, "_libsumo", None)
    dist = getattr(raw, "vehicle_getDrivingDistance", None)
    speed = getattr(raw, "vehicle_getSpeed", None)
    pos = getattr(raw, "vehicle_getLanePosition", None)
    if dist is None or speed is None or pos is None:
        return (
            lambda vid, edge, pos, lane=0: libsumo.vehicle.getDrivingDistance(vid, edge, pos, lane),
            libsumo.vehicle.getSpeed,
            libsumo.vehicle.getLanePosition,
        )
    return dist, speed, pos


def _route_terms(libsumo: Any, route: Sequence[str], to_edge: str) -> dict[str, tuple[float, ...]]:
    """Per normal edge of ``route`` before ``to_edge``: the lengths SUMO adds, in its order, to
    the driving distance of a vehicle on it to the start of ``to_edge``.

    ``vehicle.getDrivingDistance(vid, to_edge, 0.0)`` of a vehicle at lane position ``p`` of a
    normal edge is SUMO's ``MSRoute::getDistanceBetween``: ``d = -p``, then, edge by edge up
    to ``to_edge``, ``d += edge length`` (its first lane's) and ``d += the internal (junction)
    lengths to the next edge`` (``MSEdge::getInternalFollowingLengthTo``: ``0.0 +`` each
    internal edge's length), then ``d += 0.0`` (the position on ``to_edge``: no change, d > 0
    here). The same additions in the same order give the same double; tests/test_up_eta.py
    checks it against SUMO's call at every vehicle and step of a run."""
    lane_len, links, edge_of = (
        libsumo.lane.getLength,
        libsumo.lane.getLinks,
        libsumo.lane.getEdgeID,
    )
    out: dict[str, tuple[float, ...]] = {}
    stop = list(route).index(to_edge)
    for i in range(stop):
        terms: list[float] = []
        for e, nxt in itertools.pairwise(route[i : stop + 1]):
            terms.append(lane_len(f"{e}_0"))
            internal, lane = 0.0, f"{e}_0"
            while True:  # the connection's via (internal) lanes, up to nxt
                via = next((lk[4] for lk in links(lane) if edge_of(lk[0]) == nxt), "")
                if not via:
                    break
                internal += lane_len(via)
                lane = via
            terms.append(internal)
        out[route[i]] = tuple(terms)
    return out


class Testbed:
    """One libsumo run of a scenario. Use as a context manager; ``step()`` per publish step."""

    __test__ = False  # not a pytest test class, despite the name

    def __init__(
        self,
        scenario: Scenario,
        *,
        run_id: str | None = None,
        additional_files: Sequence[str | Path] = (),
        sumo_args: Sequence[str] = (),
        files_dir: str | Path | None = None,
        fcd: bool = False,
        tripinfo: bool = False,
    ) -> None:
        self.scenario = scenario
        self.run_id = run_id or f"{scenario.section}-s{scenario.seed}"
        self.headway_s = float(scenario.headway_s)
        self._additional = [str(p) for p in additional_files]
        self._extra_args = list(sumo_args)
        # a run folder: net, routes, sumo.sumocfg, sumo.log (+ fcd.xml, tripinfo.xml) in it
        self.files_dir = None if files_dir is None else Path(files_dir)
        self._outputs = {"fcd": fcd, "tripinfo": tripinfo}
        self._workdir: Path | None = None
        self._config: _InThread | None = None  # sumo.sumocfg being written (files_dir)
        self._started = False
        self._closed = False
        self.t = 0
        self.L_m = 0.0
        self.collisions = 0
        self.teleports = 0
        self.max_pending_insertion = 0
        self.halting_sum = 0
        self.halting_max = 0
        self.queue_steps = 0
        self.cum_in = {"human": 0, "cav": 0}
        self.cum_out = {"human": 0, "cav": 0}
        self.cum_a = 0
        self.cum_b = 0
        self._on: dict[str, float] = {}  # vid -> entry time, on the section now
        self._passed: dict[str, float] = {}  # vid -> lane-drop passing time (on section)
        self._ff: dict[str, float] = {}  # vid -> free-flow traverse time at entry
        self._outcomes: list[Outcome] = []
        self._platoons: list[_Platoon] = []
        self._regulated: set[str] = set()
        self._first_active = 0  # platoons before this index passed (and so did their leaders)
        self._v_kmh = scenario.speed_kmh(0.0)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Testbed:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        import libsumo

        if self._started:
            raise RuntimeError("this Testbed was already started")
        if _ACTIVE or libsumo.simulation.isLoaded():
            raise RuntimeError(
                "a libsumo simulation is already running in this process "
                "(libsumo allows one at a time: close the other Testbed first)"
            )
        sc = self.scenario
        net = build_network(sc.road, sc.speed_kmh(0.0) / 3.6)
        self._workdir = Path(tempfile.mkdtemp(prefix="hqm-testbed-"))
        routes = (self.files_dir or self._workdir) / sumo_files.ROUTES
        routes.parent.mkdir(parents=True, exist_ok=True)
        self.demand = demand_mod.write_routes(sc, routes)
        self._platoons = [
            _Platoon(k, [f"p{k}.{j}" for j in range(self.demand.platoon_size)])
            for k in range(len(self.demand.platoon_departs))
        ]
        self.sumo_cmd = sumo_command(sc, net.net, routes, self._additional) + self._extra_args
        if self.files_dir is not None:
            self.sumo_cmd = sumo_files.prepare(
                self.sumo_cmd, sc, net.net, self.files_dir, config=False, **self._outputs
            )
            # sumo.sumocfg: a SUMO process saves it while libsumo starts (~0.1 s of the
            # start-up, mostly that process's own start); close() waits for it and raises
            # if it failed
            self._config = _InThread(
                sumo_files.write_config,
                self.sumo_cmd,
                sc,
                self.files_dir / sumo_files.CONFIG,
            )
        try:
            libsumo.start(self.sumo_cmd)
        except Exception:
            shutil.rmtree(self._workdir, ignore_errors=True)
            if self._config is not None:
                self._config.join()
            raise
        _ACTIVE.append(self)
        self._started = True
        self._lib = libsumo
        self._drop_edges = tuple(
            e for e in libsumo.edge.getIDList() if e.startswith(f":{DROP_NODE}_")
        )
        self._bneck_edges = (*self._drop_edges, "bn")
        self._all_lanes = tuple(libsumo.lane.getIDList())
        internal = [libsumo.lane.getLength(f"{e}_0") for e in self._drop_edges]
        self.L_m = round(
            libsumo.lane.getLength("sec_0")
            + (sum(internal) / len(internal) if internal else 0.0)
            + libsumo.lane.getLength("bn_0"),
            2,
        )
        self.sec_length_m = libsumo.lane.getLength("sec_0")
        # the approach as the roadside unit sees it: the departure edges, the approach and
        # the junctions between them (n1..n3)
        self._up_edges = UP_EDGES + tuple(
            e for e in libsumo.edge.getIDList() if e.startswith((":n1_", ":n2_", ":n3_"))
        )
        self._up_reach_m = sc.road.upstream_m - SRC_M  # from the human departure point
        # Membership is read once per publish step when no vehicle can cross the whole
        # section within one (section >= 90 m, dt <= 1 s, speeds <= 250 km/h); else per
        # sub-step. Lane-drop passings are read every sub-step either way.
        self._count_every_substep = sc.dt_s > 1.0
        self._substeps = sc.substeps
        self._sub_calls = _sub_step_calls(libsumo)
        self._up_calls = _vehicle_calls(libsumo)
        # the roadside unit's arithmetic distances (see _up_eta): the terms of each normal
        # edge before sec (one route holds them all); None = SUMO's call (junction lanes)
        terms = _route_terms(libsumo, ROUTE_CAV, "sec")
        self._up_plan = tuple((e, terms.get(e)) for e in self._up_edges)

    def close(self) -> None:
        if self._started and not self._closed:
            self._closed = True
            try:
                self._lib.close()
            finally:
                if self in _ACTIVE:
                    _ACTIVE.remove(self)
                if self._workdir is not None:
                    shutil.rmtree(self._workdir, ignore_errors=True)
            if self._config is not None:
                self._config.join()  # raises what write_config raised

    # ------------------------------------------------------------------ control
    def set_headway(self, delta_s: float) -> None:
        """Apply a platoon headway Δ [s] from now on (0 switches the regulation off)."""
        d = float(delta_s)
        if not math.isfinite(d) or d < 0:
            raise ValueError(f"headway_s: expected a finite number >= 0, got {delta_s!r}")
        self.headway_s = d

    # ------------------------------------------------------------------ stepping
    @property
    def steps(self) -> int:
        return self.scenario.steps

    @property
    def done(self) -> bool:
        return self.t >= self.steps

    @property
    def pending(self) -> int:
        """Members of announced platoons (counted in b) not yet on the section."""
        return sum(len(p.members) - len(p.entered) for p in self._platoons if p.announced)

    def __iter__(self) -> Iterator[Obs]:
        while not self.done:
            yield self.step()

    def step(self) -> Obs:
        """Advance one publish step and return its observation."""
        if not self._started or self._closed:
            raise RuntimeError("Testbed is not running (use it as a context manager)")
        if self.done:
            raise RuntimeError(f"the scenario's duration is over ({self.steps} steps done)")
        lib = self._lib
        sc = self.scenario
        t = self.t
        v_kmh = sc.speed_kmh(t * sc.dt_s)
        if abs(v_kmh - self._v_kmh) > 1e-9:
            v_ms = v_kmh / 3.6
            for lane in self._all_lanes:
                lib.lane.setMaxSpeed(lane, v_ms)
            self._v_kmh = v_kmh
        if self.headway_s > 0 or self._regulated:
            self._regulate(lib.simulation.getTime())
        a = b = 0
        last = self._substeps - 1
        # the per-sub-step calls, bound once in start() (a sub-step is SUMO's 0.1 s: every
        # call counts); vehicles past the lane drop (its internal edges and bn) are read every
        # sub-step: the first reading that finds one is its passing time
        sim_step, get_time, colliding, teleporting, departed, edge_ids = self._sub_calls
        bneck_edges, passed, on_pass = self._bneck_edges, self._passed, self._on_pass
        every = self._count_every_substep
        collisions = teleports = 0
        for i in range(self._substeps):
            sim_step(0.0)
            now = get_time()
            collisions += colliding()
            teleports += teleporting()
            for vid in departed():
                if vid[0] == "p":
                    self._on_depart(vid, now)
            in_bneck: list[str] = []
            for e in bneck_edges:
                ids = edge_ids(e)
                if ids:
                    in_bneck.extend(ids)
                    for vid in ids:
                        if vid not in passed:
                            passed[vid] = now
                            if vid[0] == "p":
                                on_pass(vid, now)
            if every or i == last:
                da, db = self._count(now, in_bneck)
                a += da
                b += db
        self.collisions += collisions
        self.teleports += teleports
        self.max_pending_insertion = max(
            self.max_pending_insertion, len(lib.simulation.getPendingVehicles())
        )
        halting = lib.edge.getLastStepHaltingNumber("sec")
        self.halting_sum += halting
        self.halting_max = max(self.halting_max, halting)
        self.queue_steps += lib.edge.getLastStepMeanSpeed("sec") < QUEUE_SPEED_SHARE * v_kmh / 3.6
        self.cum_a += a
        self.cum_b += b
        m = self.cum_in["human"] - self.cum_out["human"]
        n = self.cum_in["cav"] - self.cum_out["cav"]
        obs = Obs(
            run_id=self.run_id,
            section=sc.section,
            seq=t,
            t=t,
            dt_s=sc.dt_s,
            a=a,
            b=b,
            m=m,
            n=n,
            l=sc.demand.platoon_size,
            v_free_kmh=round(v_kmh, 6),
            L_m=self.L_m,
            headway_s=self.headway_s,
            **self._up_eta(v_kmh / 3.6),
        )
        self.t += 1
        return obs

    def _up_eta(self, v_free_ms: float) -> dict[str, Any]:
        """obs.up_eta_*: the vehicles upstream of the section now, by distance / own speed.

        The arithmetic is exactly ``floor(d / max(v, UP_MIN_SPEED_MS) / UP_BIN_S)`` (``max(v,
        m)`` is ``m if v < m else v``, NaN included), ``d`` the driving distance to ``sec``.
        On the normal edges (where nearly every vehicle is) ``d`` is SUMO's own sum from the
        vehicle's lane position (:func:`_route_terms`: the same double as
        ``vehicle.getDrivingDistance(vid, "sec", 0.0)``, about half its cost); on a junction's
        internal lanes (0.1 m, rarely anyone at a step's end) it is SUMO's call. So two
        libsumo calls per upstream vehicle (lane position or distance, speed), bound once."""
        k = min(MAX_UP_BINS, math.floor(self._up_reach_m / max(v_free_ms, 1e-9) / UP_BIN_S))
        ca, cb = [0] * k, [0] * k
        dist, speed, lane_pos = self._up_calls
        ids, isfinite, floor = self._sub_calls[5], math.isfinite, math.floor
        v_min, bin_s = UP_MIN_SPEED_MS, UP_BIN_S
        for e, terms in self._up_plan:
            vids = ids(e)
            if not vids:
                continue
            if terms is None:  # a junction's internal lane: SUMO's driving distance
                for vid in vids:
                    d = dist(vid, "sec", 0.0, 0)
                    if not (d >= 0.0 and isfinite(d)):  # not on its way into sec (cannot be)
                        continue
                    v = speed(vid)
                    j = floor(d / (v_min if v < v_min else v) / bin_s)
                    if j < k:
                        (cb if vid[0] == "p" else ca)[j] += 1
            elif len(terms) == 2:  # the approach: -p + its length + the junction's, inline
                t0, t1 = terms
                for vid, p, v in zip(vids, map(lane_pos, vids), map(speed, vids), strict=True):
                    j = floor((-p + t0 + t1) / (v_min if v < v_min else v) / bin_s)
                    if j < k:
                        (cb if vid[0] == "p" else ca)[j] += 1
            else:
                for vid, p, v in zip(vids, map(lane_pos, vids), map(speed, vids), strict=True):
                    d = -p
                    for x in terms:
                        d += x
                    j = floor(d / (v_min if v < v_min else v) / bin_s)
                    if j < k:
                        (cb if vid[0] == "p" else ca)[j] += 1
        return {"up_eta_bin_s": UP_BIN_S, "up_eta_a": tuple(ca), "up_eta_b": tuple(cb)}

    def _count(self, now: float, in_bneck: list[str]) -> tuple[int, int]:
        """Update the section membership; return (humans in, b batch).

        ``in_bneck``: the vehicles past the lane drop and still on the section (its internal
        edges and ``bn``), which ``step()`` reads every sub-step, noting first passings."""
        current: set[str] = set(self._sub_calls[5]("sec"))
        current.update(in_bneck)
        on = self._on
        a = b = 0
        for vid in sorted(on.keys() - current):
            t_in = on.pop(vid)
            cls, k, _ = _parse_vid(vid)
            self.cum_out[cls] += 1
            self._outcomes.append(
                Outcome(
                    vid,
                    cls,
                    k,
                    t_in,
                    now,
                    self._passed.pop(vid, None),
                    now - t_in,
                    self._ff.pop(vid, math.nan),
                )
            )
        new = current.difference(on)
        if new:
            v_ms = self._v_kmh / 3.6
            for vid in sorted(new):
                on[vid] = now
                cls, k, _ = _parse_vid(vid)
                self.cum_in[cls] += 1
                f = self._lib.vehicle.getSpeedFactor(vid)
                self._ff[vid] = self.L_m / min(v_ms * f, demand_mod.MAX_SPEED_MS)
                if cls == "human":
                    a += 1
                else:
                    p = self._platoons[k]
                    p.entered.add(vid)
                    if not p.announced:
                        p.announced = True
                        b += len(p.members)
        return a, b

    # ------------------------------------------------------------------ regulation
    def _distance(self, vid: str) -> float | None:
        d = self._lib.vehicle.getDrivingDistance(vid, "sec", self.sec_length_m)
        return d if d >= 0 else None

    def _on_depart(self, vid: str, now: float) -> None:
        if self.scenario.platoons.hard:
            self._lib.vehicle.setLaneChangeMode(vid, 0)
        _, k, _ = _parse_vid(vid)
        p = self._platoons[k]
        if p.departed_s is None:
            p.departed_s = now
            d = self._distance(vid)
            v = self._v_kmh / 3.6
            p.nominal_s = now + (d if d is not None else 0.0) / v
            if self.headway_s > 0:
                self._regulate(now, only=p)
        elif self.headway_s > 0 and p.target_s is not None and p.passed_s is None:
            self._regulate(now, only=p)

    def _on_pass(self, vid: str, now: float) -> None:
        _, k, _ = _parse_vid(vid)
        p = self._platoons[k]
        if p.passed_s is None:
            p.passed_s = now
        # hard platoons: release the whole string when its first member passes
        for m in p.members if self.scenario.platoons.hard else (vid,):
            if m in self._regulated:
                self._regulated.discard(m)
                self._lib.vehicle.setMaxSpeed(m, demand_mod.MAX_SPEED_MS)

    def _regulate(self, now: float, only: _Platoon | None = None) -> None:
        """Refresh targets and guideline speeds of the platoons still upstream."""
        lib = self._lib
        delta = self.headway_s
        v_free = self._v_kmh / 3.6
        if delta <= 0:
            for vid in list(self._regulated):
                self._regulated.discard(vid)
                lib.vehicle.setMaxSpeed(vid, demand_mod.MAX_SPEED_MS)
            return
        departed = set(lib.vehicle.getIDList())
        leader_eta: float | None = None
        platoons = self._platoons
        i = self._first_active
        while (
            i + 1 < len(platoons)
            and platoons[i].passed_s is not None
            and platoons[i + 1].passed_s is not None
        ):
            i += 1  # both passed: nobody behind needs platoon i any more
        self._first_active = i
        for p in platoons[self._first_active :]:
            if p.departed_s is None:
                break
            if p.passed_s is not None:
                leader_eta, p.target_s = p.passed_s, None
                continue
            members = [v for v in p.members if v in departed and v not in self._passed]
            dists = [d for d in (self._distance(v) for v in members) if d is not None]
            d = min(dists) if dists else 0.0
            eta_free = now + d / v_free
            target = max(p.nominal_s or eta_free, eta_free)
            if leader_eta is not None:
                target = max(target, leader_eta + delta)
            p.target_s = target
            leader_eta = target
            if only is not None and p is not only:
                continue
            if target - eta_free <= HOLD_TOL_S:
                # nothing binds: no cap (a cap at v_free is not neutral in SUMO, see above)
                for vid in p.members:
                    if vid in self._regulated:
                        self._regulated.discard(vid)
                        lib.vehicle.setMaxSpeed(vid, demand_mod.MAX_SPEED_MS)
                continue
            v = min(v_free, max(1.0, d / (target - now)))
            # hard platoons: only the front member is capped, CACC spaces the others
            for vid in members[:1] if self.scenario.platoons.hard else members:
                lib.vehicle.setMaxSpeed(vid, v)
                self._regulated.add(vid)

    # ------------------------------------------------------------------ formation
    def platoon_check(self) -> list[Formation]:
        """The formation, now, of every platoon with >= 2 members on ``sec``."""
        lib = self._lib
        tau = self.scenario.cav.tau_s
        seen: dict[int, list[tuple[int, int, int, float, str]]] = {}
        for i in range(self.scenario.road.lanes_up):
            ids = lib.lane.getLastStepVehicleIDs(f"sec_{i}")
            order = sorted(((lib.vehicle.getLanePosition(v), v) for v in ids), reverse=True)
            for rank, (pos, vid) in enumerate(order):
                if vid[0] == "p":
                    _, k, j = _parse_vid(vid)
                    seen.setdefault(k, []).append((i, rank, j, pos, vid))
        out: list[Formation] = []
        for k, ms in sorted(seen.items()):
            if len(ms) < 2:
                continue
            one_lane = len({m[0] for m in ms}) == 1
            ms.sort(key=lambda m: (m[0], m[1]))
            ranks, js = [m[1] for m in ms], [m[2] for m in ms]
            consecutive = one_lane and ranks == list(range(ranks[0], ranks[0] + len(ms)))
            consecutive = consecutive and js == list(range(js[0], js[0] + len(ms)))
            worst, at_gap = math.nan, False
            if consecutive:
                worst, at_gap = 0.0, True
                for (_, _, _, pa, _), (_, _, _, pb, vb) in itertools.pairwise(ms):
                    v = lib.vehicle.getSpeed(vb)
                    gap = pa - demand_mod.VEH_LENGTH_M - pb
                    err = abs(gap - lib.vehicle.getMinGap(vb) - tau * v)
                    worst = max(worst, err)
                    at_gap = at_gap and err <= max(GAP_TOL_M, GAP_TOL_S * v)
            out.append(Formation(k, len(ms), one_lane, consecutive, worst, at_gap))
        return out

    # ------------------------------------------------------------------ results
    def on_section(self) -> dict[str, float]:
        """Vehicles on the section now: id -> entry time [s] (ids ``h*`` humans, ``p*`` CAVs)."""
        return dict(self._on)

    def outcomes(self) -> list[Outcome]:
        """Every vehicle that has passed through the section so far."""
        return list(self._outcomes)

    def platoon_passing_times(self) -> list[float]:
        """Lane-drop passing time of each platoon that passed it, in platoon order."""
        return [p.passed_s for p in self._platoons if p.passed_s is not None]

    def platoons(self) -> list[dict[str, Any]]:
        """Per platoon so far: index, departure, lane-drop target and passing time [s]."""
        return [
            {"k": p.k, "departed_s": p.departed_s, "target_s": p.target_s, "passed_s": p.passed_s}
            for p in self._platoons
            if p.departed_s is not None
        ]

    def summary(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "scenario": self.scenario.section,
            "seed": self.scenario.seed,
            "steps": self.t,
            "simulated_s": self.t * self.scenario.dt_s,
            "L_m": self.L_m,
            "headway_s": self.headway_s,
            "vehicles_in": dict(self.cum_in),
            "vehicles_out": dict(self.cum_out),
            "on_section": len(self._on),
            "platoons_in": sum(1 for p in self._platoons if p.announced),
            "collisions": self.collisions,
            "teleports": self.teleports,
            "max_insertion_backlog": self.max_pending_insertion,
            "queue": {
                "halting_veh_mean": self.halting_sum / self.t if self.t else 0.0,
                "halting_veh_max": self.halting_max,
                "steps_with_queue_share": self.queue_steps / self.t if self.t else 0.0,
            },
            "mean_delay_s": mean_delay(self._outcomes),
        }


def outcomes_as_dicts(outcomes: Sequence[Outcome]) -> list[dict[str, Any]]:
    return [asdict(o) for o in outcomes]


def sumo_binary() -> str:
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


def sumo_command(
    scenario: Scenario, net: Path, routes: Path, additional: Sequence[str] = ()
) -> list[str]:
    """The SUMO command line of a scenario (also what the benchmark's bare run uses)."""
    cmd = [
        sumo_binary(),
        "--net-file", str(net),
        "--route-files", str(routes),
        "--step-length", f"{scenario.step_s}",
        "--seed", str(scenario.seed),
        "--begin", "0",
        "--no-step-log", "true",
        "--duration-log.disable", "true",
        "--no-warnings", "true",
        "--xml-validation", "never",
    ]  # fmt: skip
    if scenario.platoons.hard:
        cmd += ["--collision.check-junctions", "true"]
    if additional:
        cmd += ["--additional-files", ",".join(additional)]
    return cmd
