"""Nowcast error and θ tracking of ``hqm run`` folders (their run.mcap and summary.json).

    python benchmarks/theta_tracking.py RUN1 RUN2 .. [WHATIF.mcap ..]

Per run (an ``hqm run`` folder, or a recording such as an ``hqm replay --out`` what-if): the
whole-run nowcast error (the folder's summary.json, else summarized from the recording), and
after 400 s the correlation of the learned T (params) with the nominal L/v(t) (obs), the share
of steps with T < L/(2v), and γ and ρ as median with p10-p90.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import summarize
from hqm_twin.twin.messages import decode

WARM_S = 400.0


def main(runs: list[str]) -> None:
    print("| run | error whole run | corr(T, L/v) | T < L/2v | γ p50 (p10-p90) | ρ p50 (p10-p90) |")
    print("|---|---|---|---|---|---|")
    for r in map(Path, runs):
        mcap = r if r.suffix == ".mcap" else r / "run.mcap"
        rec = open_recording(mcap)
        if r.suffix == ".mcap":
            s = summarize((m.kind, m.data) for m in open_recording(mcap).messages())
        else:
            s = json.loads((r / "summary.json").read_text())
        nom: dict[int, float] = {}
        th: dict[int, tuple[float, float, float]] = {}
        for m in rec.messages():
            if m.kind == "obs":
                o = decode(m.data)
                nom[o.seq] = o.nominal_T_s
            elif m.kind == "params":
                p = decode(m.data)
                th[p.obs_seq] = (p.T_s, p.gamma, p.rho)
        ks = sorted(k for k in th if k in nom and k * 1.0 >= WARM_S)  # dt = 1 s
        T = np.array([th[k][0] for k in ks])
        Lv = np.array([nom[k] for k in ks])
        g = np.array([th[k][1] for k in ks])
        rho = np.array([th[k][2] for k in ks])
        corr = float(np.corrcoef(T, Lv)[0, 1]) if np.std(Lv) > 0 and np.std(T) > 0 else float("nan")

        def q(x: np.ndarray) -> str:
            a, b, c = np.quantile(x, [0.1, 0.5, 0.9])
            return f"{b:.2f} ({a:.2f}-{c:.2f})"

        name = f"{r.parent.name}/{r.name}" if r.suffix == ".mcap" else r.name
        print(
            f"| {name} | {s['error']['whole_run']:.2%} | {corr:.2f} | "
            f"{float((T < Lv / 2).mean()):.1%} | {q(g)} | {q(rho)} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
