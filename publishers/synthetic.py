"""A synthetic corridor: N sections streamed at once from the HQM itself (``hqm publish
--synthetic N``), for load tests and demos of many sections on one bus.

Each section ``syn-0000 … syn-(N−1)`` gets its own θ (T 25–45 s, ρ 0.6–1, F 3500–4500 veh/h,
γ 2–3.5) and demand (non-CAVs 2500–3500 veh/h Poisson, CAV platoons of ``l`` vehicles, 10
unless ``make_corridor(l=…)`` says otherwise, at 800–1400 veh/h), all drawn from the seed;
m and n come from the HQM (work-conserving rule) with ±1 vehicle of rounding noise on m.
The obs are ordinary obs messages — the twin cannot tell them from SUMO's.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from hqm_twin.bus import session as bus
from hqm_twin.bus.flow import DEFAULT_WINDOW, CreditGate
from hqm_twin.publishers.scenario import check_realtime, check_top
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.hqm import Theta, simulate
from hqm_twin.twin.messages import Obs, key_of


@dataclass(frozen=True)
class SectionSeries:
    name: str
    theta: Theta
    a: np.ndarray  # int16
    b: np.ndarray
    m: np.ndarray
    n: np.ndarray
    L_m: float
    l: int = 10  # platoon size [veh]: b and n are whole platoons of l

    def obs(self, t: int, run_id: str, *, seq: int | None = None) -> Obs:
        """The obs of step t (seq = t unless given)."""
        return Obs(
            run_id=run_id,
            section=self.name,
            seq=t if seq is None else seq,
            t=t,
            dt_s=1.0,
            a=int(self.a[t]),
            b=int(self.b[t]),
            m=int(self.m[t]),
            n=int(self.n[t]),
            l=self.l,
            v_free_kmh=100.0,
            L_m=self.L_m,
        )


def make_corridor(n_sections: int, steps: int, seed: int, *, l: int = 10) -> list[SectionSeries]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_sections):
        th = Theta(
            float(rng.integers(25, 46)),
            float(rng.uniform(0.6, 1.0)),
            float(rng.uniform(3500, 4500)),
            float(rng.uniform(2.0, 3.5)),
        )
        a = rng.poisson(rng.uniform(2500, 3500) / 3600.0, steps)
        b = (rng.random(steps) < rng.uniform(800, 1400) / 3600.0 / l).astype(np.int64) * l
        mh, nh = simulate(th, a, b, l=l, rule="work_conserving")
        m = np.maximum(0, np.rint(mh + rng.integers(-1, 2, steps))).astype(np.int32)
        out.append(
            SectionSeries(
                f"syn-{i:04d}",
                th,
                a.astype(np.int32),
                b.astype(np.int32),
                m,
                np.rint(nh).astype(np.int32),
                th.T_s * 100.0 / 3.6,
                l,
            )
        )
    return out


def publish_corridor(
    session: Any,
    corridor: list[SectionSeries],
    *,
    run_id: str,
    realtime: float | None = None,
    stop_event: threading.Event | None = None,
    wait_subscribers_s: float = 5.0,
    progress: bool = False,
    window: int = DEFAULT_WINDOW,
) -> dict[str, Any]:
    """Publish every section's obs, step by step; ``realtime`` paces steps at 1/FACTOR s."""
    import zenoh

    pubs = [
        session.declare_publisher(
            key_of(s.name, "obs"),
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for s in corridor
    ]
    matched = bus.wait_matching(pubs[-1], wait_subscribers_s) if pubs else False
    # at full speed: paced by the slowest consumer's acks (bus/flow.py), never ahead of it by
    # more than its window; at a real-time factor the pace is the clock's
    gate = CreditGate(session, window=window) if not realtime and window > 0 else None
    if gate is not None and matched:
        gate.wait_consumers(min(1.0, wait_subscribers_s))
    steps = len(corridor[0].a) if corridor else 0
    t0 = time.perf_counter()
    lag_max = 0.0
    sent = 0
    t = 0
    for t in range(steps):
        if stop_event is not None and stop_event.is_set():
            break
        if realtime:
            due = t / realtime
            lag = due - (time.perf_counter() - t0)
            if lag > 0:
                time.sleep(lag)
            else:
                lag_max = max(lag_max, -lag)
        for s, pub in zip(corridor, pubs, strict=True):
            if gate is not None:
                gate.acquire()
            pub.put(s.obs(t, run_id).encode())
            sent += 1
        if progress and t % 60 == 0:
            print(f"  t={t}  sent {sent}", flush=True)
    flow: dict[str, Any] = {"paced": False}
    if gate is not None:
        gate.drain(timeout_s=60.0)  # every consumer has taken all of it (bounded)
        flow = gate.summary()
        gate.close()
    for p in pubs:
        p.undeclare()
    return {
        "sections": len(corridor),
        "steps": t + 1 if steps else 0,
        "messages": sent,
        "wall_s": time.perf_counter() - t0,
        "max_lag_s": lag_max,
        "flow": flow,
    }


def main(args: argparse.Namespace) -> int:
    n = int(args.synthetic)
    if n < 1:
        raise UsageError("--synthetic needs N >= 1")
    duration = getattr(args, "duration", None)
    duration = 600.0 if duration is None else check_top("duration_s", duration, 1.0)
    seed = getattr(args, "seed", None)
    seed = 1 if seed is None else check_top("seed", seed, 1.0)
    check_realtime(getattr(args, "realtime", None))
    run_id = getattr(args, "run_id", None) or f"synthetic-s{seed}-{os.urandom(3).hex()}"
    t0 = time.perf_counter()
    corridor = make_corridor(n, round(duration), seed)
    print(
        f"hqm publish: synthetic corridor of {n} sections × {round(duration)} steps "
        f"generated in {time.perf_counter() - t0:.1f} s"
    )
    stop = threading.Event()
    with bus.open_session(bus.options_from_args(args)) as session:
        try:
            s = publish_corridor(
                session,
                corridor,
                run_id=run_id,
                realtime=getattr(args, "realtime", None),
                stop_event=stop,
                progress=True,
                window=getattr(args, "flow_window", DEFAULT_WINDOW),
            )
        except KeyboardInterrupt:
            stop.set()
            return 130
        bus.linger()
    print(
        f"hqm publish: {s['messages']} obs for {s['sections']} sections over {s['steps']} "
        f"steps in {s['wall_s']:.1f} s (max lag behind the pace {s['max_lag_s']:.3f} s)"
    )
    return flow_verdict(s["flow"])


def flow_verdict(flow: dict[str, Any]) -> int:
    """Print the flow-control figures; 1 when a consumer dropped, went away or lagged."""
    if not flow.get("paced"):
        return 0
    print(
        f"hqm publish: paced by {flow['consumers']} consumers (window {flow['window']}, "
        f"waited {flow['waits']} times); still outstanding {flow['outstanding']}, "
        f"consumers lost {flow['consumers_lost']}, dropped by consumers "
        f"{flow['consumer_dropped']}"
    )
    bad = flow["outstanding"] > 0 or flow["consumers_lost"] or flow["consumer_dropped"]
    if bad:
        print("hqm publish: not everything was delivered (see above)", file=sys.stderr)
    return 1 if bad else 0
