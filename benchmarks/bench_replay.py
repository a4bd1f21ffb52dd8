"""``hqm replay --verify`` of a 2-hour recording: against the 7200 s it covers and against the
time the live run spent.

    .venv/bin/python benchmarks/bench_replay.py                    # makes a 2-h recording first
    .venv/bin/python benchmarks/bench_replay.py --mcap runs/stationary-s1/run.mcap

Target: verify >= 1000x real time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hqm_twin.bus.session import BusOptions, free_port
from hqm_twin.replay.verb import verify
from hqm_twin.run import RunOptions, run


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mcap", default=None)
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=7200.0)
    a = p.parse_args()
    live_wall = None
    with tempfile.TemporaryDirectory() as d:
        mcap = Path(a.mcap) if a.mcap else Path(d) / "run.mcap"
        if a.mcap is None:
            s = run(
                RunOptions(
                    scenario=a.scenario,
                    duration_s=a.duration,
                    out=Path(d),
                    rrd=False,
                    progress=False,
                    bus=BusOptions(listen=(f"tcp/127.0.0.1:{free_port()}",)),
                )
            )
            live_wall = s["wall_s"]
        else:
            sj = mcap.parent / "summary.json"
            if sj.exists():
                live_wall = json.loads(sj.read_text()).get("wall_s")
        t0 = time.perf_counter()
        r = verify(mcap)
        wall = time.perf_counter() - t0
        n_obs = max(r.replayed.values(), default=0)
    covered = n_obs  # 1-s steps
    print(f"verify: identical={r.identical}, {r.compared} messages, {n_obs} steps")
    print(f"verify wall time      : {wall:8.2f} s")
    print(f"real-time factor      : {covered / wall:8.0f} x   (target >= 1000 x)")
    if live_wall:
        print(
            f"live run wall time    : {live_wall:8.2f} s   (verify / live = {wall / live_wall:.3f})"
        )
    return 0 if r.identical else 1


if __name__ == "__main__":
    sys.exit(main())
