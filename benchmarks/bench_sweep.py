"""Cost of one headway-sweep run against a bare testbed run of the same scenario and Δ.

    .venv/bin/python benchmarks/bench_sweep.py                    # 2 h stationary, Δ = 4.5 s
    .venv/bin/python benchmarks/bench_sweep.py --duration 900 --delta 3

The sweep run (:func:`publishers.sweep.simulate`) adds SUMO's tripinfo output and the drain
(simulating on after the demand ends until the road is empty) to the plain testbed loop.
Prints wall and process CPU time of both and their ratio, and the sweep runs per hour this
machine sustains with ``--jobs`` workers (from the CPU time: on a machine shared with other
work the wall time says more about the neighbours than about the code).
"""

from __future__ import annotations

import argparse
import time

from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import Testbed
from hqm_twin.sweep import RunTask, simulate


def bare(scenario, delta: float, seed: int) -> tuple[float, float]:
    sc = scenario.with_overrides(headway_s=delta, seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    with Testbed(sc) as tb:
        for _ in tb:
            pass
    return time.perf_counter() - t0, time.process_time() - c0


def sweep_run(scenario, delta: float, seed: int, drain_s: float) -> tuple[float, float, dict]:
    t0, c0 = time.perf_counter(), time.process_time()
    r = simulate(RunTask(scenario, delta, 0, seed, drain_s))
    return time.perf_counter() - t0, time.process_time() - c0, r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m [m] (default: the scenario's)",
    )
    p.add_argument("--delta", type=float, default=4.5)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--drain", type=float, default=1800.0)
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args()
    sc = load_scenario(a.scenario).with_overrides(upstream_m=a.upstream)
    if a.duration is not None:
        sc = sc.with_overrides(duration_s=a.duration)
    bare(sc.with_overrides(duration_s=30.0), a.delta, a.seed)  # build and cache the net
    bw, bc = bare(sc, a.delta, a.seed)
    sw, scpu, r = sweep_run(sc, a.delta, a.seed, a.drain)
    print(
        f"scenario {sc.name}, {sc.duration_s:.0f} s, road.upstream_m {sc.road.upstream_m:g} m, "
        f"Δ = {a.delta:g} s, seed {a.seed}"
    )
    print(f"bare testbed : wall {bw:7.1f} s  cpu {bc:7.1f} s")
    print(
        f"sweep run    : wall {sw:7.1f} s  cpu {scpu:7.1f} s  (simulated {r['simulated_s']:.0f} s"
        f" incl. drain; {r['trips']} trips, trip delay {r['delay_all_s']:.2f} s)"
    )
    print(f"ratio sweep / bare (cpu): {scpu / bc:.2f}")
    print(f"sustained: about {3600 / scpu * a.jobs:.0f} sweep runs per hour with {a.jobs} cores")


if __name__ == "__main__":
    main()
