"""CPU cost of the model-based headway decision against the guarded one, in one command.

    .venv/bin/python benchmarks/bench_decision.py RUN.mcap [RUN.mcap ...]

The obs of each recording (e.g. an ``hqm run`` of 2 h) go through ``TwinCore.handle`` twice,
with ``decision = "guarded"`` and ``decision = "model"`` (13 candidate headways through the
learned HQM each step); the CPU time of this process per obs for both and their ratio, and the
cost of the model's part alone (``Trainer.headway_delays``) timed on the last trainer state.
Interleaved order (guarded, model, guarded, model) so that machine load falls on both alike.
"""

from __future__ import annotations

import argparse
import time

from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.policy import MODEL_DRAIN_S, MODEL_GRID_S


def obs_of(path: str) -> list[tuple[str, bytes]]:
    return [(m.topic, m.data) for m in open_recording(path).messages() if m.kind == "obs"]


def per_obs(msgs: list[tuple[str, bytes]], decision: str) -> tuple[float, TwinCore]:
    core = TwinCore(TwinConfig(decision=decision, close_loop=True))
    c0 = time.process_time()
    for k, p in msgs:
        core.handle(k, p)
    return (time.process_time() - c0) / len(msgs) * 1e6, core


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    args = ap.parse_args()
    per_obs(obs_of(args.runs[0])[:600], "model")  # compile the kernels first
    for path in args.runs:
        msgs = obs_of(path)
        g1, _ = per_obs(msgs, "guarded")
        m1, core = per_obs(msgs, "model")
        g2, _ = per_obs(msgs, "guarded")
        m2, _ = per_obs(msgs, "model")
        g, m = (g1 + g2) / 2, (m1 + m2) / 2
        tr = next(iter(core.sections.values())).trainer
        n = 200
        c0 = time.process_time()
        for _ in range(n):
            tr.headway_delays(MODEL_GRID_S, MODEL_DRAIN_S)
        part = (time.process_time() - c0) / n * 1e6
        print(
            f"{path}: {len(msgs)} obs; guarded {g:.0f} µs/obs, model {m:.0f} µs/obs "
            f"(ratio {m / g:.2f}); headway_delays alone {part:.0f} µs"
        )


if __name__ == "__main__":
    main()
