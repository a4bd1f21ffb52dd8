"""Bounded state under junk: 100,000 distinct sections into one ``hqm twin`` process.

A real ``hqm twin`` (its own process, private loopback port) gets one valid obs for each of
N distinct junk sections, in batches (each batch waits until the twin's status has counted
it: a credit window, so the twin's inbox never overflows). The twin's RSS is sampled after
each batch. Two configurations: the cap alone (``--max-sections``: the rest are refused), and
the cap with idle retirement (``--idle-rounds 2``: sections churn through the cap).

    .venv/bin/python benchmarks/bench_junk.py [--n 100000] [--cap 1000]

Prints RSS at 10 %, 50 % and 100 % of N, and the ratio last/first-after-cap (flat = ~1.0).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace

import psutil
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.messages import decode


def run(n: int, cap: int, idle: int, batch: int = 5000) -> dict:
    port = bus.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    twin = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hqm_twin.cli",
            "twin",
            "--listen",
            ep,
            "--max-sections",
            str(cap),
            "--idle-rounds",
            str(idle),
            "--status-interval",
            "0.2",
        ],
        stdout=subprocess.DEVNULL,
        env={**os.environ, "CI": "1"},
    )
    proc = psutil.Process(twin.pid)
    last = {"received": -1, "sections": 0, "rejected": {}, "events": {}}
    cv = threading.Condition()

    def on_status(s: zenoh.Sample) -> None:
        st = decode(s.payload.to_bytes())
        with cv:
            last.update(
                received=st.received, sections=st.sections, rejected=st.rejected, events=st.events
            )
            cv.notify_all()

    base = make_corridor(1, 1, seed=1)[0].obs(0, "j")
    samples = []
    try:
        with bus.open_session(bus.BusOptions(connect=(ep,))) as s:
            s.declare_subscriber("hqm/_twin/status", on_status)
            with cv:
                if not cv.wait_for(lambda: last["received"] >= 0, 60):
                    raise RuntimeError("the twin did not come up")
            sent = 0
            t0 = time.perf_counter()
            while sent < n:
                for i in range(sent, min(n, sent + batch)):
                    o = replace(base, section=f"junk{i}", run_id=f"j{i}")
                    s.put(o.key(), o.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
                sent = min(n, sent + batch)
                with cv:
                    if not cv.wait_for(lambda s=sent: last["received"] >= s, 600):
                        raise RuntimeError(f"the twin stalled at {last['received']} of {sent}")
                samples.append((sent, proc.memory_info().rss, last["sections"]))
            wall = time.perf_counter() - t0
            final = dict(last)
    finally:
        twin.terminate()
        twin.wait(30)
    return {"samples": samples, "wall_s": wall, "final": final, "exit": twin.returncode}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--cap", type=int, default=1000)
    a = ap.parse_args()
    for label, idle in (("cap only", 0), ("cap + idle retirement (2 rounds)", 2)):
        r = run(a.n, a.cap, idle)
        s = r["samples"]
        pick = [s[max(0, round(len(s) * f) - 1)] for f in (0.1, 0.5, 1.0)]
        print(f"{label}: {a.n} junk sections, cap {a.cap}, {r['wall_s']:.1f} s")
        for sent, rss, secs in pick:
            print(f"  after {sent:>7}: RSS {rss / 1e6:7.1f} MB, sections served {secs}")
        first = pick[0][1]
        print(f"  RSS ratio last/at-10%: {pick[-1][1] / first:.3f}")
        f = r["final"]
        print(f"  status: rejected {f['rejected']}, events {f['events']}")


if __name__ == "__main__":
    main()
