"""Online corrections of the published forecast, measured on recordings (issue 12, 300 s).

    python benchmarks/forecast_corrections.py RUN_DIR_OR_MCAP ...

Each recording's obs go through TwinCore with the recording's own config (as ``hqm replay``
does); :func:`hqm_twin.twin.forecast.step` is wrapped to *capture* what it is given (y(t) and
the HQM path means M_H(t)) — its outputs are checked equal to the recorded ``pred``, so what is
corrected here is the published forecast f_H(t). Per horizon, as a ratio to persistence on the
summary's pairs (issue t after the 400-s warm-up, y(t+H) > 0; the issue's target is ≤ 0.80):

Causal candidates (at t each uses y up to t and residuals of issues s ≤ t − H only; a built-in
check replaces every y after t0 and asserts nothing at or before t0 changes):

* ``bias``: f + the 1800-s EWMA of the resolved residuals y(s+H) − f(s);
* ``shrink``: c·f, log c by a delayed subgradient step on |c f − y| / y (η = 1e-4, c ∈ [½, 3/2]);
* ``rls``: f·(1 + x·θ), θ by recursive least squares with forgetting (τ = 7200 s) of the
  relative residual (y(s+H) − f(s)) / f(s) on x = (1, (L−f)/f, (M−f)/f, (y−f)/f, (L₃₆₀₀−f)/f),
  L the 900-s EWMA of y, fed with issues after the warm-up; the correction clipped to ±50 %;
* ``ewa2``: a second exponentially weighted aggregation (τ 3600 s, β 30, relative excess
  loss, as the published one) over f, L, L₃₆₀₀, M and the 300-s recent mean;
* ``ewa∞``: the published EWA over the same 21 blends of persistence / M / L with an undiscounted
  memory and β = 10.

References that are not forecasts (they use what is not known at t):

* ``best blend``: the best of the EWA's 21 fixed blends, chosen on the run it is scored on —
  no aggregation of these bases does better than the best fixed one without switching;
* ``loro``: y + c₁(f − y) + c₂(L − y), c fitted (weights 1/y(t+H)) on the *other* recordings
  given — a fixed blend learnt elsewhere (leave one run out).

Nothing here is published or used by the twin.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import WARMUP_S, summarize
from hqm_twin.replay.verb import obs_source, twin_config_of
from hqm_twin.twin import forecast
from hqm_twin.twin.core import TwinCore, drive
from hqm_twin.twin.messages import Obs, Pred, decode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from forecast_bounds import _ewma as ewma  # the same EWMA as the bounds

HS = (60, 300)


def capture(mcap: Path) -> dict[str, np.ndarray]:
    """y, M (n, 2), the published forecast (n, 2) and the summary of one recording."""
    rec = open_recording(mcap)
    msgs = [(m.kind, m.data) for m in rec.messages()]
    pub: list[tuple[float, ...]] = []
    ys: list[float] = []
    for kind, data in msgs:
        if kind == "obs":
            o = decode(data, expected="obs")
            assert isinstance(o, Obs)
            assert o.dt_s == 1.0, "the candidates count steps as seconds"
            ys.append(o.m + o.n)
        elif kind == "pred":
            p = decode(data, expected="pred")
            assert isinstance(p, Pred) and tuple(p.forecast_h_s) == HS
            pub.append(tuple(p.forecast_total))
    got: list[tuple[float, tuple[float, ...], tuple[float, ...]]] = []
    orig = forecast.step

    def wrapped(st, cfg, y, hqm):  # capture only: the outputs are orig's
        out = orig(st, cfg, y, hqm)
        got.append((y, tuple(hqm), out[0]))
        return out

    forecast.step = wrapped
    try:
        drive(TwinCore(twin_config_of(rec)), obs_source(rec), lambda k, p: None)
    finally:
        forecast.step = orig
    y = np.array([g[0] for g in got])
    M = np.array([g[1] for g in got])
    fc = np.array([g[2] for g in got])
    P = np.array(pub)
    if not (len(y) == len(ys) == len(P) and np.array_equal(fc, P) and np.array_equal(y, ys)):
        raise SystemExit(f"{mcap}: the replayed forecast differs from the recorded one")
    return {"y": y, "M": M, "pub": P, "summary": summarize(msgs)}  # type: ignore[dict-item]


def pairs(y: np.ndarray, H: int) -> np.ndarray:
    s = np.arange(round(WARMUP_S), len(y) - H)
    return s[y[s + H] > 0]


def err(f: np.ndarray, y: np.ndarray, H: int) -> float:
    s = pairs(y, H)
    return float(np.mean(np.abs(f[s] - y[s + H]) / y[s + H]))


def recent_mean(y: np.ndarray, W: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(y)])
    i = np.arange(len(y))
    lo = np.maximum(0, i + 1 - W)
    return (c[i + 1] - c[lo]) / (i + 1 - lo)


def bias(f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> np.ndarray:
    out, g, s, w = f.copy(), math.exp(-1 / 1800.0), 0.0, 0.0
    for t in range(len(y)):
        if t >= H:
            s, w = g * s + (1 - g) * (y[t] - f[t - H]), g * w + (1 - g)
        if w > 0:
            out[t] = max(0.0, f[t] + s / w)
    return out


def shrink(f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> np.ndarray:
    out, C, lc = f.copy(), np.zeros(len(y)), 0.0
    for t in range(len(y)):
        if t >= H and y[t] > 0:
            cf = math.exp(C[t - H]) * f[t - H]
            lc = min(max(lc - 1e-4 * np.sign(cf - y[t]) * cf / y[t], math.log(0.5)), math.log(1.5))
        C[t] = lc
        out[t] = math.exp(lc) * f[t]
    return out


def rls(f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> np.ndarray:
    L, L36, fs = ewma(y, 900.0), ewma(y, 3600.0), np.maximum(f, 1.0)
    X = np.column_stack([np.ones(len(y)), (L - f) / fs, (M - f) / fs, (y - f) / fs, (L36 - f) / fs])
    lam = math.exp(-1 / 7200.0)
    P, th, out = np.eye(X.shape[1]), np.zeros(X.shape[1]), f.copy()
    for t in range(len(y)):
        s = t - H
        if s >= WARMUP_S and y[t] > 0 and f[s] > 0:  # not the road filling
            x = X[s]
            Px = P @ x
            k = Px / (lam + x @ Px)
            th = th + k * ((y[t] - f[s]) / f[s] - x @ th)
            P = (P - np.outer(k, Px)) / lam
        out[t] = max(0.0, f[t] * (1 + float(np.clip(X[t] @ th, -0.5, 0.5))))
    return out


def _ewa(E: np.ndarray, y: np.ndarray, H: int, tau: float, beta: float) -> np.ndarray:
    g = math.exp(-1 / tau) if math.isfinite(tau) else 1.0
    L, w, out = np.zeros(E.shape[1]), 0.0, E[:, 0].copy()
    for t in range(len(y)):
        if t >= H and y[t] > 0:
            L = g * L + (1 - g if g < 1 else 1.0) * np.abs(E[t - H] - y[t]) / y[t]
            w = g * w + (1 - g if g < 1 else 1.0)
        if w > 0:
            Lb = L / w
            mn = max(float(Lb.min()), 1e-9)
            ww = np.exp(-beta * (Lb - mn) / mn)
            out[t] = max(0.0, float(ww @ E[t] / ww.sum()))
    return out


def ewa2(f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> np.ndarray:
    E = np.column_stack([f, ewma(y, 900.0), ewma(y, 3600.0), M, recent_mean(y, 300)])
    return _ewa(E, y, H, 3600.0, 30.0)


def blends(y: np.ndarray, M: np.ndarray) -> np.ndarray:
    L = ewma(y, 900.0)
    W = forecast.grid(0.2)
    return np.column_stack([y + u * (M - y) + v * (L - y) for u, v in W])


def ewa_inf(f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> np.ndarray:
    return _ewa(blends(y, M), y, H, math.inf, 10.0)


CAUSAL: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]] = {
    "bias": bias,
    "shrink": shrink,
    "rls": rls,
    "ewa2": ewa2,
    "ewa∞": ewa_inf,
}


def check_causal(name: str, fn, f: np.ndarray, y: np.ndarray, M: np.ndarray, H: int) -> None:
    """Every y after t0 replaced (f and M are the twin's, causal by the twin's own tests):
    nothing at or before t0 may change."""
    t0 = len(y) // 2
    y2 = y.copy()
    y2[t0 + 1 :] = y[t0 + 1 :][::-1] + 7.0
    a, b = fn(f, y, M, H), fn(f, y2, M, H)
    if not np.array_equal(a[: t0 + 1], b[: t0 + 1]):
        raise SystemExit(f"{name} at {H} s uses y after t: not causal")


def loro_features(d: dict[str, np.ndarray], k: int, H: int) -> tuple[np.ndarray, ...]:
    y = d["y"]
    s = pairs(y, H)
    L = ewma(y, 900.0)
    return np.column_stack([d["pub"][s, k] - y[s], L[s] - y[s]]), y[s + H] - y[s], y[s + H], y[s]


def main(paths: list[str]) -> None:
    runs: dict[str, dict[str, np.ndarray]] = {}
    for p in paths:
        path = Path(p)
        mcap = path / "run.mcap" if path.is_dir() else path
        runs[mcap.parent.name if path.is_dir() else mcap.stem] = capture(mcap)
    cols = ["published", *CAUSAL, "best blend", "loro"]
    print("| run | H | persistence | " + " | ".join(cols) + " |")
    print("|" + "---|" * (len(cols) + 3))
    better: dict[tuple[str, int], int] = {}
    for name, d in runs.items():
        y, summ = d["y"], d["summary"]["error"]
        for k, H in enumerate(HS):
            f, M = d["pub"][:, k], d["M"][:, k]
            pe = err(y, y, H)
            assert abs(pe - summ[f"persistence_{H}s"]) < 1e-9, "not the summary's pairs"
            assert abs(err(f, y, H) - summ[f"forecast_{H}s"]) < 1e-9, "not the summary's forecast"
            r = {"published": err(f, y, H) / pe}
            for c, fn in CAUSAL.items():
                check_causal(c, fn, f, y, M, H)
                r[c] = err(fn(f, y, M, H), y, H) / pe
                better[(c, H)] = better.get((c, H), 0) + (r[c] < r["published"])
            B = blends(y, M)
            r["best blend"] = min(err(B[:, j], y, H) for j in range(B.shape[1])) / pe
            others = [q for q in runs if q != name]
            if others:
                F = [loro_features(runs[q], k, H) for q in others]
                X = np.concatenate([x / t[:, None] for x, _, t, _ in F])
                z = np.concatenate([dy / t for _, dy, t, _ in F])
                c = np.linalg.lstsq(X, z, rcond=None)[0]
                x, _, t, y0 = loro_features(d, k, H)
                r["loro"] = float(np.mean(np.abs(y0 + x @ c - t) / t)) / pe
            else:
                r["loro"] = math.nan
            print(
                f"| {name} | {H} s | {100 * pe:.1f} % | "
                + " | ".join(f"{r[c]:.3f}" for c in cols)
                + " |",
                flush=True,
            )
    print()
    for (c, H), n in better.items():
        print(f"{c} at {H} s: below the published forecast on {n} of {len(runs)} runs")


if __name__ == "__main__":
    main(sys.argv[1:] or ["runs/stationary-s1"])
