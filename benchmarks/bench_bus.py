"""The live twin's bus path: its CPU per obs over real zenoh minus the same obs in process.

    .venv/bin/python benchmarks/bench_bus.py --n 2000 --duration 60 --level 4
    .venv/bin/python benchmarks/bench_bus.py --n 2000 --duration 60 --level 4 --rounds 3 \\
        --base /path/to/main/.venv/bin/python          # A/B: main's twin against this one's

Each run is ``bench_twin.py sections`` (``hqm twin`` pinned to core 1, N synthetic sections at
1 Hz, ``hqm record`` recording everything) with the twin held at one shed level
(``--shed-lag``: every batch at ``--level``), so that its trainer does the same work on every
obs whatever the machine's load; the twin's CPU from step ``--warm`` on per pred of those
steps is the live figure. The in-process figure: the same obs (the same bytes, the same order)
through :meth:`TwinCore.handle` at the same level with ``hqm twin``'s config, CPU time of
this process over the same steps. Their difference is what the bus costs per obs (the
subscriber and its inbox, the three puts, acknowledgements, status). Every output of the
recording (pred, params, policy, state) is compared byte for byte with the in-process ones.
With ``--base`` the twins alternate between that interpreter (another checkout: its code)
and this one, ``--rounds`` times; medians are reported (the machine is shared).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench_twin import sections
from hqm_twin.bus.twin_service import add_arguments, config_from_args
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import TwinCore
from hqm_twin.twin.messages import key_of

OUTPUTS = ("pred", "params", "policy", "state")


def shed_lag_for(level: int) -> str:
    """``--shed-lag`` bounds that put every batch at ``level`` (its lag is always > 1 ns)."""
    if level == 0:
        return "off"
    return ",".join(["%ge-9" % (i + 1) for i in range(level)] + ["inf"] * (4 - level))


def twin_config():
    p = argparse.ArgumentParser()
    add_arguments(p)
    return config_from_args(p.parse_args([]))


def digests(outputs) -> dict[str, str]:
    """key -> sha256 of its payloads in order."""
    h: dict[str, hashlib._Hash] = {}
    for k, b in outputs:
        h.setdefault(k, hashlib.sha256()).update(len(b).to_bytes(4, "little") + b)
    return {k: v.hexdigest() for k, v in h.items()}


def in_process(n: int, duration: int, level: int, warm: int, label: str):
    """CPU µs per obs of TwinCore.handle over steps warm.. (the same obs as the live run), and
    the digests of its outputs."""
    corridor = make_corridor(n, duration, seed=11)
    core = TwinCore(twin_config())
    handle = core.handle
    run_id = f"load-{label}"
    keys = [key_of(s.name, "obs") for s in corridor]
    out: list[tuple[str, bytes]] = []
    cpu = 0.0
    for t in range(duration):
        msgs = [(k, s.obs(t, run_id).encode()) for k, s in zip(keys, corridor, strict=True)]
        c0 = time.process_time()
        res = [handle(k, p, level) for k, p in msgs]
        if t >= warm:
            cpu += time.process_time() - c0
        for r in res:
            out += r
    return cpu / (n * (duration - warm)) * 1e6, digests(out)


def recorded(path: Path) -> dict[str, str]:
    out = [(m.topic, m.data) for m in open_recording(path).messages() if m.kind in OUTPUTS]
    return digests(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--duration", type=int, default=60, help="steps (s at 1 Hz)")
    ap.add_argument("--level", type=int, default=4, choices=range(5))
    ap.add_argument("--warm", type=int, default=10, help="steps before the CPU is counted")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--base", default=None, metavar="PYTHON", help="the A/B's other twin")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    label = "bus"
    twins = [("this", None)] + ([("base", a.base)] if a.base else [])
    res: dict[str, list[dict]] = {name: [] for name, _ in twins}
    inproc: list[float] = []
    want = None
    with tempfile.TemporaryDirectory(prefix="hqm-bus-") as tmp:
        for r in range(a.rounds):
            order = twins if r % 2 == 0 else twins[::-1]
            for name, py in order:
                rec = Path(tmp) / f"{name}-{r}.mcap"
                fig = sections(
                    a.n,
                    a.duration,
                    1.0,
                    label,
                    twin_args=("--shed-lag", shed_lag_for(a.level)),
                    twin_python=py,
                    warm_s=a.warm,
                    keep=rec,
                )
                got = recorded(rec)
                rec.unlink()
                us, d = in_process(a.n, a.duration, a.level, a.warm, label)
                inproc.append(us)
                want = d
                same = got == want
                fig = {
                    "live_us": fig["twin_cpu_us_per_pred_warm"],
                    "inproc_us": round(us, 1),
                    "lost": fig["lost"],
                    "lag_p99_s": fig.get("lag_p99_s"),
                    "bytes_identical": same,
                    "levels": {k: v["shed"] for k, v in fig["load"].items()},
                }
                fig["bus_us"] = round(fig["live_us"] - us, 1) if fig["live_us"] else None
                res[name].append(fig)
                print(f"round {r} {name}: {json.dumps(fig)}", flush=True)
    print(f"{a.n} sections at 1 Hz, {a.duration} s, shed level {a.level}, CPU from step {a.warm}:")
    for name, _ in twins:
        rs = res[name]
        live = statistics.median(x["live_us"] for x in rs)
        bus_us = statistics.median(x["bus_us"] for x in rs)
        print(
            f"  {name:5s}: live {live:6.1f} us/obs, in process {statistics.median(inproc):6.1f},"
            f" bus path {bus_us:6.1f} us/obs (median of {len(rs)}); lost "
            f"{[x['lost'] for x in rs]}, bytes identical {[x['bytes_identical'] for x in rs]}"
        )
    if a.base:
        b = statistics.median(x["bus_us"] for x in res["base"])
        t = statistics.median(x["bus_us"] for x in res["this"])
        print(f"  bus path this / base: {t / b:.2f} ({t - b:+.1f} us/obs)")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "res": res, "inproc": inproc}))
    ok = all(x["bytes_identical"] for rs in res.values() for x in rs)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
