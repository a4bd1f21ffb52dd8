"""What a twin pays at its start: the compiled kernels' loading and each new section's first obs.

    .venv/bin/python benchmarks/bench_start.py [--sections 2000]

1. **Kernels**: a fresh interpreter (a subprocess each, alternating, twice) times its first
   obs through ``TwinCore.handle`` and its slowest later one (each shed level in turn, as a
   loaded live twin steps), without and with ``core.warm_kernels`` first (what ``hqm twin``
   does before it subscribes): numba's import and on-disk cache load otherwise fall on the
   first obs, a lag spike of the whole inbox.
2. **New sections**: CPU µs per obs of N sections' first obs (each one creates its trainer:
   the history ring, the forecast's rings and their packing) against their second and third,
   in this process: the one-off work a twin does for N sections that appear at once.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore, warm_kernels
from hqm_twin.twin.messages import key_of

CHILD = r"""
import json, sys, time
from hqm_twin.twin.core import TwinConfig, TwinCore, warm_kernels
from hqm_twin.twin.messages import Obs
w0 = time.perf_counter()
if sys.argv[1] == "warm":
    warm_kernels(TwinConfig())
warm = time.perf_counter() - w0
core, q, ts = TwinCore(TwinConfig()), 0, []
for t in range(600):
    a = (t * 11) % 3
    q = max(0, q + a - 1)
    o = Obs(run_id="r", section="s", seq=t, t=t, dt_s=1.0, a=a, b=10 if t % 13 == 0 else 0,
            m=q, n=0, l=10, v_free_kmh=100.0, L_m=1000.0)
    c = time.perf_counter()
    core.handle("hqm/s/obs", o.encode(), (t // 60) % 5)
    ts.append(time.perf_counter() - c)
print(json.dumps({"warm_s": warm, "first_s": ts[0], "slowest_later_s": max(ts[1:])}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", type=int, default=2000)
    a = ap.parse_args()
    runs: dict[str, list[dict]] = {"cold": [], "warm": []}
    for _ in range(2):
        for mode in ("cold", "warm"):
            out = subprocess.run(
                [sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True
            ).stdout
            runs[mode].append(json.loads(out.strip().splitlines()[-1]))

    def ms(rs: list[dict], k: str, scale: float = 1e3) -> str:
        return " / ".join(f"{r[k] * scale:.1f}" for r in rs)

    for mode, rs in runs.items():
        print(
            f"{mode:4s}: warm-up {ms(rs, 'warm_s')} ms, first obs {ms(rs, 'first_s')} ms, "
            f"slowest later obs {ms(rs, 'slowest_later_s')} ms"
        )
    warm_kernels(TwinConfig())
    corridor = make_corridor(a.sections, 3, seed=1)
    core = TwinCore(TwinConfig())
    us = []
    for t in range(3):
        msgs = [(key_of(s.name, "obs"), s.obs(t, "r1").encode()) for s in corridor]
        c0 = time.process_time()
        for k, p in msgs:
            core.handle(k, p)
        us.append((time.process_time() - c0) / len(msgs) * 1e6)
    print(
        f"{a.sections} new sections: first obs {us[0]:.0f} µs each "
        f"({us[0] * a.sections / 1e6:.2f} s for all), second {us[1]:.0f}, third {us[2]:.0f} µs "
        f"(first / second {us[0] / us[1]:.1f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
