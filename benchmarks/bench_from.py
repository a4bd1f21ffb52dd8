"""``hqm replay --verify --from T``: verifying the last 10 minutes of a 24-h recording against
verifying the whole file, as a ratio in one command.

    .venv/bin/python benchmarks/bench_from.py                      # makes a 24-h recording first
    .venv/bin/python benchmarks/bench_from.py --mcap FILE.mcap --last 600

The recording is what ``hqm run`` writes for the synthetic corridor (obs, pred, params, policy,
state every 60 s, 1 s of log time per step, so the writer closes a chunk about every second).
Target: the ratio is at most 2 %.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import verify, verify_from
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of


def make(path: Path, steps: int, sections: int) -> float:
    t0 = time.perf_counter()
    cfg = TwinConfig()
    cor = make_corridor(sections, steps, 9)
    core = TwinCore(cfg)
    meta = {"hqm.twin": {"config": json.dumps(cfg.to_dict(), sort_keys=True), "seed": "1"}}
    with McapRecorder(path, metadata=meta) as w:
        for t in range(steps):
            ns = (t + 1) * 1_000_000_000
            for i, s in enumerate(cor):
                k, p = key_of(s.name, "obs"), s.obs(t, "bench").encode()
                w.write(k, p, ns + i, ns + i)
                for ko, po in core.handle(k, p):
                    w.write(ko, po, ns + 1000, ns + 1000)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mcap", default=None)
    ap.add_argument("--steps", type=int, default=86_400)
    ap.add_argument("--sections", type=int, default=1)
    ap.add_argument("--last", type=int, default=600, help="verify the last S steps")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = Path(a.mcap) if a.mcap else Path(d) / "day.mcap"
        made = None if a.mcap else make(path, a.steps, a.sections)
        rec = open_recording(path)  # also compiles/loads the jitted code once, for both runs
        warm = TwinCore(TwinConfig())
        s0 = make_corridor(1, 80, 1)[0]
        for t in range(80):
            warm.handle(key_of(s0.name, "obs"), s0.obs(t, "warm").encode())
        last_t = rec.recovery.last_t or 0
        T = max(0, last_t + 1 - a.last)
        part = verify_from(path, T)
        whole = verify(path)
        assert part.identical and whole.identical, "recording does not verify"
        assert part.plan is not None
        res = {
            "file_bytes": path.stat().st_size,
            "chunks": len(rec.chunk_offsets),
            "t_last": last_t,
            "from_T": T,
            "made_s": None if made is None else round(made, 1),
            "whole": {"wall_s": round(whole.wall_s, 3), "compared": whole.compared},
            "from": {
                "wall_s": round(part.wall_s, 3),
                "compared": part.compared,
                "chunks_read": part.plan.segments - part.plan.start,
                "probes": part.plan.probes,
                "plan": part.plan.describe(),
            },
            "ratio": round(part.wall_s / whole.wall_s, 5),
            "target": 0.02,
        }
    print(json.dumps(res, indent=1))
    return 0 if res["ratio"] <= 0.02 else 1


if __name__ == "__main__":
    raise SystemExit(main())
