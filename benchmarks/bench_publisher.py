"""Publisher overhead: ``publish`` (counting, headway control, obs encoding, zenoh put to a
subscriber in this process) against bare libsumo stepping of the very same scenario files.

    .venv/bin/python benchmarks/bench_publisher.py                  # 2 h stationary
    .venv/bin/python benchmarks/bench_publisher.py --duration 900   # shorter

Both sides write the same route file and start SUMO with the same command line
(:func:`publishers.testbed.sumo_command`); the net is built (cached) before timing. The
bare side only calls ``simulationStep``. Two placements of the subscriber are measured:
``same-session`` (a subscriber on the publisher's own zenoh session: local delivery) and
``second-session`` (a second session in this process, connected over loopback TCP, as a
separate twin process would be). The subscriber acknowledges like ``hqm twin`` does
(bus/flow.py), so the publisher is credit-paced and told to expect one consumer; with
``--plain`` it is a bare subscriber (the publisher then waits 1 s for acks before step 0
and runs unpaced: the figure before issue 14). ``--repeat`` runs every side that many
times, interleaved.

Printed per placement: the wall-time ratio publisher / bare (medians and minima; target
<= 1.15), the process CPU ratio (includes zenoh's threads) and the main-thread CPU ratio
(the critical path: SUMO, counting, encoding, put). On a machine shared with other work the
wall times of a one-thread process and a many-thread one are not scheduled alike, and on
two hyper-threads zenoh's background threads slow SUMO down: read the CPU ratios too.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from hqm_twin.bus.flow import AckPublisher
from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.publishers import demand as demand_mod
from hqm_twin.publishers.network import build_network
from hqm_twin.publishers.scenario import Scenario, load_scenario
from hqm_twin.publishers.testbed import sumo_command
from hqm_twin.publishers.verb import publish
from hqm_twin.twin.messages import key_of

PLACEMENTS = ("same-session", "second-session")


def bare(sc: Scenario) -> dict[str, float]:
    import libsumo

    net = build_network(sc.road, sc.speed_kmh(0) / 3.6)
    work = Path(tempfile.mkdtemp(prefix="hqm-bench-"))
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        routes = work / "demand.rou.xml"
        demand_mod.write_routes(sc, routes)
        libsumo.start(sumo_command(sc, net.net, routes))
        for _ in range(sc.steps * sc.substeps):
            libsumo.simulationStep()
        libsumo.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cpu = time.process_time() - c0
    return {"wall": time.perf_counter() - t0, "cpu": cpu, "main": cpu}


def published(
    sc: Scenario, placement: str, plain: bool = False
) -> tuple[dict[str, float], dict[str, Any]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusOptions(listen=(ep,))) as a, open_session(BusOptions(connect=(ep,))) as b:
        got = 0
        done = threading.Event()
        sub_session = a if placement == "same-session" else b
        # an acknowledging consumer, as ``hqm twin`` is (bus/flow.py): the publisher is
        # credit-paced by it and starts as soon as it is heard; --plain: a bare subscriber
        # (the publisher then waits up to 1 s for an ack that never comes, and runs unpaced)
        ack = None if plain else AckPublisher(sub_session, "bench")

        def on_obs(_sample: object) -> None:
            nonlocal got
            got += 1
            if ack is not None:
                ack.processed = got
            if got == sc.steps:
                done.set()

        sub = sub_session.declare_subscriber(key_of(sc.section, "obs"), on_obs)
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        # (--plain passes nothing new: the same call runs against an older publisher)
        more: dict[str, Any] = {} if plain else {"expect_consumers": 1}
        s = publish(a, sc, progress=False, control=True, wait_subscribers_s=10, **more)
        main_cpu = time.thread_time() - m0
        if not done.wait(30):
            raise RuntimeError(f"subscriber got {got} of {sc.steps} obs")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        sub.undeclare()
        if ack is not None:
            ack.close()
    s["received"] = got
    return {"wall": wall, "cpu": cpu, "main": main_cpu}, s


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=None, help="simulated s (default: file)")
    p.add_argument("--upstream", type=float, default=None, help="road.upstream_m [m] (file's)")
    p.add_argument("--repeat", type=int, default=3, help="interleaved runs per side")
    p.add_argument("--placement", choices=[*PLACEMENTS, "both"], default="both")
    p.add_argument(
        "--plain",
        action="store_true",
        help="a subscriber that does not acknowledge (the measurement before issue 14)",
    )
    args = p.parse_args()
    sc = load_scenario(args.scenario).with_overrides(
        duration_s=args.duration, upstream_m=args.upstream
    )
    placements = PLACEMENTS if args.placement == "both" else (args.placement,)
    build_network(sc.road, sc.speed_kmh(0) / 3.6)
    bare(sc.with_overrides(duration_s=10))  # warm-up: libsumo's first start loads more
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in ("bare", *placements)}
    summary: dict[str, Any] = {}
    for _ in range(max(1, args.repeat)):
        runs["bare"].append(bare(sc))
        for pl in placements:
            r, summary = published(sc, pl, args.plain)
            runs[pl].append(r)

    def med(side: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[side])

    def low(side: str, key: str) -> float:
        return min(r[key] for r in runs[side])

    print(
        f"scenario {sc.section}: {sc.steps} steps of {sc.dt_s} s ({sc.substeps} SUMO steps each), "
        f"upstream {sc.road.upstream_m:g} m"
    )
    for side in runs:
        walls = ", ".join(f"{r['wall']:.2f}" for r in runs[side])
        print(
            f"{side:15s} wall {med(side, 'wall'):7.2f} s (runs {walls})  "
            f"cpu {med(side, 'cpu'):6.2f} s  main-thread cpu {med(side, 'main'):6.2f} s"
        )
    for pl in placements:
        print(
            f"ratio {pl:15s}: wall {med(pl, 'wall') / med('bare', 'wall'):.3f} (median), "
            f"{low(pl, 'wall') / low('bare', 'wall'):.3f} (best); "
            f"cpu {med(pl, 'cpu') / med('bare', 'cpu'):.3f}; "
            f"main-thread cpu {med(pl, 'main') / med('bare', 'main'):.3f}   (target <= 1.15)"
        )
    print(
        f"obs sent {summary['messages']['obs']}, received {summary['received']}, "
        f"collisions {summary['collisions']}, teleports {summary['teleports']}, "
        f"credit-paced {summary['flow']['paced']}, "
        f"simulated speed-up {sc.steps * sc.dt_s / med(placements[-1], 'wall'):.0f}x real time"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
