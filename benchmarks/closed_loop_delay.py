"""Closed loop vs no control: mean trip delay of all vehicles, from SUMO's tripinfo.

    python benchmarks/closed_loop_delay.py --free RUN1 RUN2 .. --loop RUN1 RUN2 ..

RUNs are ``hqm run --tripinfo`` folders of the same seeds, in the same order. Trip delay =
timeLoss + departDelay of every vehicle in tripinfo.xml (the vehicles that arrived before the
end). Per seed: both means and the relative difference; paired: the mean difference and its
95 % t-interval over seeds. For the closed loop also the twin's decisions (policy messages of
run.mcap): the share of steps per decision code and the applied headways.
"""

from __future__ import annotations

import argparse
import math
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import decode
from scipy import stats


def trip_delay(run: Path) -> tuple[float, int]:
    d = []
    for _e, el in ET.iterparse(run / "tripinfo.xml"):
        if el.tag == "tripinfo":
            d.append(float(el.get("timeLoss")) + float(el.get("departDelay")))
        el.clear()
    return float(np.mean(d)), len(d)


def decisions(run: Path) -> tuple[Counter, float, float]:
    rec = open_recording(run / "run.mcap")
    codes: Counter = Counter()
    applied = []
    for m in rec.messages():
        if m.kind == "policy":
            p = decode(m.data)
            codes[p.decision or "v1"] += 1
            applied.append(p.applied_s if p.applied_s is not None else p.delta_star_s or 0.0)
    a = np.asarray(applied)
    return codes, float((a > 0).mean()) if len(a) else math.nan, float(a.max()) if len(a) else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--free", nargs="+", type=Path, required=True)
    ap.add_argument("--loop", nargs="+", type=Path, required=True)
    a = ap.parse_args()
    assert len(a.free) == len(a.loop)
    diffs = []
    print("| seed | no control [s] | closed loop [s] | Δ [%] | trips | applied > 0 | decisions |")
    print("|---|---|---|---|---|---|---|")
    for f, lp in zip(a.free, a.loop, strict=True):
        df, nf = trip_delay(f)
        dl, nl = trip_delay(lp)
        codes, share, _mx = decisions(lp)
        tot = sum(codes.values())
        dec = ", ".join(f"{k} {v / tot:.1%}" for k, v in codes.most_common())
        diffs.append(dl - df)
        print(
            f"| {f.name} | {df:.2f} | {dl:.2f} | {100 * (dl - df) / df:+.2f} | {nf} / {nl} "
            f"| {share:.1%} | {dec} |"
        )
    d = np.asarray(diffs)
    h = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else 0
    print(f"\npaired difference (loop - free): {d.mean():+.3f} ± {h:.3f} s (95 %, n={len(d)})")


if __name__ == "__main__":
    main()
