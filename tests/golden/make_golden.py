"""Regenerate the golden recording and the dump of its twin outputs.

    .venv/bin/python tests/golden/make_golden.py

Runs ``hqm run --scenario stationary --upstream 1500 --duration 180 --seed 1`` (the 1.5-km
road of the first builds, not today's default) into this folder (run.mcap, summary.json; no
.rrd), then writes twin_outputs.jsonl: every pred/params/policy payload of
the recording, one JSON line each: {"topic", "index", "payload"}. Only regenerate when the
model or trainer code changes on purpose — the golden exists to catch unintended changes.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from hqm_twin.replay.reader import open_recording
from hqm_twin.run import RunOptions, run

HERE = Path(__file__).parent


def dump_outputs(mcap: Path) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    counts: dict[str, int] = {}
    for m in open_recording(mcap).messages():
        if m.kind in ("pred", "params", "policy"):
            i = counts.get(m.topic, 0)
            counts[m.topic] = i + 1
            out.append({"topic": m.topic, "index": i, "payload": m.data.decode()})
    return out


def main() -> None:
    tmp = HERE / "_tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    run(
        RunOptions(
            scenario="stationary",
            upstream_m=1500,  # the 1.5-km road the golden obs were made on
            duration_s=180,
            seed=1,
            out=tmp,
            rrd=False,
            progress=False,
        )
    )
    shutil.move(tmp / "run.mcap", HERE / "run.mcap")
    shutil.move(tmp / "summary.json", HERE / "summary.json")
    shutil.rmtree(tmp)
    lines = dump_outputs(HERE / "run.mcap")
    (HERE / "twin_outputs.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    print(f"golden: {len(lines)} twin outputs")


if __name__ == "__main__":
    main()
