"""Steady-state cost of one obs through ``TwinCore.handle``, split into its parts.

    .venv/bin/python benchmarks/bench_step.py                       # 20 sections, t 500..1200
    .venv/bin/python benchmarks/bench_step.py --sections 50 --steps 1500
    .venv/bin/python benchmarks/bench_step.py --shed 1,2,3,4 --chunk 1000  # a busy machine

``bench_twin.py sections`` runs 120 s by default, when the J2 window (459 steps) is not yet
full and the per-obs cost is far below its steady value; this one measures past the window.
Reported (CPU time of this process, so a busy machine inflates it less than wall time): µs
per obs without snapshots and with ``snapshot_s`` = 60 (the default of ``hqm twin``), with
states written as before (schema 4, JSON numbers) and as now (schema 7, base64), the cost of
one snapshot at each (build and encode, and its size), µs per obs at each ``--shed`` level
(no snapshots, from the same warm state; as a ratio to level 0), the parts of the step (the search,
forecasts, the decision, encoding), and the sections one core could keep at 1 Hz from each
(10⁶ / µs per obs; the bus and the recorder come on top). The runs go interleaved (each
takes ``--block`` steps in turn), so their differences hold on a shared machine.
"""

from __future__ import annotations

import argparse
import math
import time

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of

CHUNK = 0  # --chunk


def payloads(corridor, t0: int, t1: int) -> list[tuple[str, bytes]]:
    return [
        (key_of(s.name, "obs"), s.obs(t, "r1").encode()) for t in range(t0, t1) for s in corridor
    ]


def per_obs(
    corridor, warm: int, steps: int, runs: list[tuple[float, int, int]], block: int
) -> tuple[list[float], list[TwinCore]]:
    """CPU µs per obs through ``TwinCore.handle`` of each run (``snapshot_s``, shed level,
    states' schema), each on its own core past ``warm`` steps at level 0. The runs go in
    lockstep, interleaved: each takes the next ``block`` obs in turn, so that a shared
    machine's load falls on all of them alike (run one after another, a load that changes
    within seconds moved their difference by tens of µs per obs)."""
    cores = []
    for snapshot_s, _, state_v in runs:
        core = TwinCore(TwinConfig(snapshot_s=snapshot_s))
        core.write_states_as(state_v)
        for k, p in payloads(corridor, 0, warm):
            core.handle(k, p)
        cores.append(core)
    msgs = payloads(corridor, warm, steps)
    took = [0.0] * len(runs)
    best = [math.inf] * len(runs)  # --chunk: the least µs per obs of a block
    for i in range(0, len(msgs), block):
        chunk = msgs[i : i + block]
        for j, (core, (_, shed, _)) in enumerate(zip(cores, runs, strict=True)):
            handle = core.handle
            c0 = time.process_time()
            for k, p in chunk:
                handle(k, p, shed)
            dt = time.process_time() - c0
            took[j] += dt
            best[j] = min(best[j], dt / len(chunk))
    us = [(b if CHUNK else t / len(msgs)) * 1e6 for t, b in zip(took, best, strict=True)]
    return us, cores


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", type=int, default=20)
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--warm", type=int, default=500, help="steps before timing (window: 459)")
    ap.add_argument(
        "--shed",
        default="4",
        help="shed levels also timed, comma-separated (no snapshots; '' for none)",
    )
    ap.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="report the least µs per obs over chunks of this many obs (0: the whole run)",
    )
    ap.add_argument(
        "--block",
        type=int,
        default=10,
        help="steps of all sections each run takes in its turn (without --chunk)",
    )
    a = ap.parse_args()
    global CHUNK
    CHUNK = a.chunk
    corridor = make_corridor(a.sections, a.steps, seed=11)
    levels = [int(x) for x in a.shed.split(",") if x.strip()]
    # no snapshots, 60-s snapshots with states as before (v4: JSON numbers) and as now (v7),
    # and each shed level without snapshots: interleaved, in blocks of --block steps
    runs = [(0.0, 0, 7), (60.0, 0, 4), (60.0, 0, 7)] + [(0.0, lv, 7) for lv in levels]
    block = a.chunk or a.block * a.sections
    us, cores = per_obs(corridor, a.warm, a.steps, runs, block)
    bare, snap4, snap = us[:3]
    core = cores[0]
    shed = dict(zip(levels, us[3:], strict=True))
    del cores
    st = next(iter(core.sections.values()))
    one: dict[int, tuple[float, float, int]] = {}
    for v in (4, 7, 4, 7):  # interleaved, the least of two
        core.write_states_as(v)
        c0 = time.process_time()
        for _ in range(10):
            m = core.snapshot(st)
        c1 = time.process_time()
        for _ in range(10):
            b = m.encode()
        c2 = time.process_time()
        build, enc = (c1 - c0) / 10 * 1e3, (c2 - c1) / 10 * 1e3
        if v in one:
            build, enc = min(build, one[v][0]), min(enc, one[v][1])
        one[v] = (build, enc, len(b))
    # the parts, on one section's trainer (its own copy of the state is not needed: timing)
    tr = st.trainer
    obs = corridor[0]
    t = tr.t
    c0 = time.process_time()
    n = 200
    for i in range(n):
        k = (t + 1 + i) % a.steps
        tr.update(float(obs.a[k]), int(obs.b[k]), float(obs.m[k]), float(obs.n[k]))
    upd = (time.process_time() - c0) / n * 1e6
    c0 = time.process_time()
    for _ in range(n):
        tr._forecasts(1.0, 0, 20.0)
    fc = (time.process_time() - c0) / n * 1e6
    print(f"{a.sections} sections, steps {a.warm}..{a.steps} (steady state, CPU time):")
    print(f"  per obs, no snapshots        : {bare:7.1f} us  -> {1e6 / bare:6.0f} sections/core")
    print(
        f"  per obs, snapshot_s = 60, v4 : {snap4:7.1f} us  -> {1e6 / snap4:6.0f} sections/core"
        "  (states as the schema-5 build wrote them)"
    )
    print(
        f"  per obs, snapshot_s = 60, v7 : {snap:7.1f} us  -> {1e6 / snap:6.0f} sections/core"
        f"  (snapshots' share of an obs {(snap - bare) / max(snap4 - bare, 1e-9):.2f} x v4's)"
    )
    for lv, us in shed.items():
        print(
            f"  per obs, shed level {lv}       : {us:7.1f} us  -> {1e6 / us:6.0f} sections/core, "
            f"{us / bare:.2f} x level 0"
        )
    for v, (build, enc, size) in sorted(one.items()):
        print(
            f"  one snapshot, state v{v}      : build {build:.2f} ms + encode {enc:.2f} ms,"
            f" {size} B"
        )
    (b4, e4, z4), (b7, e7, z7) = one[4], one[7]
    print(f"  one snapshot, v7 / v4        : time {(b7 + e7) / (b4 + e4):.3f}, size {z7 / z4:.3f}")
    print(f"  Trainer.update (search + fc) : {upd:7.1f} us   of which forecasts {fc:.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
