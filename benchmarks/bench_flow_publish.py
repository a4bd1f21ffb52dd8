"""What credit pacing costs the SUMO publisher: ``hqm publish --scenario S`` at full speed,
paced (``--flow-window 2048``: the default) against unpaced (``--flow-window 0``), into the
same real ``hqm twin`` and ``hqm record`` processes on a private loopback port, interleaved,
in one command.

    nice -n 10 .venv/bin/python benchmarks/bench_flow_publish.py                 # 1 h, 3 repeats
    nice -n 10 .venv/bin/python benchmarks/bench_flow_publish.py --duration 900 --repeat 5

The figure is the publisher's own ``wall_s`` (its summary JSON: SUMO stepping, encoding, the
puts, and for the paced side the credit waits and the final drain until both consumers have
taken every obs), the median over the repeats. The unpaced publisher stops its clock at its
last put, whatever its consumers still have to take, so the like-for-like figure is the paced
one without its final drain (``flow.drain_s``): what the credit waits cost the producer.
Printed: ratios paced / unpaced of wall time with and without the drain, and of the publisher
process's CPU time (user + sys, from ``getrusage(RUSAGE_CHILDREN)``; on a
shared machine the steadier of the two). Every paced
run must have been paced by 2 consumers with nothing lost, every run must exit 0.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from hqm_twin.bus.session import free_port

HQM = [sys.executable, "-m", "hqm_twin.cli"]


def _up(proc: subprocess.Popen[str], word: str) -> None:
    assert proc.stderr is not None
    for line in proc.stderr:
        if word in line:
            return
    raise SystemExit(f"a consumer did not come up (waited for {word!r})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="stationary")
    p.add_argument("--duration", type=float, default=3600.0)
    p.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m [m] (default: the scenario's)",
    )
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "CI": "1"}
    walls: dict[int, list[float]] = {2048: [], 0: []}
    cpus: dict[int, list[float]] = {2048: [], 0: []}
    drains: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        twin = subprocess.Popen(
            [*HQM, "twin", "--listen", ep],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        rec = subprocess.Popen(
            [*HQM, "record", "--out", f"{d}/r.mcap", "--connect", ep, "--quiet"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        try:
            _up(twin, "serving")
            _up(rec, "recording")
            for i in range(a.repeat):
                for w in (2048, 0) if i % 2 == 0 else (0, 2048):
                    js = Path(d) / f"pub-{i}-{w}.json"
                    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    up = ["--upstream", repr(a.upstream)] if a.upstream is not None else []
                    r = subprocess.run(
                        [*HQM, "publish", "--scenario", a.scenario, *up, "--duration",
                         repr(a.duration), "--connect", ep, "--flow-window", str(w),
                         "--no-progress", "--no-control", "--no-summary",
                         "--summary-json", str(js)],
                        capture_output=True, text=True, env=env,
                    )  # fmt: skip
                    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    cpu = ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime
                    assert r.returncode == 0, r.stdout + r.stderr
                    s = json.loads(js.read_text())
                    f = s["flow"]
                    if w:
                        assert f["paced"] and f["consumers"] == 2, f
                        assert not (f["consumers_lost"] or f["consumer_dropped"]), f
                        assert f["outstanding"] == 0, f
                    else:
                        assert not f["paced"], f
                    walls[w].append(s["wall_s"])
                    if w:
                        drains.append(f["drain_s"])
                    cpus[w].append(cpu)
                    n, waits = s["messages"]["obs"], f.get("waits", 0)
                    line = f"  repeat {i} window {w:4d}: {s['wall_s']:7.2f} s, CPU {cpu:6.2f} s"
                    drain = f" drain {f['drain_s']:.2f} s" if w else ""
                    print(f"{line} ({n} obs, waits {waits}{drain})", flush=True)
        finally:
            for proc in (twin, rec):
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=120)
    paced, unpaced = statistics.median(walls[2048]), statistics.median(walls[0])
    road = f"road.upstream_m {a.upstream:g} m" if a.upstream is not None else "the file's road"
    print(f"scenario {a.scenario}, {road}, {a.duration:.0f} s simulated, {a.repeat} repeat(s)")
    print(f"hqm publish, paced (window 2048) : {paced:8.2f} s")
    print(f"hqm publish, unpaced (window 0)  : {unpaced:8.2f} s")
    print(f"ratio paced / unpaced            : {paced / unpaced:8.3f}")
    to_last = statistics.median(w - d for w, d in zip(walls[2048], drains, strict=True))
    print(f"paced, to the last put (no drain): {to_last:8.2f} s")
    print(f"ratio paced / unpaced, last put  : {to_last / unpaced:8.3f}")
    cp, cu = statistics.median(cpus[2048]), statistics.median(cpus[0])
    print(f"publisher CPU paced / unpaced    : {cp:8.2f} s / {cu:8.2f} s = {cp / cu:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
