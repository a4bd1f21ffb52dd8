"""``hqm report``: reproduce the paper's table and figures, and set ours beside them.

What it runs (``--out DIR``):

1. ``hqm run`` (the full main job: SUMO publisher + twin + recorder over zenoh, trainer
   defaults) on the stationary and non-stationary scenarios of the paper and on the three
   extra scenarios (``EXTRA_SCENARIOS``: ``moderate``, ``low`` and ``long``, package data in
   ``publishers/scenarios/more/``, copied into ``DIR/scenarios/``), each for every seed
   (``--seeds``, at least 3 for the real report: mean ± spread, never one lucky run).
2. For every recording, what-if replays with the paper's own trainer
   (:meth:`hqm_twin.twin.trainer.TrainerConfig.paper`: the full-history J₁ of Algorithm 1
   and the faithful discharge rule) and with the same in the fast mode (J₁ as a 600-s
   sliding window), which cost no SUMO run (:func:`hqm_twin.replay.verb.what_if`).
3. The headway sweep (:mod:`hqm_twin.sweep`) at three demands (``SWEEP_SCENARIOS``: the
   paper's congested ``stationary``, ``low`` below saturation and ``moderate``), to set the
   twin's Δ* beside the simulated optimum.
4. ``DIR/REPORT.md`` with the table (ours against the paper's), ``DIR/*.png`` figures
   (matplotlib, Agg), ``DIR/results.json`` (every figure the report shows, and the per-run
   summaries they come from) and ``DIR/runs.csv`` (one row per run and variant).

Everything is resumable: a run whose ``DIR/runs/<scenario>-s<seed>/report_key.json`` matches
(same scenario content, duration, seed, drawn demand and trainer configs) is read back
instead of run again, and the sweeps resume from their ``runs.jsonl``. So an
``hqm sweep --out DIR/sweep-...`` started earlier with the same settings feeds the report.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hqm_twin import report_figures, report_forecast, report_md, report_platoons
from hqm_twin.bus import session as bus
from hqm_twin.publishers import demand
from hqm_twin.publishers.scenario import SCENARIO_DIR, load_scenario
from hqm_twin.replay.summary import clean_json
from hqm_twin.replay.verb import what_if
from hqm_twin.report_md import print_table
from hqm_twin.report_series import extract_series, mean_sd
from hqm_twin.run import RunOptions, run
from hqm_twin.sweep import (
    SweepOptions,
    contains,
    demand_fingerprint,
    parse_deltas,
    pool_imap,
    run_sweep,
    scenario_fingerprint,
)
from hqm_twin.twin.core import TwinConfig
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.trainer import TrainerConfig

MAIN_SCENARIOS = ("stationary", "nonstationary")
# the trainer variants of every run: the defaults (the recorded run itself), the paper's own
# trainer (TrainerConfig.paper(): full-history J1 of Algorithm 1, the paper's discharge rule),
# and the same in the fast mode, where J1 becomes a 600-s sliding-window mean
VARIANTS = ("defaults", "paper", "paper_windowed")
EXTRA_SCENARIOS = ("moderate", "low", "long")
# The extra scenarios' one home: package data beside the shipped two (not shipped by name).
#  - moderate: the paper's road at PAPER.md's "moderate" 3700 + 1400 veh/h (on this testbed
#    it queues about as often as the shipped stationary case: a second demand near saturation);
#  - low: 3240 + 1260 veh/h, clearly below saturation (no standing queue);
#  - long: a case the paper does not have (longer section, lower speed, smaller platoons, more
#    CAVs), run with the trainer defaults to show that nothing is tuned per scenario.
EXTRA_SCENARIO_DIR = SCENARIO_DIR / "more"
# the sweep demands: the paper's (stationary), one clearly below saturation, PAPER.md's moderate
SWEEP_SCENARIOS = ("stationary", "low", "moderate")


@dataclass
class ReportOptions:
    out: Path = Path("report")
    seeds: tuple[int, ...] = (1, 2, 3)
    duration_s: float | None = None  # None: the scenarios' own (7200 s)
    sweep_duration_s: float | None = None  # None: as duration_s
    upstream_m: float | None = None  # road.upstream_m of every run and sweep; None: the files'
    deltas: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
    replications: int = 8  # moderate-demand sweep
    congested_replications: int | None = None  # stationary sweep (None: as replications)
    sweep_replications: dict[str, int] = field(default_factory=dict)  # per sweep, overrides
    drain_s: float = 1800.0
    jobs: int = 2
    extra_scenarios: tuple[str, ...] = EXTRA_SCENARIOS
    progress: bool = True
    command: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- one run


def variant_configs() -> dict[str, Any]:
    """The what-if trainer variants of every run (name -> TrainerConfig)."""
    from dataclasses import replace

    paper = TrainerConfig.paper()
    return {"paper": paper, "paper_windowed": replace(paper, mode="fast")}


def _run_key(scenario: Any, duration_s: float, seed: int) -> dict[str, Any]:
    """What the recorded run depends on (the what-if variants have keys of their own)."""

    drawn = demand.draw(scenario.with_overrides(duration_s=duration_s, seed=seed))
    return {
        "scenario": scenario.name,
        "fingerprint": scenario_fingerprint(scenario),
        "demand": demand_fingerprint(drawn),
        "duration_s": duration_s,
        "seed": seed,
        "defaults": TrainerConfig().to_dict(),
    }


def _second_half_theta(series: dict[str, np.ndarray]) -> dict[str, float | None]:
    n = len(series["T_s"])
    if n == 0:
        return {"T_s": None, "rho": None, "F_veh_per_h": None, "gamma": None}
    h = n // 2
    return {k: float(np.median(series[k][h:])) for k in ("T_s", "rho", "F_veh_per_h", "gamma")}


def _T_tracking(series: dict[str, np.ndarray]) -> dict[str, float | None]:
    """How learned T follows the nominal L/v(t): correlation and mean gap, second half."""
    T, tp = series["T_s"], series["params_t"]
    nom = dict(zip(series["obs_t"].tolist(), series["nominal_T_s"].tolist(), strict=False))
    if len(T) < 4:
        return {"corr": None, "mean_T_s": None, "mean_nominal_s": None}
    nominal = np.asarray([nom.get(int(t), math.nan) for t in tp])
    ok = np.isfinite(nominal)
    T, nominal = T[ok], nominal[ok]
    corr = None
    if T.size > 3 and np.std(T) > 0 and np.std(nominal) > 1e-9:
        corr = float(np.corrcoef(T, nominal)[0, 1])
    h = T.size // 2
    return {
        "corr": corr,
        "mean_T_s": float(T[h:].mean()) if T.size else None,
        "mean_nominal_s": float(nominal[h:].mean()) if T.size else None,
    }


def _compact(s: dict[str, Any], series: dict[str, np.ndarray]) -> dict[str, Any]:
    keep = (
        "error",
        "theta",
        "nominal_T_s",
        "delta_star_s",
        "delta_star_second_half",
        "b_veh_per_h",
        "wall_s",
        "complete",
        "checks",
        "messages",
    )
    out = {k: s.get(k) for k in keep}
    out["theta_second_half"] = _second_half_theta(series)
    out["T_tracking"] = _T_tracking(series)
    pub = s.get("publisher") or {}
    out["publisher"] = {
        k: pub.get(k) for k in ("vehicles_in", "collisions", "teleports", "queue") if k in pub
    }
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _norm(x: Any) -> Any:
    return json.loads(json.dumps(x))


def _migrate(out: Path) -> None:
    """Folders of an earlier layout: the what-if once stored as ``paper`` under the run key."""
    old = _read_json(out / "report_key.json")
    if not isinstance(old, dict) or "paper" not in old:
        return
    base = {k: v for k, v in old.items() if k != "paper"}
    moves = [("paper", "paper_legacy", old["paper"])]
    ex = _read_json(out / "paper_exact.key.json")
    if isinstance(ex, dict) and "variant" in ex:
        moves.append(("paper_exact", "paper", ex["variant"]))
    for src, dst, cfg in moves:
        for suffix in (".mcap", ".summary.json", "_series.npz"):
            f = out / f"{src}{suffix}"
            if f.is_file():
                f.replace(out / f"{dst}{suffix}")
        (out / f"{src}.key.json").unlink(missing_ok=True)
        (out / f"{dst}.key.json").write_text(json.dumps({**base, "variant": cfg}, indent=2))
    (out / "report_key.json").write_text(json.dumps(base, indent=2) + "\n")


def _find_variant(out: Path, vkey: dict[str, Any]) -> str | None:
    """The stem of any cached what-if in ``out`` made with exactly this key."""
    for kf in sorted(out.glob("*.key.json")):
        stem = kf.name[: -len(".key.json")]
        if _read_json(kf) == vkey and all(
            (out / f"{stem}{s}").is_file() for s in (".summary.json", "_series.npz")
        ):
            return stem
    return None


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """One scenario × seed: ``hqm run`` with the defaults + what-ifs with the paper's trainer.

    Top-level (spawned worker). Reuses the run folder when its key matches, and every
    what-if whose own key (the run key + the variant's trainer config) matches.
    """

    out = Path(task["out"])
    sc = load_scenario(task["scenario"]).with_overrides(upstream_m=task.get("upstream_m"))
    duration = task["duration_s"] if task["duration_s"] is not None else sc.duration_s
    key = _norm(_run_key(sc, duration, task["seed"]))
    key_path = out / "report_key.json"
    t0 = time.monotonic()
    if out.is_dir():
        _migrate(out)
    reused = (
        _read_json(key_path) == key
        and (out / "summary.json").is_file()
        and (out / "series.npz").is_file()
    )
    if not reused:
        key_path.unlink(missing_ok=True)
        for kf in out.glob("*.key.json"):
            kf.unlink()  # what-ifs of an older recording are stale
        ep = f"tcp/127.0.0.1:{bus.free_port()}"
        run(
            RunOptions(
                scenario=task["scenario"],
                duration_s=duration,
                upstream_m=task.get("upstream_m"),
                seed=task["seed"],
                out=out,
                rrd=False,
                progress=False,
                bus=bus.BusOptions(listen=(ep,)),
                run_id=f"{sc.name}-s{task['seed']}",
                force=True,  # a stale run in this folder (another key) is replaced
            )
        )
        np.savez_compressed(out / "series.npz", **extract_series(out / "run.mcap"))
        key_path.write_text(json.dumps(key, indent=2) + "\n")
    res: dict[str, Any] = {
        "scenario": sc.name,
        "seed": task["seed"],
        "duration_s": duration,
        "dir": str(out),
        "reused": reused,
    }
    with np.load(out / "series.npz") as z:
        series = {k: z[k] for k in z.files}
    res["defaults"] = _compact(json.loads((out / "summary.json").read_text()), series)
    for var, cfg in variant_configs().items():
        vkey = _norm({**key, "variant": cfg.to_dict()})
        stem = _find_variant(out, vkey)
        if stem is None:
            stem = var
            (out / f"{var}.key.json").unlink(missing_ok=True)
            what_if(
                out / "run.mcap",
                out / f"{var}.mcap",
                TwinConfig(trainer=cfg),
                note=f"hqm report: what-if {var}",
                force=True,  # a stale variant of this run folder is replaced
            )
            np.savez_compressed(out / f"{var}_series.npz", **extract_series(out / f"{var}.mcap"))
            (out / f"{var}.key.json").write_text(json.dumps(vkey, indent=2) + "\n")
        with np.load(out / f"{stem}_series.npz") as z:
            series = {k: z[k] for k in z.files}
        res[var] = _compact(json.loads((out / f"{stem}.summary.json").read_text()), series)
        res[var]["stem"] = stem
    res["wall_s"] = time.monotonic() - t0
    return res


def _pool_map(fn: Any, tasks: list[dict[str, Any]], jobs: int, progress: Any = None) -> list:
    out = []
    for r in pool_imap(fn, tasks, jobs, in_process_if_one=True):
        out.append(r)
        if progress:
            progress(r)
    return out


# --------------------------------------------------------------------------- aggregation


ERROR_KEYS = (
    "whole_run",
    "after_warmup",
    "forecast_60s",
    "persistence_60s",
    "forecast_300s",
    "persistence_300s",
    "hindcast_60s",
    "hindcast_300s",
    "coverage_60s",
    "width_60s",
    "coverage_300s",
    "width_300s",
    "recent_mean_60s",
    "recent_mean_300s",
)
THETA_KEYS = ("T_s", "rho", "F_veh_per_h", "gamma")


def aggregate(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per scenario and variant: mean ± sd over seeds of every error, θ and Δ* figure."""
    agg: dict[str, Any] = {}
    for name in dict.fromkeys(r["scenario"] for r in runs):  # in run order
        rs = sorted((r for r in runs if r["scenario"] == name), key=lambda r: r["seed"])
        agg[name] = {"seeds": [r["seed"] for r in rs]}
        for var in VARIANTS:
            a: dict[str, Any] = {"error": {}, "theta": {}, "theta_second_half": {}}
            for k in ERROR_KEYS:
                a["error"][k] = mean_sd([r[var]["error"].get(k) for r in rs])
            for k in THETA_KEYS:
                a["theta"][k] = mean_sd([r[var]["theta"].get(k) for r in rs])
                a["theta_second_half"][k] = mean_sd(
                    [r[var]["theta_second_half"].get(k) for r in rs]
                )
            med = [(r[var]["delta_star_second_half"] or {}).get("median") for r in rs]
            p10 = [(r[var]["delta_star_second_half"] or {}).get("p10") for r in rs]
            p90 = [(r[var]["delta_star_second_half"] or {}).get("p90") for r in rs]
            fin = [x for x in med if x is not None]
            a["delta_star"] = {
                "median_of_medians_s": float(np.median(fin)) if fin else None,
                "medians": mean_sd(med),
                "p10_min_s": min((x for x in p10 if x is not None), default=None),
                "p90_max_s": max((x for x in p90 if x is not None), default=None),
                "last": mean_sd([r[var]["delta_star_s"] for r in rs]),
                "b_veh_per_h": mean_sd([r[var]["b_veh_per_h"] for r in rs]),
            }
            a["T_corr"] = mean_sd([r[var]["T_tracking"]["corr"] for r in rs])
            a["nominal_T_s"] = mean_sd([r[var]["T_tracking"]["mean_nominal_s"] for r in rs])
            agg[name][var] = a
    return agg


# --------------------------------------------------------------------------- orchestration


def build_report(opts: ReportOptions) -> dict[str, Any]:

    t_start = time.monotonic()
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    extra_paths = write_scenarios(out / "scenarios")
    scen_path = {n: n for n in MAIN_SCENARIOS}
    scen_path.update({n: str(extra_paths[n]) for n in EXTRA_SCENARIOS})
    names = list(MAIN_SCENARIOS) + [n for n in opts.extra_scenarios if n in EXTRA_SCENARIOS]
    for n in SWEEP_SCENARIOS:
        if n not in names:
            names.append(n)  # its Δ* is needed beside its sweep
    say = _Say(opts.progress)

    # 1-2. the runs and their what-if replays (two at a time)
    tasks = [
        {
            "scenario": scen_path[n],
            "seed": s,
            "duration_s": opts.duration_s,
            "upstream_m": opts.upstream_m,
            "out": str(out / "runs" / f"{n}-s{s}"),
        }
        for n in names
        for s in opts.seeds
    ]
    say(f"hqm report: {len(tasks)} runs (defaults + paper variant what-if) into {out}/runs")
    t_runs = time.monotonic()
    runs = _pool_map(
        run_one,
        tasks,
        opts.jobs,
        progress=lambda r: say(
            f"  {r['scenario']} seed {r['seed']}: error {_pct(r['defaults']['error']['whole_run'])}"
            f" (paper's trainer {_pct(r['paper']['error']['whole_run'])}, windowed J1 "
            f"{_pct(r['paper_windowed']['error']['whole_run'])})"
            f"{' [reused]' if r['reused'] else ''} {r['wall_s']:.0f} s"
        ),
    )
    runs.sort(key=lambda r: (names.index(r["scenario"]), r["seed"]))
    runs_wall = time.monotonic() - t_runs
    agg = aggregate(runs)

    # 3. the sweeps
    sweeps: dict[str, Any] = {}
    t_sweep = time.monotonic()
    for n in SWEEP_SCENARIOS:
        reps = opts.replications
        if n == "stationary" and opts.congested_replications is not None:
            reps = opts.congested_replications
        reps = opts.sweep_replications.get(n, reps)
        say(f"hqm report: sweep {n}, Δ {list(opts.deltas)}, {reps} replications")
        res = run_sweep(
            SweepOptions(
                scenario=scen_path[n],
                deltas=tuple(opts.deltas),
                replications=reps,
                seed=1,
                duration_s=opts.sweep_duration_s
                if opts.sweep_duration_s is not None
                else opts.duration_s,
                upstream_m=opts.upstream_m,
                drain_s=opts.drain_s,
                jobs=opts.jobs,
                out=out / f"sweep-{n}",
                progress=opts.progress,
            )
        )
        opt = res["stats"]["optimum"]
        grid = float(np.min(np.diff(opts.deltas))) if len(opts.deltas) > 1 else 0.0
        ds = agg.get(n, {}).get("defaults", {}).get("delta_star", {})
        dstar = ds.get("median_of_medians_s")
        sweeps[n] = {
            "scenario": n,
            "duration_s": res["duration_s"],
            "upstream_m": res["upstream_m"],
            "replications": res["replications"],
            "seeds": res["seeds"],
            "deltas_s": res["deltas_s"],
            "demand": res["demand"],
            "stats": res["stats"],
            "optimum": opt,
            "runs_total": res["runs_total"],
            "runs_reused": res["runs_reused"],
            "collisions": res["collisions"],
            "teleports": res["teleports"],
            "unfinished": res["unfinished"],
            "run_wall_s": res["run_wall_s"],
            "twin_delta_star_s": dstar,
            "twin_delta_star_p10_s": ds.get("p10_min_s"),
            "twin_delta_star_p90_s": ds.get("p90_max_s"),
            "twin_in_interval": contains(opt, dstar, grid_step=grid),
            "files": {
                "csv": str(out / f"sweep-{n}" / "sweep.csv"),
                "json": str(out / f"sweep-{n}" / "sweep.json"),
            },
        }
    sweep_wall = time.monotonic() - t_sweep

    # 4. figures, tables, REPORT.md
    figs = report_figures.make_all(out, runs, sweeps, names)
    results = {
        "command": opts.command,
        "created_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "options": {
            "seeds": list(opts.seeds),
            "duration_s": opts.duration_s,
            "sweep_duration_s": opts.sweep_duration_s,
            "upstream_m": opts.upstream_m,
            "deltas_s": list(opts.deltas),
            "replications": opts.replications,
            "congested_replications": opts.congested_replications,
            "sweep_replications": dict(opts.sweep_replications),
            "drain_s": opts.drain_s,
            "jobs": opts.jobs,
        },
        "scenarios": {
            n: _scenario_info(load_scenario(scen_path[n]), opts.upstream_m) for n in names
        },
        "aggregate": agg,
        "sweeps": sweeps,
        "figures": figs,
        "runs": runs,
        "compute": {
            "runs_wall_s": runs_wall,
            "runs_reused": sum(r["reused"] for r in runs),
            "sweeps_wall_s": sweep_wall,
            "sweep_run_wall_s": sum(s["run_wall_s"] for s in sweeps.values()),
            "hqm_run_wall_s": sum(r["defaults"].get("wall_s") or 0.0 for r in runs),
            "total_wall_s": time.monotonic() - t_start,
        },
    }
    results["table"] = report_md.main_table(results)
    (out / "results.json").write_text(json.dumps(clean_json(results), indent=2) + "\n")
    _write_runs_csv(out / "runs.csv", runs)
    (out / "REPORT.md").write_text(report_md.render(results), encoding="utf-8")
    say(f"hqm report: wrote {out / 'REPORT.md'} ({results['compute']['total_wall_s']:.0f} s)")
    return results


def _scenario_info(sc: Any, upstream_m: float | None = None) -> dict[str, Any]:
    sc = sc.with_overrides(upstream_m=upstream_m)
    return {
        "source": sc.source,
        "lanes": f"{sc.road.lanes_up}->{sc.road.lanes_down}",
        "length_m": sc.road.length_m,
        "upstream_m": sc.road.upstream_m,
        "total_veh_per_h": sc.demand.total_veh_per_h,
        "cav_veh_per_h": sc.demand.cav_veh_per_h,
        "platoon_size": sc.demand.platoon_size,
        "speed_kmh": [list(p) for p in sc.profile_kmh],
    }


RUN_CSV = (
    "scenario", "seed", "variant", "whole_run", "after_warmup", "forecast_60s",
    "persistence_60s", "forecast_300s", "persistence_300s", "hindcast_60s", "hindcast_300s",
    "coverage_60s", "width_60s", "coverage_300s", "width_300s", "recent_mean_60s",
    "recent_mean_300s", "T_s", "rho", "F_veh_per_h",
    "gamma", "T_s_2nd_half_median", "delta_star_s", "delta_star_median_2nd_half", "b_veh_per_h",
    "wall_s",
)  # fmt: skip


def _write_runs_csv(path: Path, runs: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=RUN_CSV)
        w.writeheader()
        for r in runs:
            for var in VARIANTS:
                v = r[var]
                w.writerow(
                    {
                        "scenario": r["scenario"],
                        "seed": r["seed"],
                        "variant": var,
                        **{k: v["error"].get(k) for k in ERROR_KEYS},
                        **{k: v["theta"].get(k) for k in THETA_KEYS},
                        "T_s_2nd_half_median": v["theta_second_half"]["T_s"],
                        "delta_star_s": v["delta_star_s"],
                        "delta_star_median_2nd_half": (v["delta_star_second_half"] or {}).get(
                            "median"
                        ),
                        "b_veh_per_h": v["b_veh_per_h"],
                        "wall_s": v["wall_s"],
                    }
                )


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.2f} %"


class _Say:
    def __init__(self, on: bool) -> None:
        self.on = on

    def __call__(self, text: str) -> None:
        if self.on:
            print(text, flush=True)


def write_scenarios(directory: Path) -> dict[str, Path]:
    """Copy the extra scenario files into ``directory`` (the report's ``scenarios/``, so a
    report folder holds every file it ran); name -> path."""
    directory.mkdir(parents=True, exist_ok=True)
    out = {}
    for name in EXTRA_SCENARIOS:
        text = (EXTRA_SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8")
        p = directory / f"{name}.toml"
        if not p.is_file() or p.read_text(encoding="utf-8") != text:
            p.write_text(text, encoding="utf-8")
        out[name] = p
    return out


# --------------------------------------------------------------------------- CLI


def parse_seeds(spec: str) -> tuple[int, ...]:
    """``"3"`` -> seeds 1, 2, 3; ``"1,5,9"`` -> those seeds."""
    try:
        if "," in spec:
            seeds = tuple(int(x) for x in spec.split(",") if x.strip())
        else:
            n = int(spec)
            if n < 1:
                raise ValueError
            seeds = tuple(range(1, n + 1))
    except ValueError:
        raise UsageError(f"--seeds {spec!r}: expected a count (3) or a list (1,2,3)") from None
    if not seeds or any(s < 0 for s in seeds):
        raise UsageError(f"--seeds {spec!r}: expected seeds >= 0")
    return seeds


def parse_sweep_reps(spec: str) -> dict[str, int]:
    """``"stationary=8,low=6"`` -> {"stationary": 8, "low": 6}."""
    out: dict[str, int] = {}
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        name, _, n = part.partition("=")
        if name not in SWEEP_SCENARIOS or not n.isdigit() or int(n) < 1:
            raise UsageError(
                f"--sweep-reps {spec!r}: expected NAME=N,... with NAME in "
                f"{', '.join(SWEEP_SCENARIOS)} and N >= 1"
            )
        out[name] = int(n)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="report", metavar="DIR", help="default report/")
    parser.add_argument(
        "--seeds", default="3", help="a count N (seeds 1..N) or a list 1,2,3 (default 3)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="simulated s per run (7200)"
    )
    parser.add_argument(
        "--sweep-duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated s of demand per sweep run (default: as --duration)",
    )
    parser.add_argument(
        "--upstream",
        type=float,
        default=None,
        metavar="M",
        help="road.upstream_m of every run and sweep [m] (default: the scenarios' own)",
    )
    parser.add_argument(
        "--deltas", default="0:10:1", help="sweep headways: start:stop:step or a,b,c (0:10:1)"
    )
    parser.add_argument(
        "--replications", type=int, default=8, metavar="N", help="sweep seeds per Δ (8)"
    )
    parser.add_argument(
        "--congested-replications",
        type=int,
        default=None,
        metavar="N",
        help="replications of the stationary (congested) sweep (default: --replications)",
    )
    parser.add_argument(
        "--sweep-reps",
        default="",
        metavar="NAME=N,...",
        help=f"replications per sweep, overriding the above ({', '.join(SWEEP_SCENARIOS)})",
    )
    parser.add_argument("--drain", type=float, default=1800.0, metavar="S", help="sweep drain")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument(
        "--no-extra", action="store_true", help="skip the 'long' scenario (moderate stays)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.add_argument(
        "--platoons",
        default=None,
        metavar="RUNS",
        help="only the hard-platoon section, from runs already made under RUNS "
        "(sweep-*/, soft/sweep-*/, cl/, mech/, theta/: see hqm_twin.report_platoons); "
        "replaces that section of OUT/REPORT.md and leaves the rest as it is",
    )
    parser.add_argument(
        "--forecast",
        default=None,
        metavar="RUNS",
        help="only the forecast section (issue 12), from the free runs RUNS/<scenario>-s<N>/ "
        "already made (hqm run --out: summary.json, run.mcap; closed-loop runs are skipped: "
        "see hqm_twin.report_forecast); writes OUT/forecast.png, OUT/forecast.json and "
        "replaces that section of OUT/REPORT.md, leaving the rest as it is",
    )


def main(args: argparse.Namespace) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.platoons is not None and args.forecast is not None:
        raise UsageError("--forecast and --platoons: one section per call")
    if args.platoons is not None:
        res = report_platoons.build(Path(args.platoons), Path(args.out))
        cl = res["closed_loop"]
        print(
            f"platoons section of {Path(args.out) / 'REPORT.md'} from {args.platoons}: sweeps "
            + ", ".join(k for k, v in res["sweeps_hard"].items() if v)
            + f"; closed loop {len(cl['rows']) if cl else 0} seeds; figures "
            + ", ".join(res["figures"].values())
        )
        return 0
    if args.forecast is not None:
        fres = report_forecast.build(Path(args.forecast), Path(args.out))
        print(
            f"forecast section of {Path(args.out) / 'REPORT.md'} from {args.forecast}: "
            + ", ".join(r["name"] for r in fres["runs"])
            + (f"; skipped {', '.join(s['dir'] for s in fres['skipped'])}" if fres["skipped"]
               else "")
            + f"; figure {fres['figure']}, numbers forecast.json ({fres['wall_s']:.0f} s)"
        )  # fmt: skip
        return 0
    seeds = parse_seeds(args.seeds)
    deltas = parse_deltas(args.deltas)
    sweep_reps = parse_sweep_reps(args.sweep_reps)
    if args.replications < 1 or args.jobs < 1:
        raise UsageError("--replications and --jobs must be >= 1")
    opts = ReportOptions(
        out=Path(args.out),
        seeds=seeds,
        duration_s=args.duration,
        sweep_duration_s=args.sweep_duration,
        upstream_m=args.upstream,
        deltas=deltas,
        replications=args.replications,
        congested_replications=args.congested_replications,
        sweep_replications=sweep_reps,
        drain_s=args.drain,
        jobs=args.jobs,
        extra_scenarios=() if args.no_extra else EXTRA_SCENARIOS,
        progress=not args.quiet,
        command="hqm report " + " ".join(sys.argv[2:] if len(sys.argv) > 2 else []),
    )
    res = build_report(opts)

    print_table(res)
    return 0
