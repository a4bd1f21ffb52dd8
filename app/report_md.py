"""REPORT.md for ``hqm report``: the main table (ours beside the paper's) and the sections.

:func:`main_table` builds the table's rows from the aggregated results; every row carries
the numbers its cells show (``values``: ``[value, decimals]`` pairs per column), so a test
can parse REPORT.md and check each figure against ``results.json``. :func:`render` writes the
whole report.
"""

from __future__ import annotations

import math
import re
from typing import Any

from hqm_twin.twin.hqm import NOMINAL, PAPER_LEARNED, Theta


def _theta(th: Theta) -> str:
    return f"{th.T_s:g} s / {th.F_veh_per_h:g} veh/h / {th.gamma:g} / {th.rho:g}"


PAPER = {
    "err_stationary": "14.6 %",
    "err_nonstationary": "24.38 % (mostly the first 400 s)",
    "theta_stationary": f"{_theta(PAPER_LEARNED)} (nominal {_theta(NOMINAL)})",
    "delta_star": "4.4 s",
    "sim_opt": "4.5 s",
}
TARGET = {"stationary": 0.10, "nonstationary": 0.08}
DEMAND_LABEL = {
    "stationary": "paper's demand",
    "low": "low demand",
    "moderate": "PAPER.md's moderate demand",
}
COLUMNS = (
    "figure",
    "paper",
    "ours (hqm run defaults)",
    "paper's trainer, full J₁ (what-if)",
    "paper's trainer, windowed J₁ (what-if)",
)


def _f(x: float | None, d: int) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{d}f}"


class _Cell:
    """A cell's text and the numbers shown in it."""

    def __init__(self) -> None:
        self.parts: list[str] = []
        self.values: list[list[float | int]] = []

    def num(self, x: float | None, d: int, scale: float = 1.0) -> _Cell:
        if x is None or not math.isfinite(x):
            self.parts.append("—")
        else:
            self.parts.append(f"{scale * x:.{d}f}")
            self.values.append([scale * x, d])
        return self

    def pm(self, ms: dict[str, Any], d: int, scale: float = 1.0, unit: str = "") -> _Cell:
        if ms.get("mean") is None:
            return self.text("—")
        self.num(ms["mean"], d, scale)
        self.text(" ± ")
        self.num(ms["sd"], d, scale)
        return self.text(unit)

    def text(self, s: str) -> _Cell:
        self.parts.append(s)
        return self

    def as_dict(self) -> dict[str, Any]:
        return {"text": "".join(self.parts) or "—", "values": self.values}


VARIANTS = ("defaults", "paper", "paper_windowed")
VNAME = {"defaults": "defaults", "paper": "paper, full J₁", "paper_windowed": "paper, windowed J₁"}


def _row(key: str, figure: str, paper: str, make: Any) -> dict[str, Any]:
    """One table row; ``make(var) -> _Cell`` builds the cell of each trainer variant."""
    return {
        "key": key,
        "figure": figure,
        "paper": paper,
        "cells": {v: make(v).as_dict() for v in VARIANTS},
    }


def _theta_cell(th: dict[str, Any]) -> _Cell:
    c = _Cell()
    c.pm(th["T_s"], 1, unit=" s / ").pm(th["F_veh_per_h"], 0, unit=" veh/h / ")
    return c.pm(th["gamma"], 2, unit=" / ").pm(th["rho"], 2)


def _dstar_cell(ds: dict[str, Any]) -> _Cell:
    c = _Cell().num(ds.get("median_of_medians_s"), 2).text(" s (p10–p90 ")
    return c.num(ds.get("p10_min_s"), 2).text("–").num(ds.get("p90_max_s"), 2).text(" s)")


def main_table(results: dict[str, Any]) -> list[dict[str, Any]]:
    agg = results["aggregate"]
    rows: list[dict[str, Any]] = []
    label = {"stationary": "stationary", "nonstationary": "non-stationary"}
    for n in ("stationary", "nonstationary"):
        if n not in agg:
            continue
        a = agg[n]
        for k, what in (("whole_run", "whole run"), ("after_warmup", "after the first 400 s")):
            paper = PAPER[f"err_{n}"] if k == "whole_run" else "—"
            rows.append(
                _row(
                    f"err_{k}_{n}",
                    f"nowcast error, {what}, {label[n]}",
                    paper,
                    lambda v, a=a, k=k: _Cell().pm(a[v]["error"][k], 2, 100, " %"),
                )
            )
    for n in ("stationary", "nonstationary"):
        if n not in agg:
            continue
        a = agg[n]
        for h in (60, 300):

            def fc(var: str, a: dict = a, h: int = h) -> _Cell:
                c = _Cell().pm(a[var]["error"][f"forecast_{h}s"], 2, 100, " %")
                c.text(" (persistence ")
                return c.pm(a[var]["error"][f"persistence_{h}s"], 2, 100, " %").text(")")

            rows.append(
                _row(
                    f"forecast_{h}s_{n}",
                    f"forecast error {h} s ahead, {label[n]}",
                    "—",
                    fc,
                )
            )
    for n in ("stationary", "nonstationary"):
        if n not in agg:
            continue
        a = agg[n]
        rows.append(
            _row(
                f"theta_{n}",
                f"learned T / F / γ / ρ (median over the 2nd half), {label[n]}",
                PAPER["theta_stationary"] if n == "stationary" else "T tracks L/v(t)",
                lambda v, a=a: _theta_cell(a[v]["theta_second_half"]),
            )
        )
    if "nonstationary" in agg:
        a = agg["nonstationary"]
        rows.append(
            _row(
                "T_corr_nonstationary",
                "correlation of learned T with L/v(t), non-stationary",
                "tracks (no figure)",
                lambda v, a=a: _Cell().pm(a[v]["T_corr"], 2),
            )
        )
    for n, sw in results.get("sweeps", {}).items():
        if n not in agg:
            continue
        a = agg[n]
        demand = DEMAND_LABEL.get(n, n)
        rows.append(
            _row(
                f"delta_star_{n}",
                f"model headway Δ* = (l/γ)/(F−b), 2nd half, {demand}",
                PAPER["delta_star"] if n == "stationary" else "—",
                lambda v, a=a: _dstar_cell(a[v]["delta_star"]),
            )
        )
        opt = sw["optimum"]
        c = _Cell()
        if opt:
            b = opt["bootstrap"]
            c.num(opt["delta_s"], 2).text(" s (bootstrap ").num(b["lo_s"], 2).text("–")
            c.num(b["hi_s"], 2).text(" s; not significantly worse: ")
            for i, d in enumerate(opt["indistinguishable_s"]):
                c.text(", " if i else "").num(d, 0)
            c.text(f" s; {sw['replications']} reps)")
        else:
            c.text("—")
        rows.append(
            _row(
                f"sim_opt_{n}",
                f"simulated optimal headway (sweep, average delay), {demand}",
                PAPER["sim_opt"] if n == "stationary" else "—",
                lambda v, c=c: c if v == "defaults" else _Cell().text("(same SUMO sweep)"),
            )
        )
        inside = sw["twin_in_interval"]
        yn = f"{_yn(inside['bootstrap'])} / {_yn(inside['indistinguishable'])}"
        rows.append(
            _row(
                f"delta_star_inside_{n}",
                f"Δ* inside the optimum's interval (bootstrap / n.s. set), {demand}",
                "yes (4.4 vs 4.5 s)" if n == "stationary" else "—",
                lambda v, t=yn: _Cell().text(t if v == "defaults" else "—"),
            )
        )
    for n in agg:
        if n in ("stationary", "nonstationary"):
            continue
        a = agg[n]
        rows.append(
            _row(
                f"err_whole_run_{n}",
                f"nowcast error, whole run, {n} (not in the paper)",
                "—",
                lambda v, a=a: _Cell().pm(a[v]["error"]["whole_run"], 2, 100, " %"),
            )
        )
    return rows


def _g(x: float) -> str:
    return f"{x:g}"


def _yn(x: bool | None) -> str:
    return "—" if x is None else ("yes" if x else "no")


def table_md(rows: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        cells = [r["figure"], r["paper"], *(r["cells"][v]["text"] for v in VARIANTS)]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


NUM_RE = re.compile(r"-?\d+(?:\.\d+)?")


def parse_table(md: str) -> dict[str, list[str]]:
    """The main table of a REPORT.md: figure -> its cells (for tests and tools)."""
    out: dict[str, list[str]] = {}
    lines = md.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.startswith("| " + COLUMNS[0]))
    except StopIteration:
        return out
    for ln in lines[start + 2 :]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        out[cells[0]] = cells[1:]
    return out


# --------------------------------------------------------------------------- the document


def _pm(ms: dict[str, Any] | None, d: int = 2, scale: float = 1.0, unit: str = "") -> str:
    if not ms or ms.get("mean") is None:
        return "—"
    return f"{scale * ms['mean']:.{d}f} ± {scale * ms['sd']:.{d}f}{unit}"


def _errors_section(results: dict[str, Any]) -> list[str]:
    agg = results["aggregate"]
    out = [
        "## 1. Prediction errors in every scenario",
        "",
        "Mean ± standard deviation over the seeds; errors in % of the total count m+n.",
        "",
        "| scenario | variant | whole run | after 400 s | forecast 60 s | persistence 60 s "
        "| forecast 300 s | persistence 300 s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n, a in agg.items():
        for var in VARIANTS:
            vname = VNAME[var]
            e = a[var]["error"]
            cells = [_pm(e[k], 2, 100) for k in (
                "whole_run", "after_warmup", "forecast_60s", "persistence_60s",
                "forecast_300s", "persistence_300s",
            )]  # fmt: skip
            out.append(f"| {n} | {vname} | " + " | ".join(cells) + " |")
    out += [
        "",
        "Per seed, whole-run nowcast error in % (defaults / paper's trainer full J₁ "
        "/ windowed J₁):",
        "",
    ]
    out += ["| scenario | " + " | ".join(f"seed {s}" for s in results["options"]["seeds"]) + " |"]
    out += ["|---|" + "---|" * len(results["options"]["seeds"])]
    for n in agg:
        cells = []
        for s in results["options"]["seeds"]:
            r = next((r for r in results["runs"] if r["scenario"] == n and r["seed"] == s), None)
            if r is None:
                cells.append("—")
                continue
            es = [r[v]["error"]["whole_run"] for v in VARIANTS]
            cells.append(" / ".join(_f(None if e is None else 100 * e, 2) for e in es))
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    return out


def _forecast_section(results: dict[str, Any]) -> list[str]:
    """The published forecast against persistence and the hindcast, with its intervals."""
    agg = results["aggregate"]
    out = [
        "## 1b. The published forecast and its 90 % interval",
        "",
        "What the twin published at t for t+H against m+n at t+H, issue times after 400 s; "
        "persistence and the recent mean (m+n over the last 300 s up to t) on the same pairs; "
        "the hindcast (the state and θ of t−H run forward with "
        "the inflows that then arrived: it knows the future inflows, so it is no forecast) "
        "for comparison. Coverage: share of those pairs inside [forecast_lo, forecast_hi] "
        "(nominal 90 %); width in vehicles. Mean ± sd over the seeds.",
        "",
        "| scenario | variant | H | forecast | persistence | gain | recent mean | hindcast "
        "| coverage | width [veh] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, a in agg.items():
        for var in VARIANTS:
            e = a[var]["error"]
            for h in (60, 300):
                fc, pers = e.get(f"forecast_{h}s") or {}, e.get(f"persistence_{h}s") or {}
                f, p = fc.get("mean"), pers.get("mean")
                gain = "—" if f is None or not p else f"{100 * (1 - f / p):+.1f} %"
                cells = [
                    _pm(e.get(f"forecast_{h}s"), 2, 100, " %"),
                    _pm(e.get(f"persistence_{h}s"), 2, 100, " %"),
                    gain,
                    _pm(e.get(f"recent_mean_{h}s"), 2, 100, " %"),
                    _pm(e.get(f"hindcast_{h}s"), 2, 100, " %"),
                    _pm(e.get(f"coverage_{h}s"), 1, 100, " %"),
                    _pm(e.get(f"width_{h}s"), 0),
                ]
                out.append(f"| {n} | {VNAME[var]} | {h} s | " + " | ".join(cells) + " |")
    return out


def _theta_section(results: dict[str, Any]) -> list[str]:
    agg = results["aggregate"]
    out = [
        "## 2. Learned parameters",
        "",
        "θ at the end of the run and the median of θ over the second half (mean ± sd over "
        "seeds); nominal T = L/v (mean over the second half).",
        "",
        "| scenario | variant | T end [s] | T 2nd half [s] | nominal L/v [s] | F end [veh/h] "
        "| γ end | ρ end | corr(T, L/v) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n, a in agg.items():
        for var in VARIANTS:
            vname = VNAME[var]
            v = a[var]
            out.append(
                f"| {n} | {vname} | {_pm(v['theta']['T_s'], 1)} | "
                f"{_pm(v['theta_second_half']['T_s'], 1)} | {_pm(v['nominal_T_s'], 1)} | "
                f"{_pm(v['theta']['F_veh_per_h'], 0)} | {_pm(v['theta']['gamma'], 2)} | "
                f"{_pm(v['theta']['rho'], 2)} | {_pm(v['T_corr'], 2)} |"
            )
    return out


def _sweep_section(results: dict[str, Any]) -> list[str]:
    out = ["## 3. Headway: the twin's Δ* against the simulated optimum", ""]
    for n, sw in results.get("sweeps", {}).items():
        dem = sw["demand"]
        st = sw["stats"]["by_class"]
        rows_all = st["all"]["rows"]
        opt = sw["optimum"]
        out += [
            f"### {n}: {dem['human_veh_per_h']:.0f} + {dem['cav_veh_per_h']:.0f} veh/h "
            f"(non-CAV + CAV, platoons of {dem['platoon_size']})",
            "",
            f"{sw['replications']} replications (seeds {sw['seeds'][0]}–{sw['seeds'][-1]}, the "
            f"same at every Δ), {sw['duration_s']:.0f} s of demand each, {sw['runs_total']} SUMO "
            f"runs; collisions {sw['collisions']}, teleports {sw['teleports']}, vehicles not "
            f"arrived {sw['unfinished']}. Delay = trip delay (insertion wait + time loss) in s, "
            "mean ± 95 % t-interval; differences are paired (same seed).",
            "",
            "| Δ [s] | all | human | CAV | all − Δ=" + f"{st['all']['reference_delta_s']:g}"
            " | all − best | argmin share |",
            "|---|---|---|---|---|---|---|",
        ]
        share = (opt or {}).get("bootstrap", {}).get("share", {})
        for i, r in enumerate(rows_all):
            h, c = st["human"]["rows"][i], st["cav"]["rows"][i]
            mark = " **(best)**" if opt and r["delta_s"] == opt["delta_s"] else ""
            out.append(
                f"| {r['delta_s']:g}{mark} | {_f(r['mean_s'], 2)} ± {_f(r['ci95_s'], 2)} | "
                f"{_f(h['mean_s'], 2)} ± {_f(h['ci95_s'], 2)} | "
                f"{_f(c['mean_s'], 2)} ± {_f(c['ci95_s'], 2)} | "
                f"{_f(r['diff_vs_ref_s'], 2)} ± {_f(r['diff_ci95_s'], 2)} | "
                f"{_f(r.get('diff_vs_best_s'), 2)} ± {_f(r.get('diff_vs_best_ci95_s'), 2)} | "
                f"{100 * share.get(_g(r['delta_s']), 0.0):.0f} % |"
            )
        out.append("")
        if opt:
            b = opt["bootstrap"]
            ins = sw["twin_in_interval"]
            ds = sw["twin_delta_star_s"]
            nsw = ", ".join(f"{d:g}" for d in opt["indistinguishable_s"])
            worse = [
                r["delta_s"]
                for r in rows_all
                if r["diff_ci95_s"] is not None
                and r["diff_vs_ref_s"] is not None
                and r["diff_vs_ref_s"] - r["diff_ci95_s"] > 0
            ]
            worse_txt = ", ".join(f"{d:g}" for d in worse) or "none"
            out.append(
                f"Simulated optimum: Δ = {opt['delta_s']:g} s (mean delay {opt['mean_s']:.2f} s); "
                f"bootstrap 95 % interval of the argmin {b['lo_s']:g}–{b['hi_s']:g} s; Δ not "
                f"significantly worse than the best (paired 95 %): {nsw} s; Δ with a delay "
                f"significantly above Δ = {st['all']['reference_delta_s']:g} (paired 95 %): "
                f"{worse_txt} s. "
                f"Twin (defaults, {len(results['options']['seeds'])} seeds, no control): Δ* = "
                f"{_f(ds, 2)} s (p10–p90 over the second half, all seeds: "
                f"{_f(sw['twin_delta_star_p10_s'], 2)}–{_f(sw['twin_delta_star_p90_s'], 2)} s): "
                f"inside the bootstrap interval: **{_yn(ins['bootstrap'])}**, inside the "
                f"not-significantly-worse set: **{_yn(ins['indistinguishable'])}**."
            )
        out.append("")
    return out


def _verdicts(results: dict[str, Any]) -> list[str]:
    agg = results["aggregate"]
    out = ["## 5. What holds and what does not", ""]
    nseeds = len(results["options"]["seeds"])
    for n, tgt in TARGET.items():
        if n not in agg:
            continue
        e = agg[n]["defaults"]["error"]["whole_run"]
        if e["mean"] is None:
            continue
        ok = e["mean"] <= tgt
        paper = 0.146 if n == "stationary" else 0.2438
        out.append(
            f"- {n}: whole-run nowcast error {100 * e['mean']:.2f} ± {100 * e['sd']:.2f} % over "
            f"{nseeds} seeds (worst seed {100 * e['max']:.2f} %) — target ≤ {100 * tgt:.0f} %: "
            f"**{'met' if ok else 'NOT met'}**; paper {100 * paper:.2f} %: "
            f"**{'beaten' if e['mean'] < paper else 'not beaten'}**."
        )
    for n, a in agg.items():
        d = a["defaults"]["error"]
        f3, p3 = d["forecast_300s"]["mean"], d["persistence_300s"]["mean"]
        if f3 is not None and p3 is not None:
            out.append(
                f"- {n}: 300-s forecast {100 * f3:.2f} % vs persistence {100 * p3:.2f} % — the "
                f"forecast is {'better' if f3 < p3 else 'NOT better'} than persistence."
            )
    for n, sw in results.get("sweeps", {}).items():
        ins = sw["twin_in_interval"]
        out.append(
            f"- sweep {n}: Δ* inside the simulated optimum's bootstrap interval: "
            f"{_yn(ins['bootstrap'])}; inside the not-significantly-worse set: "
            f"{_yn(ins['indistinguishable'])}."
        )
    if nseeds < 3:
        out.append(f"- only {nseeds} seed(s): a configuration for tests, not a result.")
    return out


METHOD = """\
## Method

- **Runs** are the full main job (`hqm run`: SUMO/libsumo publisher → zenoh → online twin →
  MCAP recorder), trainer defaults (J₂, α = 0.99, fast windowed cost, work-conserving
  discharge), the same configuration in every scenario. **The paper's trainer**: the same
  recordings replayed through `TrainerConfig.paper()` (J₁ and the faithful `paper` discharge
  rule, in which a platoon leaves once the capacity accumulated while it waits reaches l/γ;
  the full-history J₁ of the paper's Algorithm 1, `mode = exact`) and the same in the fast
  mode, where J₁ becomes a 600-s sliding-window mean; no SUMO involved.
- **Errors** (DESIGN.md): mean over t of |(m̂+n̂) − (m+n)| / (m+n), steps with m+n = 0 left
  out; nowcast = the model at t with θ*(t) on the trajectory its cost is evaluated on.
  Forecast H s ahead: what the twin published at t for t+H (twin/forecast.py: the HQM from
  its nowcast state with 900-s EWMA inflows, blended with persistence and a 900-s level by an
  exponentially weighted aggregation; 90 % interval from split-conformal scores with
  adaptive conformal inference); persistence: m+n stays as it was H s before.
- **Δ*** = (l/γ)/(F − b) with the learned γ and F and the CAV inflow b measured over the last
  600 s, taken as the median over the second half of each run (its p10–p90 over all seeds is
  the spread); the twin runs without control (Δ = 0).
- **Sweep**: SUMO with the headway controller at each Δ; common random numbers (replication
  r uses seed r+1 at every Δ); delay of every demanded vehicle = SUMO tripinfo
  `departDelay + timeLoss` (the controller slows platoons upstream of the section, so a
  section-only delay would miss its cost; the section-only figure is in the CSV too); each run
  goes on after the demand ends until the road is empty. Optimum = argmin of the mean;
  interval = bootstrap over replications (resampled jointly at every Δ) of the argmin, and
  the set of Δ whose paired difference to the best is not significant at 95 % (no
  multiplicity correction, so a generous set). The grid is discrete: Δ* counts as inside an
  interval when it lies within half a grid step of it.
- **Budget**: 2 cores shared with other work. A finer Δ grid buys resolution the noise does
  not allow; a coarser grid with more replications resolves more (see the intervals).
"""


def _roads(results: dict[str, Any]) -> str:
    """ ", road before the section 9500 m" (per scenario where they differ; "" if unknown)."""
    ups = {n: sc.get("upstream_m") for n, sc in results.get("scenarios", {}).items()}
    vals = sorted({u for u in ups.values() if u is not None})
    if not vals:
        return ""
    if len(vals) == 1 and None not in ups.values():
        return f", road before the section (`road.upstream_m`) {vals[0]:g} m"
    return ", road before the section (`road.upstream_m`) " + ", ".join(
        f"{n} {u:g} m" for n, u in ups.items() if u is not None
    )


def render(results: dict[str, Any]) -> str:
    opts = results["options"]
    comp = results["compute"]
    seeds = opts["seeds"]
    dur = "scenario's own (7200 s)" if opts["duration_s"] is None else f"{opts['duration_s']:g} s"
    sdur = opts["sweep_duration_s"] or opts["duration_s"]
    lines = [
        "# hqm-twin — reproducing the hybrid queuing model paper on SUMO",
        "",
        f"Made by `{results['command'] or 'hqm report'}` on {results['created_utc']} UTC. "
        f"Runs: seeds {', '.join(map(str, seeds))}, duration {dur}{_roads(results)}; sweeps: Δ ∈ "
        f"{{{', '.join(f'{d:g}' for d in opts['deltas_s'])}}} s, replications "
        + ", ".join(f"{n} {sw['replications']}" for n, sw in results.get("sweeps", {}).items())
        + ", demand "
        f"{'7200 s' if sdur is None else f'{sdur:g} s'} per run. Compute, summed over the "
        f"records (whichever invocation made them; 2 workers on 2 shared cores): `hqm run`s "
        f"{comp['hqm_run_wall_s']:.0f} s, sweep SUMO runs {comp['sweep_run_wall_s']:.0f} s "
        f"({sum(sw['runs_total'] for sw in results.get('sweeps', {}).values())} runs); this "
        f"invocation {comp['total_wall_s']:.0f} s wall ({comp['runs_reused']} of "
        f"{len(results['runs'])} runs and "
        f"{sum(sw['runs_reused'] for sw in results.get('sweeps', {}).values())} sweep runs "
        "reused).",
        "",
        "## The table: ours beside the paper's",
        "",
        "*ours* = `hqm run` defaults (J₂, α = 0.99, work-conserving discharge); the paper's "
        "trainer = what-if replays of the same recordings with `TrainerConfig.paper()` (the "
        "full-history J₁ of Algorithm 1 + the paper's discharge rule), and the same in the "
        "fast mode (J₁ over a 600-s sliding window). Mean ± sd "
        f"over {len(seeds)} seed(s).",
        "",
        table_md(results["table"]),
        "",
    ]
    lines += [*_errors_section(results), ""]
    lines += [*_forecast_section(results), ""]
    lines += [*_theta_section(results), ""]
    lines += _sweep_section(results)
    figs = results.get("figures", {})
    lines += ["## 4. Figures", ""]
    for name, cap in (
        ("counts", "Total vehicles on the section m+n: SUMO against the twin's nowcast "
                   "(defaults and paper variant), first seed."),
        ("forecast", "The published forecast for t+H, drawn at t+H, with its 90 % interval as "
                     "a band, against SUMO's m+n; 60 s and 300 s ahead, first seed."),
        ("theta_T", "Learned traverse time T against its nominal L/v(t), every seed."),
        ("sweep", "Average trip delay against the platoon headway Δ (95 % intervals), paired "
                  "difference to Δ = 0, the simulated optimum's interval and the twin's Δ*."),
    ):  # fmt: skip
        if name in figs:
            lines += [f"![{name}]({figs[name]})", "", cap, ""]
    lines += [*_verdicts(results), "", METHOD]
    return "\n".join(lines)


def print_table(results: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="hqm report — ours beside the paper's")
    for c in COLUMNS:
        t.add_column(c)
    for r in results["table"]:
        t.add_row(r["figure"], r["paper"], *(r["cells"][v]["text"] for v in VARIANTS))
    Console().print(t)
