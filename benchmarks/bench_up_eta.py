"""The roadside unit (``Testbed._up_eta``) against its previous form, on the same SUMO state.

    .venv/bin/python benchmarks/bench_up_eta.py --duration 900                  # 1.5-km road
    .venv/bin/python benchmarks/bench_up_eta.py --duration 900 --upstream 9500

Every publish step, after ``step()``, both are called on the same state, in alternating
order: the testbed's (lane position + the route's lengths on the normal edges, see
:func:`hqm_twin.publishers.testbed._route_terms`) and the previous one (SUMO's
``getDrivingDistance`` and ``getSpeed`` for every vehicle, the SWIG functions bound once: the
code before this change). Their results must be equal at every step (else it stops). Printed:
per-step wall µs of each (medians and sums) and the ratio, so a loaded machine disturbs both
alike.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Any

from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import UP_BIN_S, UP_MIN_SPEED_MS, Testbed
from hqm_twin.twin.messages import MAX_UP_BINS


def previous_up_eta(tb: Testbed, v_free_ms: float) -> dict[str, Any]:
    """``Testbed._up_eta`` before: SUMO's driving distance for every upstream vehicle."""
    k = min(MAX_UP_BINS, math.floor(tb._up_reach_m / max(v_free_ms, 1e-9) / UP_BIN_S))
    ca, cb = [0] * k, [0] * k
    dist, speed, _ = tb._up_calls
    ids, isfinite, floor = tb._sub_calls[5], math.isfinite, math.floor
    v_min, bin_s = UP_MIN_SPEED_MS, UP_BIN_S
    for e in tb._up_edges:
        for vid in ids(e):
            d = dist(vid, "sec", 0.0, 0)
            if not (d >= 0.0 and isfinite(d)):
                continue
            v = speed(vid)
            j = floor(d / (v_min if v < v_min else v) / bin_s)
            if j < k:
                (cb if vid[0] == "p" else ca)[j] += 1
    return {"up_eta_bin_s": UP_BIN_S, "up_eta_a": tuple(ca), "up_eta_b": tuple(cb)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=900.0)
    p.add_argument("--upstream", type=float, default=None, help="road.upstream_m [m]")
    a = p.parse_args()
    sc = load_scenario(a.scenario).with_overrides(duration_s=a.duration, upstream_m=a.upstream)
    ns = time.perf_counter_ns
    new_us: list[float] = []
    old_us: list[float] = []
    vehicles = 0
    with Testbed(sc) as tb:
        while not tb.done:
            obs = tb.step()
            v = tb._v_kmh / 3.6
            for first in ("new", "old") if obs.t % 2 == 0 else ("old", "new"):
                t0 = ns()
                r = tb._up_eta(v) if first == "new" else previous_up_eta(tb, v)
                (new_us if first == "new" else old_us).append((ns() - t0) / 1e3)
                if first == "new":
                    got = r
                else:
                    ref = r
            if got != ref or (obs.up_eta_a, obs.up_eta_b) != (got["up_eta_a"], got["up_eta_b"]):
                raise SystemExit(f"step {obs.t}: the two differ: {got} != {ref}")
            vehicles += sum(got["up_eta_a"]) + sum(got["up_eta_b"])
    n = len(new_us)
    print(
        f"scenario {sc.section}, upstream {sc.road.upstream_m:g} m, {n} steps, "
        f"{vehicles / n:.0f} vehicles binned per step; equal at every step"
    )
    for name, xs in (("previous (getDrivingDistance)", old_us), ("this (lane position)", new_us)):
        print(f"{name:30s} median {statistics.median(xs):8.1f} µs/step, mean {sum(xs) / n:8.1f}")
    print(
        f"ratio this / previous: median {statistics.median(new_us) / statistics.median(old_us):.3f}"
        f", sums {sum(new_us) / sum(old_us):.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
