"""``hqm run`` against bare libsumo stepping of the same scenario, in the same command.

    .venv/bin/python benchmarks/bench_run.py                 # 2 h stationary (target <= 1.3)
    .venv/bin/python benchmarks/bench_run.py --duration 900
    .venv/bin/python benchmarks/bench_run.py --unpaced   # + the run with --flow-window 0

With ``--unpaced`` each repeat also runs the whole job with the publisher not credit-paced
(``RunOptions.flow_window = 0``, what ``hqm run`` did before issue 16) and prints the
ratio paced / unpaced: what the flow control costs the main job.

The bare side builds the same net and routes and only calls ``simulationStep`` (see
bench_publisher.py); the run side is the whole main job (publisher + twin + recorder + .rrd
viewer, every message through zenoh, summary.json from the read-back recording).

It also prints the run's phases from its summary's ``timeline_s`` (start-up until the
publisher's first put, stepping, the tail from the last put until summary.json is written).

Besides wall time it prints CPU seconds, which a shared machine disturbs far less: the bare
side's, and the run's publisher subprocess (SUMO, counting, encoding, puts: the critical
path) and this process (twin, recorder, viewer, read-back) apart, from ``getrusage``.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from bench_publisher import bare
from hqm_twin.bus.flow import DEFAULT_WINDOW
from hqm_twin.bus.session import BusOptions, free_port
from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.run import RunOptions, run


def _cpu(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument(
        "--upstream", type=float, default=None, help="road.upstream_m [m] (default: the file's)"
    )
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--no-rrd", action="store_true")
    p.add_argument("--unpaced", action="store_true", help="also run with --flow-window 0")
    a = p.parse_args()
    sc = load_scenario(a.scenario).with_overrides(upstream_m=a.upstream)
    if a.duration:
        sc = sc.with_overrides(duration_s=a.duration)
    bares: list[float] = []
    bare_cpu: list[float] = []
    pub_cpu: list[float] = []
    main_cpu: list[float] = []
    runs: dict[int, list[float]] = {DEFAULT_WINDOW: [], 0: []}
    phases: dict[str, list[float]] = {"start": [], "stepping": [], "tail": []}
    windows = (DEFAULT_WINDOW, 0) if a.unpaced else (DEFAULT_WINDOW,)
    for i in range(a.repeat):
        b0 = bare(sc)
        bares.append(b0["wall"])
        bare_cpu.append(b0["cpu"])
        for w in windows if i % 2 == 0 else windows[::-1]:  # alternate the order
            c0, k0 = _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN)
            with tempfile.TemporaryDirectory() as d:
                s = run(
                    RunOptions(
                        scenario=a.scenario,
                        duration_s=sc.duration_s,
                        upstream_m=a.upstream,
                        out=Path(d),
                        rrd=not a.no_rrd,
                        progress=False,
                        bus=BusOptions(listen=(f"tcp/127.0.0.1:{free_port()}",)),
                        flow_window=w,
                    )
                )
            runs[w].append(s["wall_s"])
            if w == DEFAULT_WINDOW:
                tl = s["timeline_s"]  # s since run() started
                phases["start"].append(tl["publisher.consumers"])
                phases["stepping"].append(tl["publisher.last_put"] - tl["publisher.consumers"])
                phases["tail"].append(s["wall_s"] - tl["publisher.last_put"])
                main_cpu.append(_cpu(resource.RUSAGE_SELF) - c0)
                pub_cpu.append(_cpu(resource.RUSAGE_CHILDREN) - k0)
            assert all(s["checks"].values()), s["checks"]
            assert s["publisher"]["flow"]["paced"] == (w > 0), s["publisher"]["flow"]
    b, r = statistics.median(bares), statistics.median(runs[DEFAULT_WINDOW])
    print(
        f"scenario {sc.name}, {sc.duration_s:.0f} s simulated, upstream "
        f"{sc.road.upstream_m:g} m, {a.repeat} repeat(s)"
    )
    print(f"bare libsumo stepping : {b:8.2f} s")
    print(f"hqm run (whole job)   : {r:8.2f} s   (credit-paced, window {DEFAULT_WINDOW})")
    print(f"ratio run / bare      : {r / b:8.3f}   (target <= 1.3)")
    print(
        f"walls bare {', '.join(f'{x:.2f}' for x in bares)}; "
        f"run {', '.join(f'{x:.2f}' for x in runs[DEFAULT_WINDOW])}; "
        f"best/best {min(runs[DEFAULT_WINDOW]) / min(bares):.3f}"
    )
    bc, pc, mc = (statistics.median(x) for x in (bare_cpu, pub_cpu, main_cpu))
    print(
        f"cpu s: bare {bc:.2f}; run: publisher {pc:.2f} (ratio {pc / bc:.3f}), "
        f"this process (twin, recorder, viewer, read-back) {mc:.2f}"
    )
    st, sp, ta = (statistics.median(phases[k]) for k in ("start", "stepping", "tail"))
    print(
        f"run phases (medians): start-up {st:.2f} s (spawn, imports, session, SUMO start, "
        f"until the first put), stepping {sp:.2f} s, tail {ta:.2f} s (last put to "
        f"summary.json); bare {b:.2f} s is start-up + stepping on its side"
    )
    if a.unpaced:
        u = statistics.median(runs[0])
        print(f"hqm run, unpaced      : {u:8.2f} s   (--flow-window 0)")
        print(f"ratio paced / unpaced : {r / u:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
