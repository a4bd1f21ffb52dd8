"""Where the publisher's main thread goes per step: SUMO's stepping against our Python.

    .venv/bin/python benchmarks/profile_publisher.py --duration 900
    .venv/bin/python benchmarks/profile_publisher.py --duration 900 --upstream 9500

Runs :class:`~hqm_twin.publishers.testbed.Testbed` the way ``publish`` does (one ``step()``
and one ``obs.encode()`` per publish step, no zenoh) with ``time.perf_counter_ns`` buckets
(wall time, ~0.05 µs a reading on a quiet machine; the thread's CPU clock costs a system
call, too much per piece) around its pieces: SUMO's ``simulationStep`` (the sub-step call
bound in ``start()``), the roadside unit (``_up_eta``), the section count (``_count``), the
headway controller (``_regulate``), the obs encode, the per-sub-step lists and the step's
tail calls (pending insertions, halting, mean speed), and the rest of ``step()`` (its Python,
the Obs). The wrappers add ~0.1 µs a call. Printed: µs per publish step and the share of the
whole, and the main thread's CPU per step (its clock read only before and after the loop),
split by those shares. With ``--bare`` the same scenario is also stepped bare
(bench_publisher.py's ``bare``: ``simulationStep`` only), before and after, and its CPU per
step is printed next to SUMO's share inside the testbed (does SUMO itself step slower under
our calls?).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import Testbed

sys.path.insert(0, str(Path(__file__).parent))
from bench_publisher import bare

ns = time.perf_counter_ns


def _timed(buckets: dict[str, int], name: str, fn: Any) -> Any:
    def wrapper(*a: Any, **k: Any) -> Any:
        t0 = ns()
        try:
            return fn(*a, **k)
        finally:
            buckets[name] += ns() - t0

    return wrapper


SUB_CALLS = ("step", "getTime", "colliding", "teleports", "departed", "edge ids")
TAIL_CALLS = (
    ("simulation", "getPendingVehicles"),
    ("edge", "getLastStepHaltingNumber"),
    ("edge", "getLastStepMeanSpeed"),
)


def _untimed_ids(tb: Testbed, edge_ids: Any, fn: Any) -> Any:
    """``fn`` with the testbed's edge-list call unwrapped while it runs."""

    def wrapper(*a: Any, **k: Any) -> Any:
        timed = tb._sub_calls
        tb._sub_calls = (*timed[:5], edge_ids, *timed[6:])
        try:
            return fn(*a, **k)
        finally:
            tb._sub_calls = timed

    return wrapper


def profile(scenario: str, duration: float | None, upstream: float | None, with_bare: bool) -> None:
    sc = load_scenario(scenario).with_overrides(duration_s=duration, upstream_m=upstream)
    bare_s = [bare(sc)["main"]] if with_bare else []
    buckets: dict[str, int] = defaultdict(int)
    up_vehicles = 0
    with Testbed(sc) as tb:
        calls = list(tb._sub_calls)
        calls[0] = _timed(buckets, "SUMO simulationStep", calls[0])
        for i, name in enumerate(SUB_CALLS[1:5], 1):
            calls[i] = _timed(buckets, f"{name} (sub-step)", calls[i])
        # the edges' vehicle lists: step()'s per sub-step ones here (_up_eta's and _count's
        # are inside theirs: the wrapper is replaced while they run)
        edge_ids = calls[5]
        calls[5] = _timed(buckets, "edge ids (sub-step)", edge_ids)
        tb._sub_calls = tuple(calls)
        lib = tb._lib
        for mod, fn in TAIL_CALLS:
            domain = getattr(lib, mod)
            setattr(domain, fn, _timed(buckets, f"{fn} (tail)", getattr(domain, fn)))
        for name in ("_up_eta", "_count", "_regulate"):
            timed = _timed(buckets, name, getattr(tb, name))
            setattr(tb, name, _untimed_ids(tb, edge_ids, timed))
        ids = tb._sub_calls[5]
        t_all = 0
        cpu0 = time.thread_time()
        while not tb.done:
            t0 = ns()
            obs = tb.step()
            t1 = ns()
            obs.encode()
            t2 = ns()
            buckets["obs.encode"] += t2 - t1
            t_all += t2 - t0
            up_vehicles += sum(len(ids(e)) for e in tb._up_edges)
        steps = tb.t
        cpu_step_us = (time.thread_time() - cpu0) / steps * 1e6
    if with_bare:
        bare_s.append(bare(sc)["main"])
    ours = t_all - buckets["SUMO simulationStep"]
    buckets["rest (Python of step())"] = t_all - sum(buckets.values())
    print(
        f"scenario {sc.section}, upstream {sc.road.upstream_m:g} m, {steps} steps, "
        f"{up_vehicles / steps:.0f} vehicles upstream per step (mean)"
    )
    print(f"{'piece':32s} {'µs/step':>10s} {'share':>7s}")
    for name, v in sorted(buckets.items(), key=lambda kv: -kv[1]):
        print(f"{name:32s} {v / steps / 1e3:10.1f} {v / t_all:7.1%}")
    print(f"{'all (main thread)':32s} {t_all / steps / 1e3:10.1f} {1:7.1%}")
    print(f"{'ours (all - SUMO)':32s} {ours / steps / 1e3:10.1f} {ours / t_all:7.1%}")
    sumo_share = buckets["SUMO simulationStep"] / t_all
    print(
        f"main-thread cpu {cpu_step_us:.1f} µs/step (the buckets are wall time: on a loaded "
        f"machine read their shares); SUMO's share of it {sumo_share * cpu_step_us:.1f} µs, "
        f"ours {(1 - sumo_share) * cpu_step_us:.1f} µs"
    )
    if bare_s:
        b = min(bare_s) / steps * 1e6
        print(
            f"bare libsumo stepping, main-thread cpu: {b:.1f} µs/step (best of "
            f"{', '.join(f'{x / steps * 1e6:.1f}' for x in bare_s)}; start and close included); "
            f"SUMO in the testbed (its share of the cpu) / bare "
            f"{sumo_share * cpu_step_us / b:.3f}, "
            f"the testbed's main thread / bare {cpu_step_us / b:.3f}"
        )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=None, help="simulated s (default: file)")
    p.add_argument("--upstream", type=float, default=None, help="road.upstream_m [m]")
    p.add_argument("--bare", action="store_true", help="also step it bare, before and after")
    a = p.parse_args()
    profile(a.scenario, a.duration, a.upstream, a.bare)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
