"""``hqm report --forecast RUNS``: the report's forecast section from runs already made (issue 12).

A full ``hqm report`` re-runs every scenario; this part reads the ``hqm run --out`` folders
``RUNS/<name>-s<N>/`` (``summary.json`` and ``run.mcap``) and replaces one section of
``OUT/REPORT.md`` (between :data:`BEGIN` and :data:`END`; put before the platoons section when
the file has none yet; the rest of the file is left as it is), the figure ``OUT/forecast.png``
and the numbers ``OUT/forecast.json``.

Which folders count: every directory of ``RUNS`` named ``<name>-s<N>`` with a ``summary.json``
(a run still going has none yet) and a ``run.mcap`` whose metadata says a free run
(``hqm.run`` ``close_loop`` false: the twin's headways did not act on SUMO, so the forecast is
scored on the traffic the scenario makes on its own). A closed-loop run, an unfinished one or
one without a recording is named in the section as skipped, never used. The scenario and seed
are the summary's (the recording's run), not the folder's name.

The numbers are summary.json's ``error`` (what ``hqm run`` wrote: :func:`replay.summary.
summarize`, issue times after the 400-s warm-up); each run's recording is scored again with
the same function, as ``benchmarks/forecast_bounds.py`` does, and the section says whether the
two agree. The road is summary.json's ``road.upstream_m`` where the run wrote it, else the
recording's scenario config.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import Any

from hqm_twin import report_builds, report_figures
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import clean_json, summarize
from hqm_twin.report_series import extract_series, mean_sd
from hqm_twin.twin.errors import UsageError

BEGIN = "<!-- forecast: begin (hqm report --forecast) -->"
END = "<!-- forecast: end -->"
PLATOONS_BEGIN = "<!-- platoons: begin (hqm report --platoons) -->"
HORIZONS = (60, 300)
RATIO_MAX = 0.80  # issue 12: the forecast's error at most 0.80 of persistence's
COVERAGE = (0.85, 0.95)  # the nominal 90 % interval: its coverage within these
FIELDS = ("forecast", "persistence", "recent_mean", "hindcast", "coverage", "width")
SCENARIO_ORDER = ("stationary", "nonstationary", "moderate", "low", "long")
_RUN_DIR = re.compile(r"^(?P<name>[A-Za-z0-9_.]+)-s(?P<seed>\d+)$")
_AGREE_TOL = 1e-12


def _is_closed_loop(meta: dict[str, dict[str, str]]) -> bool:
    run = meta.get("hqm.run", {})
    if "close_loop" in run:
        return run["close_loop"] == "True"
    twin = json.loads(meta.get("hqm.twin", {}).get("config", "{}") or "{}")
    return bool(twin.get("close_loop", False))


def _road(summary: dict[str, Any], meta: dict[str, dict[str, str]]) -> tuple[float | None, str]:
    if (road := summary.get("road")) and road.get("upstream_m") is not None:
        return float(road["upstream_m"]), "summary.json"
    cfg = json.loads(meta.get("hqm.run", {}).get("scenario_config", "{}") or "{}")
    up = (cfg.get("road") or {}).get("upstream_m")
    return (None if up is None else float(up)), "recording's scenario config"


def _num(x: Any) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def read_run(d: Path) -> dict[str, Any]:
    """One free run: its summary's forecast figures, road, and the recording scored again."""
    summary = json.loads((d / "summary.json").read_text())
    mcap = d / "run.mcap"
    rec = open_recording(mcap)
    meta = rec.metadata
    e = summary["error"]
    warm = float(e.get("warmup_s", 400.0))
    again = summarize(((m.kind, m.data) for m in rec.messages()), warmup_s=warm)["error"]
    by_h: dict[int, dict[str, float | None]] = {}
    diff = 0.0
    for h in HORIZONS:
        row = {f: _num(e.get(f"{f}_{h}s")) for f in FIELDS}
        f, p = row["forecast"], row["persistence"]
        row["ratio"] = None if f is None or not p else f / p
        by_h[h] = row
        for f in FIELDS:
            a, b = e.get(f"{f}_{h}s"), again.get(f"{f}_{h}s")
            if (a is None) != (b is None):
                diff = math.inf
            elif a is not None:
                diff = max(diff, abs(float(a) - float(b)))
    upstream, road_src = _road(summary, meta)
    return {
        "dir": str(d),
        "name": d.name,
        "scenario": summary["scenario"],
        "seed": int(summary["seed"]),
        "duration_s": summary.get("duration_s"),
        "steps": summary.get("steps"),
        "warmup_s": warm,
        "upstream_m": upstream,
        "road_from": road_src,
        "nominal_T_s": summary.get("nominal_T_s"),
        "horizons": by_h,
        "rescored_max_diff": diff,
        "rescored_agrees": diff <= _AGREE_TOL,
        "_series": extract_series(mcap),
        "_error": e,
    }


def discover(runs_dir: Path) -> tuple[list[Path], list[dict[str, str]]]:
    """The free-run folders of ``runs_dir`` and the ``<name>-s<N>`` ones skipped (why)."""
    if not runs_dir.is_dir():
        raise UsageError(f"--forecast {runs_dir}: no such directory")
    free: list[tuple[bool, str, Path, tuple[Any, Any]]] = []
    skipped: list[dict[str, str]] = []
    for d in sorted(p for p in runs_dir.iterdir() if p.is_dir() and _RUN_DIR.match(p.name)):
        if not (d / "summary.json").is_file():
            skipped.append({"dir": d.name, "why": "no summary.json: not finished"})
        elif not (d / "run.mcap").is_file():
            skipped.append({"dir": d.name, "why": "no run.mcap"})
        elif _is_closed_loop(open_recording(d / "run.mcap").metadata):
            skipped.append({"dir": d.name, "why": "closed loop: --close-loop"})
        else:
            s = json.loads((d / "summary.json").read_text())
            key = (s.get("scenario"), s.get("seed"))
            free.append((d.name != f"{key[0]}-s{key[1]}", d.name, d, key))
    # one run per scenario and seed: the folder named after it first, else the first by name
    take: list[Path] = []
    seen: dict[tuple[Any, Any], str] = {}
    for _, name, d, key in sorted(free, key=lambda x: x[:2]):
        if key in seen:
            skipped.append({"dir": name, "why": f"the same scenario and seed as {seen[key]}"})
        else:
            seen[key] = name
            take.append(d)
    skipped.sort(key=lambda x: x["dir"])
    if not take:
        said = "; ".join(f"{s['dir']}: {s['why']}" for s in skipped) or "none"
        raise UsageError(
            f"--forecast {runs_dir}: no finished free run (a <scenario>-s<N>/ folder with "
            f"summary.json and run.mcap of a run without --close-loop); skipped: {said}"
        )
    return take, skipped


def pool(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per scenario and horizon: mean ± sd over seeds of every figure, and the verdicts."""
    order = {n: i for i, n in enumerate(SCENARIO_ORDER)}
    names = sorted({r["scenario"] for r in runs}, key=lambda n: (order.get(n, 99), n))
    out: dict[str, Any] = {}
    for n in names:
        rs = sorted((r for r in runs if r["scenario"] == n), key=lambda r: r["seed"])
        ph: dict[int, Any] = {}
        verdict: dict[str, Any] = {}
        for h in HORIZONS:
            ph[h] = {f: mean_sd([r["horizons"][h][f] for r in rs]) for f in (*FIELDS, "ratio")}
            ratios = [r["horizons"][h]["ratio"] for r in rs]
            covs = [r["horizons"][h]["coverage"] for r in rs]
            rm, cm = ph[h]["ratio"]["mean"], ph[h]["coverage"]["mean"]
            verdict[f"ratio_{h}s"] = {
                "mean": rm,
                "holds": rm is not None and rm <= RATIO_MAX,
                "seeds_holding": sum(1 for x in ratios if x is not None and x <= RATIO_MAX),
            }
            verdict[f"coverage_{h}s"] = {
                "mean": cm,
                "holds": cm is not None and COVERAGE[0] <= cm <= COVERAGE[1],
                "seeds_holding": sum(
                    1 for x in covs if x is not None and COVERAGE[0] <= x <= COVERAGE[1]
                ),
            }
        ups = sorted({r["upstream_m"] for r in rs if r["upstream_m"] is not None})
        out[n] = {"seeds": [r["seed"] for r in rs], "upstream_m": ups, "horizons": ph,
                  "verdict": verdict}  # fmt: skip
    return out


# --------------------------------------------------------------------------- the section
def _pct(x: float | None, d: int = 1) -> str:
    return "—" if x is None else f"{100 * x:.{d}f} %"


def _pr(x: float | None, p: float | None) -> str:
    """A fraction with its ratio to persistence, as forecast_bounds.py prints it."""
    if x is None:
        return "—"
    return f"{100 * x:.1f} % ({x / p:.2f})" if p else f"{100 * x:.1f} %"


def _pm(ms: dict[str, Any], scale: float = 100.0, d: int = 1, unit: str = " %") -> str:
    if ms.get("mean") is None:
        return "—"
    if ms["n"] < 2:
        return f"{scale * ms['mean']:.{d}f}{unit}"
    return f"{scale * ms['mean']:.{d}f} ± {scale * ms['sd']:.{d}f}{unit}"


def _warm(w: float | list[float]) -> str:
    return "/".join(f"{x:g}" for x in w) if isinstance(w, list) else f"{w:g}"


def _yn(b: bool) -> str:
    return "yes" if b else "**no**"


def section(res: dict[str, Any]) -> str:
    runs, pooled = res["runs"], res["pooled"]
    n_agree = sum(r["rescored_agrees"] for r in runs)
    worst = max(r["rescored_max_diff"] for r in runs)
    lines = [
        BEGIN,
        "## The published forecast (issue 12) — this build",
        "",
        f"Made on {res['created_utc']} UTC by `hqm report --forecast {res['runs_dir']}` from "
        f"{len(runs)} free run(s) already made (`hqm run`, one folder each; figure "
        "`forecast.png`, numbers `forecast.json`). "
        + (
            "Not used: " + "; ".join(f"`{s['dir']}/` ({s['why']})" for s in res["skipped"]) + ". "
            if res["skipped"]
            else ""
        )
        + "This section supersedes the forecast and persistence figures of the sections above "
        "(made by an older build, whose forecast was then the hindcast) and the lines on the "
        "300-s forecast under *5. What holds and what does not*.",
        "",
        "What the twin published at t for t+H (`pred.forecast_total`, nothing known after t) "
        "against the observed m+n at t+H, over issue times after the "
        f"{_warm(res['warmup_s'])}-s warm-up with m+n at t+H > 0, as the mean of "
        "|f − y(t+H)| / y(t+H); in brackets its ratio to persistence (issue 12's target: "
        f"≤ {RATIO_MAX:.2f}). Persistence (m+n stays as at t) and the recent mean (m+n over the "
        "last 300 s up to t) on the same pairs; the hindcast (the state and θ of t−H run forward "
        "with the inflows that then arrived: it knows the future inflows, so it is no "
        "forecast) for comparison. Coverage: share of those pairs inside the published "
        "[forecast_lo, forecast_hi] (nominal 90 %); width: its mean in vehicles. "
        "Every figure is the run's summary.json `error`; each recording scored again with "
        "`replay.summary.summarize` (what `benchmarks/forecast_bounds.py` prints) agrees on "
        f"{n_agree} of {len(runs)} runs (largest difference {worst:.1e}).",
        "",
        "| run | scenario | seed | duration | road before the section (from) | L/v_free |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        up = "—" if r["upstream_m"] is None else f"{r['upstream_m']:,.0f} m"
        nom = "—" if r["nominal_T_s"] is None else f"{r['nominal_T_s']:.1f} s"
        dur = "—" if r["duration_s"] is None else f"{r['duration_s']:g} s"
        lines.append(
            f"| `{r['name']}` | {r['scenario']} | {r['seed']} | {dur} | {up} ({r['road_from']}) "
            f"| {nom} |"
        )
    lines += [
        "",
        "Per run:",
        "",
        "| scenario | seed | H | forecast | persistence | recent mean | hindcast | coverage "
        "| width [veh] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in pooled:
        for r in (r for r in runs if r["scenario"] == n):
            for h in HORIZONS:
                x = r["horizons"][h]
                p = x["persistence"]
                w = "—" if x["width"] is None else f"{x['width']:.0f}"
                lines.append(
                    f"| {n} | {r['seed']} | {h} s | {_pr(x['forecast'], p)} | {_pct(p)} "
                    f"| {_pr(x['recent_mean'], p)} | {_pr(x['hindcast'], p)} "
                    f"| {_pct(x['coverage'])} | {w} |"
                )
    lines += [
        "",
        "Pooled per scenario (mean ± sd over the seeds; the ratio is the mean of the seeds' "
        "ratios):",
        "",
        "| scenario | seeds | H | forecast | ratio | persistence | recent mean | hindcast "
        "| coverage | width [veh] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, a in pooled.items():
        for h in HORIZONS:
            x = a["horizons"][h]
            lines.append(
                f"| {n} | {', '.join(map(str, a['seeds']))} | {h} s | {_pm(x['forecast'])} "
                f"| {_pm(x['ratio'], 1.0, 2, '')} | {_pm(x['persistence'])} "
                f"| {_pm(x['recent_mean'])} | {_pm(x['hindcast'])} | {_pm(x['coverage'])} "
                f"| {_pm(x['width'], 1.0, 0, '')} |"
            )
    lines += [
        "",
        f"Issue 12's targets per scenario (computed from the table: the mean ratio ≤ "
        f"{RATIO_MAX:.2f}, the mean coverage within {100 * COVERAGE[0]:.0f}–"
        f"{100 * COVERAGE[1]:.0f} %; in brackets the seeds on which it holds):",
        "",
    ]
    for n, a in pooled.items():
        v, k = a["verdict"], len(a["seeds"])
        parts = []
        for h in (300, 60):
            r = v[f"ratio_{h}s"]
            ratio = "—" if r["mean"] is None else f"{r['mean']:.2f}"
            parts.append(
                f"{h}-s forecast {ratio} of persistence (≤ {RATIO_MAX:.2f}: {_yn(r['holds'])}, "
                f"{r['seeds_holding']}/{k})"
            )
        covs = []
        for h in (300, 60):
            c = v[f"coverage_{h}s"]
            covs.append(f"{h} s {_pct(c['mean'])} ({_yn(c['holds'])}, {c['seeds_holding']}/{k})")
        ups = ", ".join(f"{u:,.0f} m" for u in a["upstream_m"]) or "road unknown"
        lines.append(
            f"- {n} ({ups}; seed{'s' if k > 1 else ''} {', '.join(map(str, a['seeds']))}): "
            + "; ".join(parts)
            + "; coverage of the 90 % interval "
            + ", ".join(covs)
            + "."
        )
    if res.get("figure"):
        lines += [
            "",
            f"![forecast]({res['figure']})",
            "",
            f"*{res['figure']}*: per scenario (its first seed), the forecast issued H s before, "
            "drawn at the time it is for, with its 90 % band, against SUMO's m+n.",
        ]
    lines.append(END)
    return "\n".join(lines)


def _builds_line(res: dict[str, Any]) -> str:
    return (
        "The section *The published forecast (issue 12) — this build* (figure `forecast.png`, "
        f"numbers `forecast.json`) was made on {res['created_utc']} UTC by `hqm report "
        f"--forecast {res['runs_dir']}` from the free runs it lists; it supersedes the forecast "
        "and persistence figures above it and the 300-s forecast lines under *5. What holds "
        "and what does not* (the older build's)."
    )


def place(old: str, md: str) -> str:
    """``old`` with the section ``md``: replaced between the markers, else put before the
    platoons section, else appended."""
    if BEGIN in old and END in old:
        return old[: old.index(BEGIN)] + md + old[old.index(END) + len(END) :]
    if PLATOONS_BEGIN in old:
        i = old.index(PLATOONS_BEGIN)
        return old[:i] + md + "\n\n" + old[i:]
    return old.rstrip("\n") + ("\n\n" if old else "") + md + "\n"


def build(runs_dir: Path, out: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    take, skipped = discover(runs_dir)
    runs = [read_run(d) for d in take]
    runs.sort(key=lambda r: (r["scenario"], r["seed"]))
    warm = sorted({r["warmup_s"] for r in runs})
    res: dict[str, Any] = {
        "runs_dir": str(runs_dir),
        "created_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "warmup_s": warm[0] if len(warm) == 1 else warm,
        "skipped": skipped,
        "runs": runs,
        "pooled": pool(runs),
    }
    res["runs"] = [r for n in res["pooled"] for r in runs if r["scenario"] == n]
    out.mkdir(parents=True, exist_ok=True)
    first = [next(r for r in res["runs"] if r["scenario"] == n) for n in res["pooled"]]
    report_figures.forecast_panels(
        out / "forecast.png",
        [(f"{r['scenario']}, seed {r['seed']}", r["_series"], r["_error"]) for r in first],
    )
    res["figure"] = "forecast.png"
    rep = out / "REPORT.md"
    old = rep.read_text() if rep.exists() else ""
    new = place(old, section(res))
    rep.write_text(report_builds.with_builds_note(new, "forecast", _builds_line(res)))
    res["wall_s"] = time.perf_counter() - t0
    keep = {k: v for k, v in res.items() if k != "runs"}
    keep["runs"] = [{k: v for k, v in r.items() if not k.startswith("_")} for r in res["runs"]]
    (out / "forecast.json").write_text(json.dumps(clean_json(keep), indent=1))
    return res
