"""``summary.json`` from a stream of recorded messages (DESIGN.md, CLI section).

``error`` is the time-average percentage error of the total count, mean over t of
|(m̂+n̂)−(m+n)| / (m+n) with steps where m+n = 0 left out, as a fraction. ``whole_run`` and
``after_warmup`` (t·dt ≥ ``warmup_s``) use the nowcast the twin published in ``pred``
(the model at t with θ*(t) on the trajectory its cost is evaluated on).

Forecasts are scored on what was published, with nothing from after the issue time:
``forecast_Hs`` is the error of ``pred.forecast_total`` issued at t for t+H against the
observation at t+H; ``coverage_Hs`` is the share of those pairs whose observation lies in the
published 90 % interval [``forecast_lo``, ``forecast_hi``] and ``width_Hs`` its mean width
(null for recordings without intervals); ``persistence_Hs`` is the error of "m+n stays as
it is at t" on the same pairs (t, t+H), and ``recent_mean_Hs`` that of "m+n at t+H is the
mean of m+n over the last ``RECENT_S`` seconds up to t" (the other honest baseline). All
over issue times after the warm-up (t·dt ≥ ``warmup_s``), where the twin has learned; pairs
whose target has m+n = 0 are left out. ``hindcast_Hs`` scores
``pred.verified_total`` (the state and θ of t−H run forward with the inflows that then
arrived: it knows the future inflows, so it is no forecast) against m+n at t.
With several sections, figures are over all their steps together, and ``sections`` gives
each one's own (with one section it is left out: it would repeat the top level). Every summary
carries ``schema`` (:data:`SCHEMA`), ``hqm_version`` and ``about`` (:data:`ABOUT`: units and
definitions).
"""

from __future__ import annotations

import importlib.metadata
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hqm_twin.twin.messages import MessageError, Obs, Params, Policy, Pred, decode

WARMUP_S = 400.0
RECENT_S = 300.0  # the window of the recent-mean baseline (recent_mean_Hs)
SCHEMA = 1  # of summary.json; raised when a field changes meaning or goes away

# units and definitions, written into every summary.json (DESIGN.md, CLI section)
ABOUT: dict[str, str] = {
    "units": "veh, s, km/h, veh/h as in the field names; errors are fractions (0.0625 = 6.25 %)",
    "error.whole_run": "mean over steps t of |(m_hat+n_hat)-(m+n)|/(m+n), steps with m+n=0 "
    "left out; the nowcast the twin published for t (model at t with theta*(t))",
    "error.after_warmup": "the same over steps with t*dt >= warmup_s",
    "error.forecast_Hs": "pred.forecast_total issued at t for t+H (nothing known after t) "
    "against the observed m+n at t+H, over issue times after the warm-up",
    "error.persistence_Hs": "the same error for 'm+n stays as it is at t', on the same pairs",
    "error.recent_mean_Hs": "the same error for 'm+n at t+H is the mean of the observed m+n "
    "over the last 300 s up to t' (the steps observed in (t-300 s, t]), on the same pairs",
    "error.hindcast_Hs": "pred.verified_total (the state and theta of t-H run forward with the "
    "inflows that then arrived: it knows the future inflows, so it is no forecast) against m+n "
    "at t",
    "error.coverage_Hs": "share of the same pairs whose m+n at t+H lies in the published 90 % "
    "interval [forecast_lo, forecast_hi] issued at t (null: no intervals published)",
    "error.width_Hs": "mean width forecast_hi - forecast_lo of those intervals [veh]",
    "theta": "the last params message: T_s traverse time, rho non-CAV priority, F_veh_per_h "
    "bottleneck capacity, gamma CAV scaling factor (not a median)",
    "nominal_T_s": "L/v_free of the last obs",
    "delta_star_s": "the last policy message's Delta* = (l/gamma)/(F-b) [s]; null when no "
    "finite headway clears the bottleneck (delta_star_finite false)",
    "delta_star_second_half": "p10 / median / p90 of the finite Delta* over the second half",
    "b_veh_per_h": "the measured CAV inflow the last Delta* used",
    "messages": "messages in the recording, per kind",
    "n_hat": "CAVs counted as vehicles, not non-CAV equivalents",
    "sections": "present only with several sections: each one's own figures (the top level "
    "then pools their steps; theta and Delta* are the first section's)",
}


@dataclass
class _Acc:
    obs_total: dict[int, int] = field(default_factory=dict)
    obs: int = 0
    nominal_T_s: float | None = None
    preds: list[Pred] = field(default_factory=list)
    params: Params | None = None
    policy: Policy | None = None
    delta: list[float] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _error(
    whole: list[float],
    after: list[float],
    fc: dict[int, list[float]],
    pers: dict[int, list[float]],
    hind: dict[int, list[float]],
    warmup_s: float,
    cov: dict[int, list[float]] | None = None,
    width: dict[int, list[float]] | None = None,
    recent: dict[int, list[float]] | None = None,
) -> dict[str, Any]:
    """The ``error`` dict: the means of the nowcast errors (whole run, after the warm-up), of
    the published forecast's and persistence's errors per horizon (same pairs), and of the
    hindcast's."""
    err: dict[str, Any] = {
        "whole_run": _mean(whole),
        "after_warmup": _mean(after),
        "warmup_s": warmup_s,
    }
    for h in sorted(set(fc) | set(pers) | set(hind)):
        err[f"forecast_{h}s"] = _mean(fc.get(h, []))
        err[f"persistence_{h}s"] = _mean(pers.get(h, []))
        err[f"recent_mean_{h}s"] = _mean((recent or {}).get(h, []))
        err[f"hindcast_{h}s"] = _mean(hind.get(h, []))
        err[f"coverage_{h}s"] = _mean((cov or {}).get(h, []))
        err[f"width_{h}s"] = _mean((width or {}).get(h, []))
    return err


def _recent_means(obs_total: dict[int, int], preds: list[Pred]) -> dict[int, float]:
    """t -> the mean of m+n at the steps in (t − RECENT_S, t] (a pred's step dt_s), for every t
    a pred was issued at. m+n at a step is the recorded obs, else the pred's own m+n (what the
    twin was given at t: so the baseline is there on every pair persistence is scored on).
    One pass over the steps in order (a two-pointer window): linear in the run's length."""
    dt = {p.t: p.dt_s for p in preds}
    tot = {p.t: p.m + p.n for p in preds} | obs_total
    ts = sorted(tot)
    out: dict[int, float] = {}
    lo, total = 0, 0.0
    for i, t in enumerate(ts):
        total += tot[t]
        if t not in dt:
            continue
        w = max(1, round(RECENT_S / dt[t]))
        while ts[lo] <= t - w:
            total -= tot[ts[lo]]
            lo += 1
        out[t] = total / (i + 1 - lo)
    return out


def _section_figures(acc: _Acc, warmup_s: float) -> dict[str, Any]:
    whole: list[float] = []
    after: list[float] = []
    fc: dict[int, list[float]] = {}
    pers: dict[int, list[float]] = {}
    hind: dict[int, list[float]] = {}
    cov: dict[int, list[float]] = {}
    width: dict[int, list[float]] = {}
    recent: dict[int, list[float]] = {}
    mean_at = _recent_means(acc.obs_total, acc.preds)
    for p in acc.preds:
        for h_s in p.forecast_h_s:
            recent.setdefault(h_s, [])
            fc.setdefault(h_s, [])
            pers.setdefault(h_s, [])
            hind.setdefault(h_s, [])
            cov.setdefault(h_s, [])
            width.setdefault(h_s, [])
        if p.error is not None:
            whole.append(p.error)
            if p.t * p.dt_s >= warmup_s:
                after.append(p.error)
        now = p.m + p.n
        if p.t * p.dt_s >= warmup_s:
            for h_s, f in zip(p.forecast_h_s, p.forecast_total, strict=False):
                target = acc.obs_total.get(p.t + round(h_s / p.dt_s))
                if target is not None and target > 0:
                    fc[h_s].append(abs(f - target) / target)
                    pers[h_s].append(abs(now - target) / target)
                    recent[h_s].append(abs(mean_at[p.t] - target) / target)
            for h_s, lo, hi in zip(p.forecast_h_s, p.forecast_lo, p.forecast_hi, strict=False):
                target = acc.obs_total.get(p.t + round(h_s / p.dt_s))
                if target is not None and target > 0:  # the pairs the errors are scored on
                    cov[h_s].append(float(lo <= target <= hi))
                    width[h_s].append(hi - lo)
        if now > 0:
            for h_s, v in zip(p.forecast_h_s, p.verified_total, strict=False):
                if v is not None:
                    hind[h_s].append(abs(v - now) / now)
    return {
        "error": _error(whole, after, fc, pers, hind, warmup_s, cov, width, recent),
        "fc": fc,
        "recent": recent,
        "cov": cov,
        "width": width,
        "pers": pers,
        "hind": hind,
        "whole": whole,
        "after": after,
    }


class Summarizer:
    """:func:`summarize` one message at a time: :meth:`add` each (kind, payload) in recording
    order, then :meth:`result`. ``hqm run`` feeds one live while the run goes on and uses it
    only once the recording read back holds the very same payloads (see ``app/run.py``)."""

    def __init__(self) -> None:
        self.secs: dict[str, _Acc] = {}
        self.counts: dict[str, int] = {}
        self.undecodable = 0

    def add(self, kind: str, payload: bytes) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind not in ("obs", "pred", "params", "policy"):
            return
        try:
            msg = decode(payload, expected=kind)
        except MessageError:
            self.undecodable += 1
            return
        acc = self.secs.setdefault(msg.section, _Acc())
        acc.counts[kind] = acc.counts.get(kind, 0) + 1
        if isinstance(msg, Obs):
            acc.obs += 1
            acc.obs_total[msg.t] = msg.m + msg.n
            acc.nominal_T_s = msg.nominal_T_s
        elif isinstance(msg, Pred):
            acc.preds.append(msg)
        elif isinstance(msg, Params):
            acc.params = msg
        elif isinstance(msg, Policy):
            acc.policy = msg
            if msg.delta_star_s is not None:
                acc.delta.append(msg.delta_star_s)

    def result(
        self,
        *,
        scenario: str | None = None,
        duration_s: float | None = None,
        seed: int | None = None,
        warmup_s: float = WARMUP_S,
        counts: dict[str, int] | None = None,
    ) -> dict[str, Any]:
        """The summary; ``counts``: the messages per kind, in the order of their first
        appearance, to report instead of those added (``hqm run``: the read-back's)."""
        return _result(
            self.secs,
            self.counts if counts is None else counts,
            self.undecodable,
            scenario=scenario,
            duration_s=duration_s,
            seed=seed,
            warmup_s=warmup_s,
        )


def summarize(
    messages: Iterable[tuple[str, bytes]],
    *,
    scenario: str | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    warmup_s: float = WARMUP_S,
) -> dict[str, Any]:
    """Build the summary from (kind, payload) pairs in recording order."""
    acc = Summarizer()
    for kind, payload in messages:
        acc.add(kind, payload)
    return acc.result(scenario=scenario, duration_s=duration_s, seed=seed, warmup_s=warmup_s)


def _result(
    secs: dict[str, _Acc],
    counts: dict[str, int],
    undecodable: int,
    *,
    scenario: str | None,
    duration_s: float | None,
    seed: int | None,
    warmup_s: float,
) -> dict[str, Any]:
    per: dict[str, Any] = {}
    whole: list[float] = []
    after: list[float] = []
    pooled: dict[str, dict[int, list[float]]] = {
        k: {} for k in ("fc", "pers", "hind", "cov", "width", "recent")
    }
    for name, acc in sorted(secs.items()):
        f = _section_figures(acc, warmup_s)
        whole += f["whole"]
        after += f["after"]
        for which, by_h in pooled.items():
            for h, v in f[which].items():
                by_h.setdefault(h, []).extend(v)
        per[name] = {"error": f["error"], **_theta_policy(acc), "messages": acc.counts}
    err = _error(
        whole,
        after,
        *(pooled[k] for k in ("fc", "pers", "hind")),
        warmup_s,
        pooled["cov"],
        pooled["width"],
        pooled["recent"],
    )
    first = secs[min(secs)] if secs else _Acc()
    out: dict[str, Any] = {
        "schema": SCHEMA,
        "hqm_version": _hqm_version(),
        "about": ABOUT,
        "scenario": scenario,
        "duration_s": duration_s,
        "seed": seed,
        "error": err,
        **_theta_policy(first),
        "messages": {k: counts.get(k, 0) for k in ("obs", "pred", "params", "policy")}
        | {k: v for k, v in counts.items() if k not in ("obs", "pred", "params", "policy")},
        "undecodable": undecodable,
    }
    if len(per) > 1:  # one section: its figures are the top-level ones, not repeated
        out["sections"] = per
    return out


def _hqm_version() -> str:
    try:
        return importlib.metadata.version("hqm-twin")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a bare checkout
        return "unknown"


def _theta_policy(acc: _Acc) -> dict[str, Any]:
    p, pol = acc.params, acc.policy
    theta = (
        {"T_s": p.T_s, "rho": p.rho, "F_veh_per_h": p.F_veh_per_h, "gamma": p.gamma}
        if p
        else {"T_s": None, "rho": None, "F_veh_per_h": None, "gamma": None}
    )
    d = sorted(acc.delta[len(acc.delta) // 2 :])  # second half of the run
    spread = None
    if d:
        spread = {
            "p10": d[int(0.1 * (len(d) - 1))],
            "median": d[(len(d) - 1) // 2],
            "p90": d[int(0.9 * (len(d) - 1))],
        }
    return {
        "theta": theta,
        "nominal_T_s": acc.nominal_T_s,
        "delta_star_s": pol.delta_star_s if pol else None,
        "delta_star_finite": pol.finite if pol else None,
        "delta_star_second_half": spread,
        "b_veh_per_h": pol.b_veh_per_h if pol else None,
    }


def clean_json(x: Any) -> Any:
    """x with non-finite floats as None, numpy scalars as Python ones, keys as strings."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): clean_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [clean_json(v) for v in x]
    if isinstance(x, np.generic):
        return clean_json(x.item())
    return x


def dumps(summary: dict[str, Any]) -> str:
    return json.dumps(clean_json(summary), indent=2) + "\n"
