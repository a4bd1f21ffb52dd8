"""The mechanism from SUMO's own outputs: discharge over the lane drop, per minute.

    nice python benchmarks/mechanism.py --scenario stationary --seed 1 --out /tmp/mech

One run of the testbed (Δ = 0) with an instantInductionLoop 1 m into each bottleneck lane
(``bn_i``) and SUMO's tripinfo. A platoon *arrives* at the lane drop at the first 'enter'
of any of its members on those loops. Per whole minute after a 5-min warm-up: discharge (all
vehicles entering bn, veh/h) and the mean trip delay (tripinfo timeLoss + departDelay) of the
humans that crossed in that minute. Minute classes: *clustered* = it holds the arrival of a
platoon whose predecessor arrived <= 10 s before; *none* = no platoon arrival; *single* = the
rest. Mean ± 95 % t-interval over the minutes of each class.
"""

from __future__ import annotations

import argparse
import json
import math
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

import numpy as np
from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import Testbed
from scipy import stats


def ci(x: list[float]) -> tuple[float, float, int]:
    a = np.asarray([v for v in x if math.isfinite(v)], float)
    if len(a) < 2:
        return (float(a.mean()) if len(a) else math.nan), math.nan, len(a)
    h = stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a))
    return float(a.mean()), float(h), len(a)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="stationary")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m [m] (default: the scenario's)",
    )
    ap.add_argument("--out", required=True)
    ap.add_argument("--cluster-s", type=float, default=10.0)
    ap.add_argument("--warm-s", type=float, default=300.0)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(a.scenario).with_overrides(
        seed=a.seed, duration_s=a.duration, upstream_m=a.upstream
    )
    e1 = out / "e1i.xml"
    add = out / "det.add.xml"
    add.write_text(
        "<additional>\n"
        + "".join(
            f'  <instantInductionLoop id="bn_{i}" lane="bn_{i}" pos="1" file="{e1}"/>\n'
            for i in range(sc.road.lanes_down)
        )
        + "</additional>\n"
    )
    trip = out / "tripinfo.xml"
    with Testbed(sc, additional_files=[add], sumo_args=["--tripinfo-output", str(trip)]) as tb:
        for _ in tb:
            pass
        s = tb.summary()
    enters: list[tuple[float, str]] = []
    for _e, el in ET.iterparse(e1):
        if el.tag == "instantOut" and el.get("state") == "enter":
            enters.append((float(el.get("time")), el.get("vehID")))
        el.clear()
    first: dict[int, float] = {}
    for t, v in enters:
        if v[0] == "p":
            first.setdefault(int(v[1:].split(".")[0]), t)
    arr = sorted(first.values())
    before = {t: (t - arr[i - 1] if i else math.inf) for i, t in enumerate(arr)}
    loss: dict[str, float] = {}
    for _e, el in ET.iterparse(trip):
        if el.tag == "tripinfo":
            loss[el.get("id")] = float(el.get("timeLoss")) + float(el.get("departDelay"))
        el.clear()
    cnt: dict[int, int] = defaultdict(int)
    hl: dict[int, list[float]] = defaultdict(list)
    for t, v in enters:
        cnt[int(t // 60)] += 1
        if v[0] == "h" and v in loss:
            hl[int(t // 60)].append(loss[v])
    rows = []
    for m in range(int(a.warm_s // 60), int(sc.duration_s // 60)):
        at = [t for t in arr if m * 60 <= t < (m + 1) * 60]
        cls = (
            "clustered"
            if any(before[t] <= a.cluster_s for t in at)
            else ("none" if not at else "single")
        )
        rows.append(
            {
                "min": m,
                "cls": cls,
                "veh_per_h": cnt[m] * 60,
                "hdelay": float(np.mean(hl[m])) if hl[m] else math.nan,
            }
        )
    res: dict[str, object] = {
        "scenario": sc.section,
        "seed": sc.seed,
        "duration_s": sc.duration_s,
        "collisions": s["collisions"],
        "teleports": s["teleports"],
    }
    for cls in ("clustered", "single", "none"):
        r = [w for w in rows if w["cls"] == cls]
        q, qh, n = ci([w["veh_per_h"] for w in r])
        d, dh, _ = ci([w["hdelay"] for w in r])
        res[cls] = {"minutes": n, "discharge_veh_per_h": [q, qh], "human_delay_s": [d, dh]}
        print(
            f"{cls:9s} {n:4d} min  discharge {q:6.0f} ± {qh:4.0f} veh/h  "
            f"human delay {d:5.1f} ± {dh:4.1f} s"
        )
    (out / "mechanism.json").write_text(json.dumps({"summary": res, "minutes": rows}, indent=1))
    print(json.dumps({k: res[k] for k in ("collisions", "teleports")}))


if __name__ == "__main__":
    main()
