"""Publisher overhead: ``publish`` (counting, headway control, obs encoding, zenoh put to a
subscriber in this process) against bare libsumo stepping of the very same scenario files.

    .venv/bin/python benchmarks/bench_publisher.py                  # 2 h stationary
    .venv/bin/python benchmarks/bench_publisher.py --duration 900   # shorter

Both sides write the same route file and start SUMO with the same command line
(:func:`publishers.testbed.sumo_command`); the net is built (cached) before timing. The
bare side only calls ``simulationStep``. Prints both wall times and their ratio
(target: publisher / bare <= 1.15). ``--repeat`` runs both sides that many times,
interleaved, and compares the medians and the minima. The process CPU time (which includes
zenoh's threads) is printed too: on a machine shared with other work, the wall time of the
bare side (one thread) and of the publisher (several) are not scheduled alike.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

from publishers import demand as demand_mod
from publishers.network import build_network
from publishers.scenario import Scenario, load_scenario
from publishers.testbed import sumo_command
from publishers.verb import publish
from twin.bus import BusOptions, free_port, open_session
from twin.messages import key_of


def bare(sc: Scenario) -> tuple[float, float]:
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
    return time.perf_counter() - t0, time.process_time() - c0


def published(sc: Scenario) -> tuple[float, float, dict]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusOptions(listen=(ep,))) as a, open_session(BusOptions(connect=(ep,))) as b:
        got = 0
        done = threading.Event()

        def on_obs(_sample: object) -> None:
            nonlocal got
            got += 1
            if got == sc.steps:
                done.set()

        sub = b.declare_subscriber(key_of(sc.section, "obs"), on_obs)
        t0, c0 = time.perf_counter(), time.process_time()
        s = publish(a, sc, progress=False, control=True, wait_subscribers_s=10)
        if not done.wait(30):
            raise RuntimeError(f"subscriber got {got} of {sc.steps} obs")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        sub.undeclare()
    s["received"] = got
    return wall, cpu, s


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=None, help="simulated s (default: file)")
    p.add_argument("--repeat", type=int, default=3, help="interleaved runs per side (median)")
    args = p.parse_args()
    sc = load_scenario(args.scenario).with_overrides(duration_s=args.duration)
    build_network(sc.road, sc.speed_kmh(0) / 3.6)
    bare(sc.with_overrides(duration_s=10))  # warm-up: libsumo's first start loads more
    bares, pubs, bcpu, pcpu = [], [], [], []
    summary: dict = {}
    for _ in range(max(1, args.repeat)):
        w, c = bare(sc)
        bares.append(w)
        bcpu.append(c)
        w, c, summary = published(sc)
        pubs.append(w)
        pcpu.append(c)
    tb, tp = statistics.median(bares), statistics.median(pubs)
    cb, cp = statistics.median(bcpu), statistics.median(pcpu)
    print(f"scenario {sc.section}: {sc.steps} steps of {sc.dt_s} s ({sc.substeps} SUMO steps each)")
    print(
        f"bare libsumo stepping : {tb:8.2f} s wall   (runs: {', '.join(f'{x:.2f}' for x in bares)})"
    )
    print(
        f"publisher (obs->zenoh): {tp:8.2f} s wall   (runs: {', '.join(f'{x:.2f}' for x in pubs)})"
    )
    print(f"ratio publisher / bare: {tp / tb:8.3f}   (wall, medians; target <= 1.15)")
    print(f"ratio, best of {len(pubs)} runs : {min(pubs) / min(bares):8.3f}   (wall, minima)")
    print(
        f"CPU time bare / publ. : {cb:8.2f} s / {cp:.2f} s   ratio {cp / cb:.3f} "
        "(process CPU incl. zenoh threads; robust to other load on the machine)"
    )
    print(
        f"obs sent {summary['messages']['obs']}, received {summary['received']}, "
        f"collisions {summary['collisions']}, teleports {summary['teleports']}, "
        f"simulated speed-up {sc.steps * sc.dt_s / tp:.0f}x real time"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
