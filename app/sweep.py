"""``hqm sweep``: the headway sweep in SUMO — average delay against the platoon headway Δ.

Every (Δ, replication) pair is one libsumo run of the scenario with the headway controller
at Δ (:class:`hqm_twin.publishers.testbed.Testbed`). Replication r uses the demand/SUMO seed
``seed + r`` at *every* Δ: common random numbers, so differences between two Δ are paired
and most of the seed-to-seed spread cancels.

**What a run measures.** The headway controller slows platoons on the approach, *upstream*
of the section, so a delay counted on the section alone would miss the controller's own cost.
The primary figure is therefore the *trip* delay, from the demanded departure to the end of
the route: SUMO's ``departDelay`` (waiting to be inserted) + ``timeLoss`` (time lost against
driving the route at the vehicle's own desired speed), from ``--tripinfo-output``. Every
vehicle the demand holds is counted: after the scenario's duration the run goes on, with no
new departures, until the road is empty (at most ``drain_s``), so the last vehicles are not
censored. The section-only delay of the testbed (:func:`~hqm_twin.publishers.testbed.mean_delay`,
travel time − L/v on the section) is kept beside it as ``section_*``.

**Statistics** (:func:`analyze`), per class (``all``, ``human``, ``cav``):

- per Δ: mean over replications and its 95 % t-interval;
- paired differences against the reference Δ (the smallest in the grid, normally 0):
  mean and 95 % t-interval of D(Δ, r) − D(Δ_ref, r);
- the simulated optimum: the Δ of the smallest mean; its interval two ways:
  (a) a bootstrap over replications (the same resampled replications at every Δ, which keeps
  the pairing) of the argmin — the 2.5 / 97.5 % quantiles and each Δ's share of the draws;
  (b) the *indistinguishable set*: every Δ whose paired difference to the best has a 95 %
  t-interval that contains 0 (no multiplicity correction: a generous set).

Runs are spread over ``jobs`` worker processes (multiprocessing, spawn: one libsumo per
process). Each finished run is appended to ``DIR/runs.jsonl`` at once, so an interrupted
sweep resumes where it stopped (runs of the same scenario, Δ, seed, duration, drain and drawn
demand — a hash of the departures, so a change in the demand code never mixes two demands
under one seed — are taken from the file). At the end ``DIR/sweep.csv`` (one row per run)
and ``DIR/sweep.json`` (options, every run, the statistics) are written.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import multiprocessing as mp
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats
from hqm_twin.publishers import demand as demand_mod
from hqm_twin.publishers.scenario import Scenario, add_scenario_args, load_scenario
from hqm_twin.publishers.testbed import Testbed, mean_delay
from hqm_twin.replay.summary import clean_json
from hqm_twin.twin.errors import UsageError

CLASSES = ("all", "human", "cav")


def t95(df: int) -> float:
    """Two-sided 95 % quantile of Student's t with ``df`` degrees of freedom (scipy)."""
    if df < 1:
        return math.nan
    return float(scipy.stats.t.ppf(0.975, df))


def parse_deltas(spec: str) -> tuple[float, ...]:
    """``"0:10:0.5"`` (start:stop:step, stop included) or ``"0,2.5,4"`` -> sorted Δ values."""
    spec = spec.strip()
    try:
        if ":" in spec:
            parts = [float(x) for x in spec.split(":")]
            if len(parts) != 3:
                raise ValueError
            a, b, step = parts
            if step <= 0 or b < a:
                raise ValueError
            n = math.floor((b - a) / step + 1e-9)
            vals = [round(a + i * step, 6) for i in range(n + 1)]
        else:
            vals = [float(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise UsageError(
            f"--deltas {spec!r}: expected start:stop:step (e.g. 0:10:0.5) or a list (0,2,4)"
        ) from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise UsageError(f"--deltas {spec!r}: expected finite values >= 0")
    return tuple(sorted(set(vals)))


def demand_fingerprint(demand: Any) -> str:
    """A hash of one run's drawn departures (CRN holds only for equal demands)."""
    text = json.dumps([demand.human_departs, demand.platoon_departs, demand.platoon_size])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def scenario_fingerprint(scenario: Scenario) -> str:
    """A hash of everything that shapes a run except the seed, Δ and duration."""
    d = scenario.to_dict()
    for k in ("seed", "headway_s", "duration_s", "source", "overrides"):
        d.pop(k, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- one run


class _DrainingTestbed(Testbed):
    """The testbed run on past the demand's horizon until the road is empty."""

    __test__ = False

    def __init__(self, scenario: Scenario, drain_s: float, **kw: Any) -> None:
        super().__init__(scenario, **kw)
        self._drain_steps = math.ceil(max(0.0, drain_s) / scenario.dt_s)

    @property
    def steps(self) -> int:
        return self.scenario.steps + self._drain_steps

    @property
    def done(self) -> bool:
        if self.t >= self.steps:
            return True
        return self.t >= self.scenario.steps and self._lib.simulation.getMinExpectedNumber() == 0


@dataclass(frozen=True)
class RunTask:
    scenario: Scenario
    delta_s: float
    rep: int
    seed: int
    drain_s: float


def _tripinfo(path: Path) -> dict[str, Any]:
    delays: dict[str, list[float]] = {"human": [], "cav": []}
    unfinished = 0
    for _ev, el in ET.iterparse(path):
        if el.tag != "tripinfo":
            continue
        vid = el.get("id", "")
        if float(el.get("arrival", "-1")) < 0:
            unfinished += 1
        else:
            cls = "cav" if vid.startswith("p") else "human"
            delays[cls].append(float(el.get("departDelay", "0")) + float(el.get("timeLoss", "0")))
        el.clear()
    out: dict[str, Any] = {"trips": len(delays["human"]) + len(delays["cav"])}
    out["unfinished"] = unfinished
    for cls in CLASSES:
        sel = delays["human"] + delays["cav"] if cls == "all" else delays[cls]
        out[f"delay_{cls}_s"] = float(np.mean(sel)) if sel else math.nan
    return out


def simulate(task: RunTask) -> dict[str, Any]:
    """One SUMO run at Δ = ``task.delta_s``; its trip and section delays and checks."""
    t0 = time.monotonic()
    sc = task.scenario.with_overrides(seed=task.seed, headway_s=task.delta_s)
    with tempfile.TemporaryDirectory(prefix="hqm-sweep-") as tmp:
        trip_path = Path(tmp) / "tripinfo.xml"
        args = ["--tripinfo-output", str(trip_path), "--tripinfo-output.write-unfinished", "true"]
        tb = _DrainingTestbed(sc, task.drain_s, sumo_args=args)
        with tb:
            for _obs in tb:
                pass
            outcomes = tb.outcomes()
            summary = tb.summary()
            demand_fp = demand_fingerprint(tb.demand)
            passing = tb.platoon_passing_times()
        trips = _tripinfo(trip_path)
    gaps = np.diff(np.asarray(passing)) if len(passing) > 1 else np.zeros(0)
    sec = mean_delay(outcomes)
    return {
        "delta_s": task.delta_s,
        "rep": task.rep,
        "seed": task.seed,
        "demand": demand_fp,
        **trips,
        **{f"section_{c}_s": sec[c] for c in CLASSES},
        "platoons_passed": len(passing),
        "platoon_gap_min_s": float(gaps.min()) if gaps.size else math.nan,
        "platoon_gap_median_s": float(np.median(gaps)) if gaps.size else math.nan,
        "simulated_s": summary["simulated_s"],
        "collisions": summary["collisions"],
        "teleports": summary["teleports"],
        "queue_share": summary["queue"]["steps_with_queue_share"],
        "wall_s": time.monotonic() - t0,
    }


# --------------------------------------------------------------------------- statistics


def _mean_ci(x: np.ndarray) -> tuple[float, float, int]:
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, 0
    m = float(x.mean())
    if n < 2:
        return m, math.nan, n
    return m, t95(n - 1) * float(x.std(ddof=1)) / math.sqrt(n), n


def analyze(
    runs: Sequence[dict[str, Any]],
    deltas: Sequence[float],
    reps: Sequence[int],
    *,
    n_boot: int = 2000,
    boot_seed: int = 0,
) -> dict[str, Any]:
    """Per-Δ means and 95 % intervals, paired differences, the optimum and its interval."""
    deltas = list(deltas)
    reps = list(reps)
    di = {round(d, 6): i for i, d in enumerate(deltas)}
    ri = {r: j for j, r in enumerate(reps)}
    out: dict[str, Any] = {"deltas_s": deltas, "replications": len(reps), "by_class": {}}
    for cls in CLASSES:
        D = np.full((len(deltas), len(reps)), np.nan)
        for r in runs:
            i, j = di.get(round(r["delta_s"], 6)), ri.get(r["rep"])
            if i is not None and j is not None:
                v = r.get(f"delay_{cls}_s")
                D[i, j] = math.nan if v is None else float(v)
        out["by_class"][cls] = _analyze_matrix(D, deltas, n_boot=n_boot, boot_seed=boot_seed)
    out["optimum"] = out["by_class"]["all"]["optimum"]
    return out


def _analyze_matrix(
    D: np.ndarray, deltas: list[float], *, n_boot: int, boot_seed: int
) -> dict[str, Any]:
    complete = np.all(np.isfinite(D), axis=0)  # replications with every Δ (pairing intact)
    Dc = D[:, complete]
    rows = []
    for i, d in enumerate(deltas):
        m, h, n = _mean_ci(D[i])
        dm, dh, _ = _mean_ci(Dc[i] - Dc[0]) if Dc.shape[1] else (math.nan, math.nan, 0)
        rows.append(
            {
                "delta_s": d,
                "n": n,
                "mean_s": m,
                "ci95_s": h,
                "diff_vs_ref_s": dm,
                "diff_ci95_s": dh,
            }
        )
    res: dict[str, Any] = {"reference_delta_s": deltas[0], "rows": rows, "paired_reps": 0}
    nc = Dc.shape[1]
    res["paired_reps"] = int(nc)
    if nc == 0:
        res["optimum"] = None
        return res
    means = Dc.mean(axis=1)
    best = int(np.argmin(means))
    indist = []
    for i, row in enumerate(rows):
        dm, dh, _ = _mean_ci(Dc[i] - Dc[best])
        row["diff_vs_best_s"] = dm
        row["diff_vs_best_ci95_s"] = dh
        if i == best or not (math.isfinite(dh) and abs(dm) > dh):
            indist.append(deltas[i])
    grid = np.asarray(deltas)

    def argmin_delta(x: np.ndarray, axis: int = -1) -> np.ndarray:
        return grid[np.argmin(x.mean(axis=axis), axis=0)]

    # scipy's bootstrap over replications: the columns of Dc are resampled together, so
    # every Δ sees the same replications (the pairing is kept); percentile interval
    if nc < 2:  # one replication: every resample is that one
        arg = np.full(n_boot, deltas[best])
    else:
        boot = scipy.stats.bootstrap(
            (Dc,),
            argmin_delta,
            n_resamples=n_boot,
            axis=-1,
            vectorized=True,
            method="percentile",
            confidence_level=0.95,
            rng=np.random.default_rng(boot_seed),
        )
        arg = np.asarray(boot.bootstrap_distribution)
    share = {f"{d:g}": float(np.mean(arg == d)) for d in deltas}
    res["optimum"] = {
        "delta_s": deltas[best],
        "mean_s": float(means[best]),
        "bootstrap": {
            "lo_s": float(np.quantile(arg, 0.025)),
            "hi_s": float(np.quantile(arg, 0.975)),
            "draws": n_boot,
            "share": share,
        },
        "indistinguishable_s": indist,
        "indistinguishable_range_s": [min(indist), max(indist)],
    }
    return res


def contains(optimum: dict[str, Any] | None, delta: float | None, *, grid_step: float) -> dict:
    """Whether Δ lies in the optimum's bootstrap interval / the not-significantly-worse set.

    The grid is discrete: Δ counts as inside the bootstrap interval when within half a grid
    step of it, and inside the set (which need not be contiguous) when a member of the set
    is within half a grid step of Δ.
    """
    if optimum is None or delta is None or not math.isfinite(delta):
        return {"bootstrap": None, "indistinguishable": None}
    half = grid_step / 2 + 1e-9
    lo, hi = optimum["bootstrap"]["lo_s"], optimum["bootstrap"]["hi_s"]
    near = [d for d in optimum["indistinguishable_s"] if abs(d - delta) <= half]
    return {"bootstrap": bool(lo - half <= delta <= hi + half), "indistinguishable": bool(near)}


# --------------------------------------------------------------------------- the sweep


@dataclass
class SweepOptions:
    scenario: str = "stationary"
    deltas: tuple[float, ...] = parse_deltas("0:10:0.5")
    replications: int = 8
    seed: int = 1  # replication r uses seed + r
    duration_s: float | None = None
    upstream_m: float | None = None  # road.upstream_m override (--upstream); None: the file's
    drain_s: float = 1800.0
    jobs: int = 2
    out: Path = Path("runs/sweep")
    progress: bool = True
    resume: bool = True
    n_boot: int = 2000
    extra: dict[str, Any] = field(default_factory=dict)


def _key(fp: str, duration_s: float, drain_s: float, delta: float, seed: int, demand: str) -> str:
    return f"{fp}|{duration_s:g}|{drain_s:g}|{delta:g}|{seed}|{demand}"


def _load_done(path: Path) -> dict[str, dict[str, Any]]:
    done: dict[str, dict[str, Any]] = {}
    if not path.is_file():
        return done
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by an interrupted sweep
        if isinstance(r, dict) and "key" in r:
            done[r["key"]] = r
    return done


def run_sweep(
    opts: SweepOptions, on_run: Callable[[dict[str, Any]], None] | None = None
) -> dict[str, Any]:
    """Run (or resume) the sweep; writes ``sweep.csv``, ``sweep.json``; returns the JSON."""
    t_start = time.monotonic()
    sc = load_scenario(opts.scenario).with_overrides(
        duration_s=opts.duration_s, upstream_m=opts.upstream_m
    )
    if opts.replications < 1:
        raise ValueError("replications must be >= 1")
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    fp = scenario_fingerprint(sc)
    runs_path = out / "runs.jsonl"
    done = _load_done(runs_path) if opts.resume else {}
    if not opts.resume and runs_path.exists():
        runs_path.unlink()
    reps = list(range(opts.replications))
    tasks: list[RunTask] = []
    runs: list[dict[str, Any]] = []

    for r in reps:  # replication-major: a partial sweep still has whole replications
        dfp = demand_fingerprint(demand_mod.draw(sc.with_overrides(seed=opts.seed + r)))
        for d in opts.deltas:
            k = _key(fp, sc.duration_s, opts.drain_s, d, opts.seed + r, dfp)
            if k in done:
                runs.append({**done[k], "rep": r})
            else:
                tasks.append(RunTask(sc, d, r, opts.seed + r, opts.drain_s))
    reused = len(runs)
    bar = _Bar(len(tasks) + reused, reused, sc.section) if opts.progress else None
    try:
        with runs_path.open("a", encoding="utf-8") as f:
            for res in pool_imap(simulate, tasks, opts.jobs):
                res["key"] = _key(
                    fp, sc.duration_s, opts.drain_s, res["delta_s"], res["seed"], res["demand"]
                )
                f.write(json.dumps(res) + "\n")
                f.flush()
                runs.append(res)
                if bar:
                    bar.advance(res)
                if on_run:
                    on_run(res)
    finally:
        if bar:
            bar.close()
    runs.sort(key=lambda r: (r["delta_s"], r["rep"]))
    stats = analyze(runs, opts.deltas, reps, n_boot=opts.n_boot)
    result = {
        "scenario": sc.name,
        "scenario_source": sc.source,
        "scenario_fingerprint": fp,
        "upstream_m": sc.road.upstream_m,
        "demand": {
            "total_veh_per_h": sc.demand.total_veh_per_h,
            "human_veh_per_h": sc.demand.human_veh_per_h,
            "cav_veh_per_h": sc.demand.cav_veh_per_h,
            "platoon_size": sc.demand.platoon_size,
        },
        "duration_s": sc.duration_s,
        "drain_s": opts.drain_s,
        "deltas_s": list(opts.deltas),
        "replications": opts.replications,
        "seeds": [opts.seed + r for r in reps],
        "metric": "trip delay = departDelay + timeLoss (SUMO tripinfo), every demanded vehicle",
        "runs_total": len(runs),
        "runs_reused": reused,
        "collisions": int(sum(r.get("collisions", 0) for r in runs)),
        "teleports": int(sum(r.get("teleports", 0) for r in runs)),
        "unfinished": int(sum(r.get("unfinished", 0) for r in runs)),
        "run_wall_s": float(sum(r.get("wall_s", 0.0) for r in runs)),
        "wall_s": time.monotonic() - t_start,
        "stats": stats,
        "runs": runs,
        **opts.extra,
    }
    _write_csv(out / "sweep.csv", sc.name, runs)
    (out / "sweep.json").write_text(json.dumps(clean_json(result), indent=2) + "\n")
    return result


def pool_imap(
    fn: Callable[[Any], Any], tasks: list[Any], jobs: int, *, in_process_if_one: bool = False
) -> Iterator[Any]:
    """``fn`` over ``tasks`` on ``jobs`` spawned worker processes (one libsumo simulation
    per process), results in completion order. ``in_process_if_one``: with one job, run
    in this process instead (no worker start-up). The one process pool of the sweep and
    the report."""
    if not tasks:
        return
    jobs = max(1, min(jobs, len(tasks)))
    if jobs == 1 and in_process_if_one:
        for t in tasks:
            yield fn(t)
        return
    with mp.get_context("spawn").Pool(jobs) as pool:
        yield from pool.imap_unordered(fn, tasks, chunksize=1)


CSV_FIELDS = (
    "scenario", "delta_s", "rep", "seed", "delay_all_s", "delay_human_s", "delay_cav_s",
    "section_all_s", "section_human_s", "section_cav_s", "trips", "unfinished",
    "platoons_passed", "platoon_gap_min_s", "platoon_gap_median_s", "queue_share",
    "collisions", "teleports", "simulated_s", "wall_s",
)  # fmt: skip


def _write_csv(path: Path, scenario: str, runs: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in runs:
            w.writerow({"scenario": scenario, **r})


class _Bar:
    def __init__(self, total: int, done: int, name: str) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.p = Progress(
            TextColumn("[bold]sweep {task.fields[name]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[last]}"),
            transient=False,
        )
        self.p.start()
        self.task = self.p.add_task("sweep", total=total, completed=done, name=name, last="")

    def advance(self, r: dict[str, Any]) -> None:
        last = f"Δ={r['delta_s']:g} s seed {r['seed']}: {r['delay_all_s']:.2f} s"
        self.p.update(self.task, advance=1, last=last)

    def close(self) -> None:
        self.p.stop()


# --------------------------------------------------------------------------- CLI


def _road(res: dict[str, Any]) -> str:
    """The road's approach as the table title says it ("" for a sweep.json without it)."""
    up = res.get("upstream_m")
    return f"{up:g} m upstream, " if up is not None else ""


def print_result(res: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    st = res["stats"]["by_class"]["all"]
    opt = st["optimum"]
    t = Table(
        title=f"hqm sweep — {res['scenario']}, {res['duration_s']:.0f} s, "
        f"{_road(res)}"
        f"{res['replications']} replications (CRN), trip delay of all vehicles"
    )
    for c in ("Δ [s]", "mean [s]", "±95 %", f"− Δ={st['reference_delta_s']:g} [s]", "±95 %"):
        t.add_column(c, justify="right")
    for row in st["rows"]:
        mark = " *" if opt and row["delta_s"] == opt["delta_s"] else ""

        def f(x: float | None) -> str:
            return "—" if x is None or not math.isfinite(x) else f"{x:.2f}"

        t.add_row(
            f"{row['delta_s']:g}{mark}",
            f(row["mean_s"]),
            f(row["ci95_s"]),
            f(row["diff_vs_ref_s"]),
            f(row["diff_ci95_s"]),
        )
    c = Console()
    c.print(t)
    if opt:
        b = opt["bootstrap"]
        lo, hi = opt["indistinguishable_range_s"]
        c.print(
            f"simulated optimum Δ = {opt['delta_s']:g} s (mean delay {opt['mean_s']:.2f} s); "
            f"bootstrap 95 % interval of the argmin [{b['lo_s']:g}, {b['hi_s']:g}] s; "
            f"not significantly worse than the best: {lo:g} … {hi:g} s"
        )
    c.print(
        f"{res['runs_total']} runs ({res['runs_reused']} reused), collisions "
        f"{res['collisions']}, teleports {res['teleports']}, unfinished {res['unfinished']}, "
        f"wall {res['wall_s']:.0f} s; files in {res.get('out', '')}"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_args(
        parser,
        seed_default=1,
        seed_help="first seed; replication r uses seed + r (default 1)",
        headway=False,
    )
    parser.add_argument(
        "--deltas",
        default="0:10:0.5",
        help="headways Δ [s]: start:stop:step (stop included) or a list a,b,c (default 0:10:0.5)",
    )
    parser.add_argument(
        "--replications", type=int, default=8, metavar="N", help="seeds per Δ (default 8)"
    )
    parser.add_argument(
        "--drain",
        type=float,
        default=1800.0,
        metavar="S",
        help="at most this long after the demand ends to empty the road (default 1800)",
    )
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--out", default=None, metavar="DIR", help="default runs/sweep-<scenario>")
    parser.add_argument("--no-resume", action="store_true", help="ignore DIR/runs.jsonl")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    deltas = parse_deltas(args.deltas)
    sc = load_scenario(args.scenario)
    if args.replications < 1 or args.jobs < 1:
        raise UsageError("--replications and --jobs must be >= 1")
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{sc.name}"
    opts = SweepOptions(
        scenario=args.scenario,
        deltas=deltas,
        replications=args.replications,
        seed=args.seed,
        duration_s=args.duration,
        upstream_m=args.upstream,
        drain_s=args.drain,
        jobs=args.jobs,
        out=out,
        progress=not args.quiet,
        resume=not args.no_resume,
    )
    res = run_sweep(opts)
    res["out"] = str(out)
    print_result(res)
    return 0 if res["collisions"] == 0 else 1
