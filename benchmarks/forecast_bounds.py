"""The published forecast of m+n against its baselines and against what is predictable at all.

    python benchmarks/forecast_bounds.py RUN_DIR_OR_MCAP ... [--warmup S] [--abs]

Per recording and horizon H (60, 300 s), on the summary's pairs (issue t after the 400-s
warm-up, or ``--warmup S``: e.g. the same 400 s plus the extra free-flow travel time of a
longer approach, whose section stays empty that much longer; m+n at t+H > 0), as
fractions (mean of |f − y(t+H)| / y(t+H)) and as a ratio to persistence (gain = 1 − ratio;
the issue's target is ratio ≤ 0.80):

* ``forecast``, ``persistence``, ``recent mean``, ``hindcast``, coverage and width — from
  :func:`replay.summary.summarize` over the recording (what summary.json says; the hindcast
  there is scored at every step, not only on these pairs);
* ``floor (entry)``: E|A_w − λ w| / y(t+H) with A_w the vehicles that entered in the last
  w = 0.8 L / v_free seconds before t+H (every one of them is still inside at t+H: none is
  25 % faster than free flow) and λ the arrival rate, taken as the centred 1800-s mean (the
  drifting rate, *known*). If what else happens over (t, t+H] is independent of these entries'
  noise, no forecast made at t can err less (Jensen: E|X + Y| ≥ E|X| for Y independent, mean 0);
* ``floor (sojourn)``: the same with w = min(H, τ), τ = mean(m+n) / mean arrival rate (Little's
  mean time inside): a looser floor (it assumes the vehicles of the last τ s are still inside);
* ``fit (past)``: least squares of y(t+H) − y(t) on what is known at t — 1, y, the 900-s
  EWMA level − y, the published forecast − y, y(t) − y(t−H), the 300-s EWMA of the change × H,
  the 900-s EWMA arrival rate × H — fitted on the scored pairs themselves (weights 1/y(t+H)):
  hindsight, so an upper bound on what a fixed linear blend of those reaches;
* ``fit (+ future arrivals)``: the same plus the true arrivals over (t, t+H] (all, and CAVs):
  how much of the change is the arrivals still to come;
* ``level (known)``: c · Ȳ(t+H), Ȳ the centred 1800-s mean of m+n *at the target step* (the
  drifting level, known) and c the best single scale on these pairs (the mean relative error is
  least below the mean: a weighted median): hindsight twice over. Where the roadside unit's reach
  and the queue's memory end well before t+H, y(t+H) is all but independent of what is known at
  t beyond its level, and a forecast made at t can do little better than this (for independent
  y(t), y(t+H) about the same level, |y − Ȳ| against |y(t) − y(t+H)| is about 1/√2).

With ``--abs``, a second table on the same pairs, in vehicles: the mean |f − y(t+H)| of the
forecast and of persistence and their ratio (not dominated by the few near-empty steps the
fractions weigh most), the median width of the 90 % interval, the sd of the arrivals per
minute (how bunched the traffic comes) and the share of pairs with y(t+H) < 10.

With ``--parts N``, a third table: the same pairs cut by issue time into N equal spans, per span
the forecast's ratio to persistence and the coverage of the 90 % interval (does it hold as the
non-stationary regime drifts?).

Nothing here is published or used by the twin; it only reads obs and pred.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import WARMUP_S, summarize
from hqm_twin.twin.messages import Obs, Pred, decode


def _ewma(x: np.ndarray, tau: float) -> np.ndarray:
    g = np.exp(-1.0 / tau)
    out = np.empty(len(x))
    s = w = 0.0
    for k, v in enumerate(x):
        s = g * s + (1 - g) * v
        w = g * w + (1 - g)
        out[k] = s / w
    return out


def _cmean(x: np.ndarray, W: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(len(x))
    lo, hi = np.maximum(0, i - W // 2), np.minimum(len(x), i + W // 2 + 1)
    return (c[hi] - c[lo]) / (hi - lo)


def load(path: Path, warmup_s: float = WARMUP_S) -> tuple[dict, dict[str, np.ndarray]]:
    rec = open_recording(path)
    msgs = [(m.kind, m.data) for m in rec.messages()]
    summary = summarize(msgs, warmup_s=warmup_s)
    O: dict[int, tuple] = {}
    P: dict[int, tuple] = {}
    Wd: dict[int, tuple] = {}  # the 90 % interval's width per horizon
    LH: dict[int, tuple] = {}  # its bounds per horizon: (lo..., hi...)
    for kind, data in msgs:
        if kind == "obs":
            o = decode(data, expected="obs")
            assert isinstance(o, Obs)
            O[o.t] = (o.a, o.b, o.m + o.n, o.L_m / (o.v_free_kmh / 3.6))
        elif kind == "pred":
            p = decode(data, expected="pred")
            assert isinstance(p, Pred)
            P[p.t] = tuple(p.forecast_total)
            Wd[p.t] = tuple(h - lo for lo, h in zip(p.forecast_lo, p.forecast_hi, strict=True))
            LH[p.t] = (*p.forecast_lo, *p.forecast_hi)
    ts = sorted(O)
    if ts != list(range(ts[0], ts[0] + len(ts))) or set(P) != set(O):
        raise SystemExit(f"{path}: obs/pred with gaps: the bounds need every step")
    o = np.array([O[t] for t in ts], float)
    d = dict(a=o[:, 0], b=o[:, 1], y=o[:, 2], trav=o[:, 3], pub=np.array([P[t] for t in ts]))
    d["width"] = np.array([Wd[t] for t in ts]).reshape(len(ts), -1)  # none in a v1 pred
    d["lohi"] = np.array([LH[t] for t in ts]).reshape(len(ts), -1)
    return summary, d


def absolute(d: dict[str, np.ndarray], H: int, k: int, warm: int) -> str:
    """The ``--abs`` row of one recording and horizon (see the module docstring)."""
    y, pub = d["y"], d["pub"]
    t = np.arange(warm, len(y) - H)
    t = t[y[t + H] > 0]
    tg = y[t + H]
    ef, ep = np.abs(pub[t, k] - tg), np.abs(y[t] - tg)
    arr = (d["a"] + d["b"])[warm:]
    per_min = np.add.reduceat(arr, np.arange(0, len(arr), 60))[: len(arr) // 60]
    w = d["width"]
    wmed = f"{np.median(w[t, k]):.0f} veh" if w.shape[1] > k else "—"
    return (
        f"{ef.mean():.1f} veh | {ep.mean():.1f} veh | {ef.sum() / ep.sum():.2f} | {wmed} "
        f"| {per_min.std():.1f} | {100 * np.mean(tg < 10):.1f} % |"
    )


def by_part(d: dict[str, np.ndarray], H: int, k: int, warm: int, parts: int) -> str:
    """The ``--parts N`` cells of one recording and horizon: the summary's pairs (issued at t
    past the warm-up, y(t+H) > 0) cut by issue time into N equal spans; per span the forecast's
    ratio to persistence and the 90 % interval's coverage (as the regime drifts)."""
    y, pub, lohi = d["y"], d["pub"], d["lohi"]
    t = np.arange(warm, len(y) - H)
    t = t[y[t + H] > 0]
    tg = y[t + H]
    nh = lohi.shape[1] // 2
    cells = []
    for part in np.array_split(np.arange(len(t)), parts):
        tt, g = t[part], tg[part]
        ratio = np.mean(np.abs(pub[tt, k] - g) / g) / np.mean(np.abs(y[tt] - g) / g)
        cov = np.mean((lohi[tt, k] <= g) & (g <= lohi[tt, nh + k])) if nh > k else np.nan
        cells.append(f"{ratio:.2f} / {100 * cov:.1f} %")
    return " | ".join(cells)


def bounds(d: dict[str, np.ndarray], H: int, k: int, warm: int) -> dict[str, float]:
    y, a, b = d["y"], d["a"], d["b"]
    N = len(y)
    arr = a + b
    cum = np.concatenate([[0.0], np.cumsum(arr)])
    cumb = np.concatenate([[0.0], np.cumsum(b)])
    lam = _cmean(arr, 1800)
    t = np.arange(warm, N - H)
    t = t[y[t + H] > 0]
    tgt = y[t + H]

    def floor(w: int) -> float:
        Aw = cum[t + H + 1] - cum[t + H + 1 - w]
        return float(np.mean(np.abs(Aw - lam[t + H] * w) / tgt))

    w_entry = max(1, min(H, int(0.8 * float(np.median(d["trav"])))))
    tau = max(1, round(float(y[warm:].mean() / max(arr[warm:].mean(), 1e-9))))
    L = _ewma(y, 900.0)
    lag = np.where(t >= H, y[t] - y[np.maximum(t - H, 0)], 0.0)
    net = _ewma(np.concatenate([[0.0], np.diff(y)]), 300.0)[t] * H
    lam_e = _ewma(arr, 900.0)[t] * H
    Xp = np.column_stack(
        [np.ones(len(t)), y[t], L[t] - y[t], d["pub"][t, k] - y[t], lag, net, lam_e]
    )
    AH = cum[t + H + 1] - cum[t + 1]
    BH = cumb[t + H + 1] - cumb[t + 1]
    dy = tgt - y[t]

    def fit(X: np.ndarray) -> float:
        wt = 1.0 / tgt
        c, *_ = np.linalg.lstsq(X * wt[:, None], dy * wt, rcond=None)
        return float(np.mean(np.abs(y[t] + X @ c - tgt) / tgt))

    return {
        "floor_entry": floor(w_entry),
        "w_entry_s": float(w_entry),
        "floor_sojourn": floor(min(H, tau)),
        "tau_s": float(tau),
        "fit_past": fit(Xp),
        "fit_future": fit(np.column_stack([Xp, AH, BH])),
        "persistence_pairs": float(np.mean(np.abs(dy) / tgt)),
        "level_known": level_known(y, t, H),
    }


def level_known(y: np.ndarray, t: np.ndarray, H: int) -> float:
    """``level (known)``: min over c of mean |c · Ȳ(t+H) − y(t+H)| / y(t+H) (see above)."""
    tgt = y[t + H]
    lvl = _cmean(y, 1800)[t + H]
    return min(float(np.mean(np.abs(c * lvl - tgt) / tgt)) for c in np.arange(0.5, 1.2001, 0.01))


def main(
    paths: list[str], warmup_s: float = WARMUP_S, abs_table: bool = False, parts: int = 0
) -> None:
    head = (
        "| run | H | forecast | persistence | gain | recent mean | hindcast | coverage | width "
        "| floor (entry) | floor (sojourn) | fit (past) | fit (+ future arrivals) "
        "| level (known) |"
    )
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    rows: list[str] = []
    part_rows: list[str] = []
    for p in paths:
        path = Path(p)
        mcap = path / "run.mcap" if path.is_dir() else path
        s, d = load(mcap, warmup_s)
        e = s["error"]
        name = mcap.parent.name if path.is_dir() else mcap.stem
        for k, h in enumerate((60, 300)):
            pe = e[f"persistence_{h}s"]
            b = bounds(d, h, k, round(warmup_s))
            assert abs(b["persistence_pairs"] - pe) < 1e-9, "not the summary's pairs"

            def r(x: float, pe: float = pe) -> str:
                return f"{100 * x:.1f} % ({x / pe:.2f})"

            cov, wid = e.get(f"coverage_{h}s"), e.get(f"width_{h}s")
            print(
                f"| {name} | {h} s | {r(e[f'forecast_{h}s'])} | {100 * pe:.1f} % "
                f"| {100 * (1 - e[f'forecast_{h}s'] / pe):+.1f} % | {r(e[f'recent_mean_{h}s'])} "
                f"| {r(e[f'hindcast_{h}s'])} | "
                + (f"{100 * cov:.1f} % | {wid:.0f} veh" if cov is not None else "— | —")
                + f" | {r(b['floor_entry'])} [{b['w_entry_s']:.0f} s] "
                f"| {r(b['floor_sojourn'])} [{b['tau_s']:.0f} s] | {r(b['fit_past'])} "
                f"| {r(b['fit_future'])} | {r(b['level_known'])} |",
                flush=True,
            )
            rows.append(f"| {name} | {h} s | " + absolute(d, h, k, round(warmup_s)))
            if parts:
                cells = by_part(d, h, k, round(warmup_s), parts)
                part_rows.append(f"| {name} | {h} s | {cells} |")
    if abs_table:
        print()
        print(
            "| run | H | forecast [veh] | persistence [veh] | ratio | median width "
            "| arrivals per minute, sd | y(t+H) < 10 |"
        )
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(rows))
    if parts:
        print()
        print(
            "| run | H | "
            + " | ".join(f"part {i + 1}: ratio / coverage" for i in range(parts))
            + " |"
        )
        print("|---|---|" + "---|" * parts)
        print("\n".join(part_rows))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="*", default=["runs/stationary-s1"])
    ap.add_argument("--warmup", type=float, default=WARMUP_S, metavar="S")
    ap.add_argument("--abs", action="store_true", help="also the table in vehicles")
    ap.add_argument(
        "--parts",
        type=int,
        default=0,
        metavar="N",
        help="also the ratio to persistence and the coverage in N equal spans of issue time",
    )
    a = ap.parse_args()
    main(a.paths, a.warmup, a.abs, a.parts)
