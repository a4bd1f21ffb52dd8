"""The roadside unit's arrivals in the forecast: ``hqm_ewa_up`` against ``hqm_ewa`` on the same obs.

    python benchmarks/bench_forecast_up.py RUN_DIR_OR_MCAP ... [--steps N] [--bins K]

Per recording: its obs (which must carry ``up_eta_*``, i.e. a testbed run of schema 4) are fed
through TwinCore twice, with the recording's twin config and ``forecast_method`` set to
``hqm_ewa`` and to ``hqm_ewa_up`` (same seed, so the same θ* path: only the forecast differs).
Printed per horizon: the error of the published forecast and of persistence (mean
|f − y(t+H)| / y(t+H) over issue times t ≥ 400 s with y(t+H) > 0, as in summary.json), the
coverage of the 90 % interval; and the CPU time per step of each pass (``time.process_time``
around ``handle``; ratio up / ewa in the same command), with each pass's time per step over
its last quarter / its first (the road fills in the first: both twins' cost grows with it).

With ``--bins K`` a third pass, ``hqm_ewa_up`` on the same obs cut to their first K bins: a
roadside unit of shorter reach on the same traffic (e.g. ``--bins 9``, the 45 s of the shipped
1300-m approach, on a run with a longer one: what the longer reach itself brings).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import twin_config_of
from hqm_twin.twin.core import TwinCore
from hqm_twin.twin.messages import Obs, Pred, decode

WARM_S = 400.0


def _pass(cfg, obs: list[tuple[str, bytes]]) -> tuple[list[Pred], np.ndarray]:
    core = TwinCore(cfg)
    preds, dt = [], np.empty(len(obs))
    for i, (key, payload) in enumerate(obs):
        t0 = time.process_time()
        out = core.handle(key, payload)
        dt[i] = time.process_time() - t0
        preds += [decode(p, expected="pred") for k, p in out if k.endswith("/pred")]
    return preds, dt


def _score(y: dict[int, int], preds: list[Pred], j: int, H: int) -> tuple[float, float, float]:
    e, ep, cov = [], [], []
    for p in preds:
        if p.t * p.dt_s < WARM_S or (yt := y.get(p.t + H, 0)) <= 0:
            continue
        e.append(abs(p.forecast_total[j] - yt) / yt)
        ep.append(abs(y[p.t] - yt) / yt)
        cov.append(p.forecast_lo[j] <= yt <= p.forecast_hi[j])
    return float(np.mean(e)), float(np.mean(ep)), float(np.mean(cov))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--steps", type=int, default=0, help="only the first N obs (0: all)")
    ap.add_argument(
        "--bins", type=int, default=0, help="also hqm_ewa_up on the obs cut to K bins (0: no)"
    )
    a = ap.parse_args(argv)
    for run in a.runs:
        path = Path(run)
        rec = open_recording(path / "run.mcap" if path.is_dir() else path)
        cfg = twin_config_of(rec)
        obs = [(m.topic, bytes(m.data)) for m in rec.messages() if m.kind == "obs"]
        if a.steps:
            obs = obs[: a.steps]
        first = decode(obs[0][1], expected="obs")
        assert isinstance(first, Obs)
        if first.up_eta_bin_s is None:
            print(f"{run}: its obs carry no up_eta (not a schema-4 testbed run): skipped")
            continue
        y = {}
        for _, p in obs:
            o = decode(p, expected="obs")
            y[o.t] = o.m + o.n
        res = {}
        for method in ("hqm_ewa", "hqm_ewa_up"):
            c = replace(cfg, trainer=replace(cfg.trainer, forecast_method=method))
            res[method] = _pass(c, obs)
        cut = f"hqm_ewa_up[:{a.bins}]"
        if a.bins:
            short = []
            for key, payload in obs:
                o = decode(payload, expected="obs")
                assert isinstance(o, Obs)
                o = replace(o, up_eta_a=o.up_eta_a[: a.bins], up_eta_b=o.up_eta_b[: a.bins])
                short.append((key, o.encode()))
            c = replace(cfg, trainer=replace(cfg.trainer, forecast_method="hqm_ewa_up"))
            res[cut] = _pass(c, short)
        hs = res["hqm_ewa"][0][0].forecast_h_s
        print(f"{run} ({len(obs)} steps)")
        for j, H in enumerate(hs):
            f0, pe, c0 = _score(y, res["hqm_ewa"][0], j, H)
            f1, _, c1 = _score(y, res["hqm_ewa_up"][0], j, H)
            line = (
                f"  {H:>3} s: persistence {pe:.1%} | hqm_ewa {f0:.1%} ({f0 / pe:.2f}, cov "
                f"{c0:.1%}) | hqm_ewa_up {f1:.1%} ({f1 / pe:.2f}, cov {c1:.1%})"
            )
            if a.bins:
                f2, _, c2 = _score(y, res[cut][0], j, H)
                line += f" | {cut} {f2:.1%} ({f2 / pe:.2f}, cov {c2:.1%})"
            print(line)
        d0, d1 = res["hqm_ewa"][1], res["hqm_ewa_up"][1]
        q = len(d1) // 4
        print(
            f"  CPU per step: hqm_ewa {d0.mean() * 1e3:.3f} ms, hqm_ewa_up {d1.mean() * 1e3:.3f} ms"
            f" (ratio {d1.mean() / d0.mean():.2f}); last/first quarter: hqm_ewa "
            f"{d0[-q:].mean() / d0[:q].mean():.2f}, hqm_ewa_up {d1[-q:].mean() / d1[:q].mean():.2f}"
        )
        if a.bins:
            d2 = res[cut][1]
            r2 = d2.mean() / d0.mean()
            print(f"  CPU per step: {cut} {d2.mean() * 1e3:.3f} ms (ratio {r2:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
