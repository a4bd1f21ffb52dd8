"""Overload that degrades: the live twin offered 2x and 5x what it sustains, on real zenoh with
``hqm record`` recording everything (benchmarks/bench_twin.py's ``sections`` machinery: one
``hqm twin`` subprocess pinned to one core, the recorder and the synthetic publisher on the
other).

    .venv/bin/python benchmarks/bench_overload.py                     # small scale
    .venv/bin/python benchmarks/bench_overload.py --sections 1000 --rate 1 --duration 120

0. **CPU per obs by level**, in this process (``TwinCore.handle_batch``, past the first 500
   steps of 40 sections, snapshots every 60 s): what each level saves, as a ratio to level 0.
1. **Capacity**: the corridor at full speed (paced only by the flow window) into a twin that
   never sheds (``--shed-lag off``): obs/s from the first put to the last pred recorded.
2. **2x, 5x**: ``--sections`` sections at ``--rate`` steps per second each, the rate chosen
   so that sections × rate is 2x, then 5x the capacity (``--rate`` given: the sections are
   chosen instead), the twin at its default shed bounds (README, "Overload that degrades").
   For each: lag from a step's due time to the recorder's receipt of its last pred (p50, p99,
   max), obs and preds in the recording (every obs answered: preds == obs), the twin's obs per
   shed level and its largest lag (its last ``status.load``), and ``hqm replay run.mcap
   --verify`` of the recording.

At small scale the sections step faster than 1 Hz (a few hundred sections instead of
thousands, so that memory stays small): the twin's work per obs is the same.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bench_twin import sections
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from hqm_twin.twin.trainer import SHED_LEVELS


def cpu_per_level(n: int = 40, warm: int = 500, steps: int = 200) -> dict[int, float]:
    """CPU µs per obs at each shed level, past a warm-up of ``warm`` steps at level 0."""
    cor = make_corridor(n, warm + steps, seed=11)
    s = [(key_of(c.name, "obs"), c.obs(t, "r").encode()) for t in range(warm + steps) for c in cor]
    out = {}
    for level in SHED_LEVELS:
        core = TwinCore(TwinConfig(snapshot_s=60.0))
        core.handle_batch(s[: n * warm])
        t0 = time.process_time()
        core.handle_batch(s[n * warm :], level)
        out[level] = (time.process_time() - t0) / (n * steps) * 1e6
    return out


def _line(name: str, r: dict, offered: float, capacity: float) -> str:
    load = next(iter(r["load"].values()), {})
    shed = load.get("shed", {})
    n = max(1, sum(shed.values()))
    per = ", ".join(f"{k}: {100 * v / n:.0f} %" for k, v in sorted(shed.items()))
    lag = (
        f"lag p50 {r['lag_p50_s']:.2f} s, p99 {r['lag_p99_s']:.2f} s, max {r['lag_max_s']:.2f} s"
        if r.get("lag_p99_s") is not None
        else "lag: no step fully answered"
    )
    v = r.get("verify", {})
    return (
        f"{name}: offered {offered:.0f} obs/s = {offered / capacity:.2f} x capacity; {lag}; "
        f"obs {r['obs']}, preds {r['preds']} (answered {r['preds'] / max(1, r['obs']):.4f}), "
        f"lost {r['lost']}; twin lag max {load.get('lag_max_s', float('nan')):.2f} s, backlog "
        f"max {load.get('backlog_max', '?')}; obs per shed level {per}; "
        f"recorder rc {r.get('recorder_rc')} (1: the recording itself lost samples); "
        f"verify rc {v.get('rc')} ({v.get('line', '')})"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sections", type=int, default=200, help="sections of the overload runs")
    p.add_argument(
        "--rate", type=float, default=None, help="steps/s per section (then --sections follows)"
    )
    p.add_argument("--duration", type=int, default=30, help="seconds of each overload run")
    p.add_argument("--capacity-sections", type=int, default=100)
    p.add_argument("--capacity-steps", type=int, default=120)
    p.add_argument("--factors", default="2,5")
    p.add_argument("--json", default=None, help="write every figure to this file")
    a = p.parse_args()
    cpu = cpu_per_level()
    print(
        "CPU per obs by shed level (in process): "
        + ", ".join(f"{k}: {v:.0f} µs ({v / cpu[0]:.2f})" for k, v in cpu.items()),
        flush=True,
    )
    cap = sections(
        a.capacity_sections, a.capacity_steps, None, "cap", twin_args=("--shed-lag", "off")
    )
    # the steady rate: the steps after the first quarter (start-up and compilation excluded)
    done = cap["step_done_s"]
    k = len(done) // 4
    n_cap = a.capacity_sections * (len(done) - k)
    capacity = n_cap / (done[-1] - done[k - 1])
    print(
        f"capacity (level 0, --shed-lag off): {n_cap} obs (steps {k}..{len(done) - 1}) in "
        f"{done[-1] - done[k - 1]:.2f} s = {capacity:.0f} obs/s (lost {cap['lost']}; whole "
        f"run with start-up {a.capacity_sections * len(done) / cap['wall_s']:.0f} obs/s)",
        flush=True,
    )
    out: dict = {
        "cpu_us_per_obs": cpu,
        "capacity_obs_per_s": capacity,
        "capacity_run": cap,
        "runs": {},
    }
    for f in (float(x) for x in a.factors.split(",")):
        offered = f * capacity
        if a.rate is not None:
            rate, n = a.rate, max(1, round(offered / a.rate))
        else:
            n, rate = a.sections, offered / a.sections
        steps = max(10, round(a.duration * rate))
        r = sections(n, steps, rate, f"x{f:g}", verify=True)
        out["runs"][f"{f:g}x"] = {"sections": n, "rate": rate, **r}
        print(_line(f"{f:g}x ({n} sections at {rate:.2f} Hz)", r, n * rate, capacity), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
