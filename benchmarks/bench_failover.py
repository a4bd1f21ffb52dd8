"""Shards with failover: three ``hqm twin --shard`` processes, a synthetic corridor in real time,
a recorder; one twin is killed with kill -9 at a random time. One command, real processes, real
zenoh on loopback:

    nice -n 10 .venv/bin/python benchmarks/bench_failover.py                # 3 x 300 sections
    nice -n 10 .venv/bin/python benchmarks/bench_failover.py --sections 60 --duration 120

Measured:

- **served again**: for every section the dead twin owned, the wall time from the kill until a
  pred answering an obs published after the kill arrives; the max over them (target <= 5 s);
- **byte for byte**: the recording's outputs against one uninterrupted twin re-run over the
  recorded obs (a fresh TwinCore, the config the twins ran with): outputs that differ, outputs
  published twice (duplicates, target 0), outputs never published (lost, target 0);
- the survivors' shard counters (takeovers, late and suppressed outputs, cold starts).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import decode

HQM = [sys.executable, "-m", "hqm_twin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", "CI": "1"}
OUTS = ("pred", "params", "policy", "control", "state")


def spawn(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*HQM, *args], stdout=log.open("w"), stderr=subprocess.STDOUT, env=ENV, text=True
    )


class Watch:
    """What the benchmark sees on the bus: obs and pred arrival times, the twins' status."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.obs_t = -1
        self.preds: list[tuple[float, str, int]] = []  # (wall, section, t)
        self.status: dict[str, dict] = {}
        self.subs = [
            session.declare_subscriber("hqm/*/obs", self._obs),
            session.declare_subscriber("hqm/*/pred", self._pred),
            session.declare_subscriber("hqm/*/status", self._status),
        ]

    def _obs(self, s) -> None:
        t = json.loads(s.payload.to_bytes())["t"]
        with self.lock:
            self.obs_t = max(self.obs_t, t)

    def _pred(self, s) -> None:
        d = json.loads(s.payload.to_bytes())
        with self.lock:
            self.preds.append((time.monotonic(), d["section"], d["t"]))

    def _status(self, s) -> None:
        d = json.loads(s.payload.to_bytes())
        with self.lock:
            self.status[d["section"]] = d

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def compare(mcap: Path, cfg: TwinConfig) -> dict:
    rec = open_recording(mcap)
    obs = [(m.topic, m.data) for m in rec.messages() if m.kind == "obs"]
    want: dict[str, list[bytes]] = {}
    core = TwinCore(cfg)
    for k, p in obs:
        for ko, po in core.handle(k, p):
            want.setdefault(ko, []).append(po)
    got: dict[str, dict[int, bytes]] = {}
    dups = differ_dup = 0
    for m in rec.messages():
        if m.kind in OUTS:
            seq = decode(m.data).seq
            old = got.setdefault(m.topic, {}).get(seq)
            if old is not None:
                dups += 1
                differ_dup += old != m.data
            got[m.topic][seq] = m.data
    lost = differ = 0
    for topic, payloads in want.items():
        g = got.get(topic, {})
        for i, p in enumerate(payloads):
            q = g.get(i)
            lost += q is None
            differ += q is not None and q != p
    extra = sum(len(g) for g in got.values()) - sum(len(w) for w in want.values()) + lost
    return {
        "obs": len(obs),
        "outputs_expected": sum(len(w) for w in want.values()),
        "differ": differ,
        "duplicates": dups,
        "duplicates_differing": differ_dup,
        "lost": lost,
        "unexpected": extra,
        "file_mb": round(mcap.stat().st_size / 1e6, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", type=int, default=300)
    ap.add_argument("--twins", type=int, default=3)
    ap.add_argument("--duration", type=int, default=150, help="simulated s at 1 Hz (realtime)")
    ap.add_argument("--kill-between", type=float, nargs=2, default=(70.0, 110.0), metavar="S")
    ap.add_argument("--seed", type=int, default=None, help="of the kill time (default random)")
    ap.add_argument("--keep", default=None, help="keep the recording and logs in this folder")
    ap.add_argument(
        "--snapshot-s",
        type=float,
        default=60.0,
        help="the twins' snapshot period: a takeover re-handles up to this many s of obs",
    )
    a = ap.parse_args()
    rnd = random.Random(a.seed)
    kill_after = rnd.uniform(*a.kill_between)
    with TemporaryDirectory() as tmp:
        d = Path(a.keep or tmp)
        d.mkdir(parents=True, exist_ok=True)
        ep = f"tcp/127.0.0.1:{free_port()}"
        mcap = d / "failover.mcap"
        mcap.unlink(missing_ok=True)
        rec = spawn("record", "--out", str(mcap), "--listen", ep, "--quiet", log=d / "rec.log")
        time.sleep(1.0)
        session = open_session(BusOptions(connect=(ep,)))
        w = Watch(session)
        names = [f"tw{i}" for i in range(a.twins)]
        twin_args = ("twin", "--shard", "--connect", ep, "--snapshot-s", str(a.snapshot_s))
        twins = {n: spawn(*twin_args, "--name", n, log=d / f"{n}.log") for n in names}
        t_up = time.monotonic()
        while time.monotonic() - t_up < 60:
            with w.lock:
                views = [w.status.get(n, {}).get("shard", {}).get("members") for n in names]
            if all(v is not None and len(v) == a.twins for v in views):
                break
            time.sleep(0.2)
        else:
            print("the twins never saw each other", file=sys.stderr)
            return 1
        pub = spawn(
            "publish", "--synthetic", str(a.sections), "--duration", str(a.duration),
            "--realtime", "1", "--connect", ep, log=d / "pub.log",
        )  # fmt: skip
        t_pub = time.monotonic()
        time.sleep(kill_after)
        with w.lock:
            victim = max(names, key=lambda n: w.status[n]["shard"]["owned"])
            owned = set(w.status[victim]["shard"]["owned_sections"])
            n_owned = w.status[victim]["shard"]["owned"]
        twins[victim].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        with w.lock:
            t_obs_kill = w.obs_t
        twins[victim].wait(10)
        pub.wait(a.duration + 120)
        time.sleep(5.0)  # settle
        with w.lock:
            preds = list(w.preds)
            settle = {n: w.status[n]["shard"] for n in names if n != victim}
        served: dict[str, float] = {}
        for wall, sec, t in preds:
            if sec in owned and wall > t_kill and t > t_obs_kill and sec not in served:
                served[sec] = wall - t_kill
        for n, p in twins.items():  # all at once: each hands its sections to the others
            if n != victim:
                p.send_signal(signal.SIGTERM)
        for n, p in twins.items():
            if n != victim:
                p.wait(60)
        w.close()
        session.close()
        rec.send_signal(signal.SIGTERM)
        rec.wait(120)
        cmp_ = compare(mcap, TwinConfig(snapshot_s=a.snapshot_s))
        verify = subprocess.run(
            [*HQM, "replay", str(mcap), "--verify"], capture_output=True, text=True, env=ENV
        )
        counts: dict[str, int] = {}
        for sh in settle.values():
            for k, v in sh.items():
                if isinstance(v, int):
                    counts[k] = counts.get(k, 0) + v
        report = {
            "sections": a.sections,
            "snapshot_s": a.snapshot_s,
            "twins": a.twins,
            "duration_s": a.duration,
            "killed": victim,
            "killed_after_s": round(t_kill - t_pub, 2),
            "killed_at_obs_t": t_obs_kill,
            "victim_owned": n_owned,
            "served_again": len(served),
            "served_again_max_s": round(max(served.values()), 3) if served else None,
            "served_again_median_s": round(sorted(served.values())[len(served) // 2], 3)
            if served
            else None,
            "never_served_again": sorted(owned - set(served))[:10],
            **cmp_,
            "survivor_counts": counts,
            "publish_exit": pub.returncode,
            "replay_verify_exit": verify.returncode,
            "replay_verify_tail": (verify.stdout + verify.stderr).strip().splitlines()[-3:],
        }
        print(json.dumps(report, indent=1))
        ok = (
            served
            and len(served) == len(owned)
            and max(served.values()) <= 5.0
            and cmp_["duplicates"] == 0
            and cmp_["lost"] == 0
            and cmp_["differ"] == 0
        )
        print("PASS" if ok else "FAIL: see above")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
