"""``hqm report --platoons DIR``: the hard-platoon part of the report, from runs already made.

A full ``hqm report`` re-runs every scenario and three sweeps (hours on two shared cores);
this part reads what ``hqm sweep``, ``hqm run`` and ``benchmarks/mechanism.py`` wrote under
``DIR`` and adds one section to ``OUT/REPORT.md`` (between :data:`BEGIN` and :data:`END`,
replaced on every call; the rest of the file is left as it is), figures
``OUT/platoons_*.png`` and the numbers ``OUT/platoons.json``. What it reads (each part is
optional; a missing one is named in the section, never invented):

- ``DIR/sweep-<name>/sweep.json``: ``hqm sweep`` on the hard-platoon scenarios (``name`` =
  ``stationary``, ``low``); ``DIR/soft/sweep-<name>/sweep.json``: the same for soft platoons
  (the first build's sweeps), drawn side by side;
- ``DIR/cl/free-s<N>`` and ``DIR/cl/loop-s<N>``: ``hqm run --scenario stationary --seed N
  --tripinfo`` without and with ``--close-loop`` (``DIR/cl_low/``: the same on ``low``):
  mean trip delay (SUMO tripinfo, timeLoss + departDelay of every arrived vehicle) per seed,
  the paired difference with its 95 % t-interval, the twin's decisions and applied headways,
  and its closed-form Δ*;
- ``DIR/mech/<kind>-s<N>.json``: ``benchmarks/mechanism.py`` (SUMO's instant induction loops
  over the lane drop), ``kind`` = ``hard`` or ``soft``;
- ``DIR/theta/<scenario>_s<N>_<variant>.mcap``: recordings (``hqm run`` or ``hqm replay
  --out`` what-ifs) for θ: corr(T, L/v(t)) and T < L/(2v) after 400 s, γ and ρ spread.
"""

from __future__ import annotations

import json
import math
import re
import time
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from hqm_twin import report_builds, report_platoons_md
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import clean_json, summarize
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.messages import decode
from scipy import stats

BEGIN = "<!-- platoons: begin (hqm report --platoons) -->"
END = "<!-- platoons: end -->"
NOTE_BEGIN, NOTE_END = report_builds.NOTE_BEGIN, report_builds.NOTE_END
WARM_S = 400.0
SWEEPS = ("stationary", "low")
CL_DIRS = {"stationary": "cl", "low": "cl_low"}  # closed-loop pairs per sweep demand
NEAR_PCT = 2.0  # the closed loop's "no harm" bound on seeds 1-4 [%]


def _ci(x: list[float]) -> tuple[float, float]:
    a = np.asarray(x, float)
    if len(a) < 2:
        return (float(a.mean()) if len(a) else math.nan), math.nan
    return float(a.mean()), float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / len(a) ** 0.5)


def trip_delay(run: Path) -> tuple[float, int]:
    """Mean timeLoss + departDelay over ``run/tripinfo.xml`` [s] and the trip count."""
    d = []
    for _e, el in ET.iterparse(run / "tripinfo.xml"):
        if el.tag == "tripinfo":
            d.append(float(el.get("timeLoss")) + float(el.get("departDelay")))
        el.clear()
    return float(np.mean(d)), len(d)


def _policy(run: Path) -> dict[str, Any]:
    """The twin's decisions in one run: codes, applied headways, the closed form (2nd half)."""
    rec = open_recording(run / "run.mcap")
    codes: Counter = Counter()
    applied, closed = [], []
    for m in rec.messages():
        if m.kind == "policy":
            p = decode(m.data)
            codes[p.decision or "closed_form"] += 1
            ap = p.applied_s if p.applied_s is not None else (p.delta_star_s or 0.0)
            applied.append(ap)
            closed.append(math.nan if p.delta_star_s is None else p.delta_star_s)
    cfg = json.loads(rec.metadata.get("hqm.twin", {}).get("config", "{}") or "{}")
    a = np.asarray(applied, float)
    c = np.asarray(closed, float)[len(closed) // 2 :]
    c = c[np.isfinite(c)]
    pos = a[a > 0]
    return {
        "steps": len(a),
        "codes": dict(codes.most_common()),
        "applied_share": float((a > 0).mean()) if len(a) else math.nan,
        "applied_median_s": float(np.median(pos)) if len(pos) else 0.0,
        "applied_max_s": float(a.max()) if len(a) else 0.0,
        "closed_form_s": [float(np.quantile(c, q)) for q in (0.1, 0.5, 0.9)] if len(c) else None,
        "decision": cfg.get("decision"),
        "T_free_band": cfg.get("trainer", {}).get("T_free_band"),
    }


def closed_loop(cl: Path) -> dict[str, Any] | None:
    seeds = sorted(
        int(p.name[len("loop-s") :])
        for p in cl.glob("loop-s*")
        if (p / "summary.json").exists() and (cl / f"free-s{p.name[6:]}" / "summary.json").exists()
    )
    if not seeds:
        return None
    rows = []
    for s in seeds:
        df, nf = trip_delay(cl / f"free-s{s}")
        dl, nl = trip_delay(cl / f"loop-s{s}")
        pol = _policy(cl / f"loop-s{s}")
        free_pol = _policy(cl / f"free-s{s}")
        rows.append(
            {"seed": s, "free_s": df, "loop_s": dl, "rel_pct": 100 * (dl - df) / df,
             "trips": [nf, nl], "loop": pol, "free_closed_form_s": free_pol["closed_form_s"]}
        )  # fmt: skip
    d = [r["loop_s"] - r["free_s"] for r in rows]
    durs = {json.loads((cl / f"loop-s{s}" / "summary.json").read_text()).get("duration_s")
            for s in seeds}  # fmt: skip
    mean, h = _ci(d)
    first4 = [r for r in rows if r["seed"] <= 4]
    return {
        "seeds": seeds,
        "duration_s": durs.pop() if len(durs) == 1 else None,
        "rows": rows,
        "paired_diff_s": [mean, h],
        "within_pct_seeds_1_4": bool(first4) and all(abs(r["rel_pct"]) <= NEAR_PCT for r in first4),
        "no_worse_pct_seeds_1_4": bool(first4) and all(r["rel_pct"] <= NEAR_PCT for r in first4),
        "max_abs_rel_pct": max(abs(r["rel_pct"]) for r in rows),
        "max_rel_pct": max(r["rel_pct"] for r in rows),
        "min_rel_pct": min(r["rel_pct"] for r in rows),
    }


def sweep_summary(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    sw = json.loads(path.read_text())
    st = sw["stats"]
    rows = st["by_class"]["all"]["rows"]
    # the best fixed Δ > 0 against Δ = 0, paired: a gain only if its interval excludes 0
    pos = [r for r in rows if r["delta_s"] > 0 and r["mean_s"] is not None]
    best = min(pos, key=lambda r: r["mean_s"]) if pos else None
    gain = None
    if best is not None and best["diff_ci95_s"] is not None:
        gain = {
            "delta_s": best["delta_s"],
            "diff_s": best["diff_vs_ref_s"],
            "ci95_s": best["diff_ci95_s"],
            "significant": best["diff_vs_ref_s"] + best["diff_ci95_s"] < 0,
        }
    return {
        "scenario": sw["scenario"],
        "demand": sw["demand"],
        "duration_s": sw["duration_s"],
        "drain_s": sw["drain_s"],
        "replications": sw["replications"],
        "deltas_s": sw["deltas_s"],
        "runs_total": sw["runs_total"],
        "collisions": sw["collisions"],
        "teleports": sw["teleports"],
        "run_wall_s": sw["run_wall_s"],
        "stats": st,
        "optimum": st["optimum"],
        "best_positive": gain,
        "source": str(path),
    }


def gain_capture(sw: dict[str, Any] | None, cl: dict[str, Any] | None) -> dict[str, Any] | None:
    """The share of the best fixed Δ's gain that the closed loop captures (only where that
    gain is significant: the sweep's paired interval against Δ = 0 excludes 0)."""
    if sw is None or cl is None or not (sw["best_positive"] or {}).get("significant"):
        return None
    g = -sw["best_positive"]["diff_s"]
    mean, h = cl["paired_diff_s"]
    return {"gain_s": g, "captured_s": -mean, "share": -mean / g, "ci95_share": h / g}


def mechanism(mech: Path) -> dict[str, Any]:
    out = {}
    for p in sorted(mech.glob("*-s*.json")):
        s = json.loads(p.read_text())["summary"]
        out[p.stem] = s
    return out


def theta_run(mcap: Path) -> dict[str, Any]:
    nom: dict[int, float] = {}
    th: dict[int, tuple[float, float, float]] = {}
    for m in open_recording(mcap).messages():
        if m.kind == "obs":
            o = decode(m.data)
            nom[o.t] = o.nominal_T_s
        elif m.kind == "params":
            p = decode(m.data)
            th[p.t] = (p.T_s, p.gamma, p.rho)
    s = summarize((m.kind, m.data) for m in open_recording(mcap).messages())
    ks = sorted(k for k in th if k in nom and k >= WARM_S)  # dt = 1 s
    T = np.asarray([th[k][0] for k in ks])
    Lv = np.asarray([nom[k] for k in ks])
    g = np.asarray([th[k][1] for k in ks])
    rho = np.asarray([th[k][2] for k in ks])
    corr = (
        float(np.corrcoef(T, Lv)[0, 1])
        if len(ks) > 3 and np.std(Lv) > 1e-9 and np.std(T) > 0
        else None
    )
    tt = sorted(th)
    return {
        "error_whole_run": s["error"]["whole_run"],
        "corr_T_Lv": corr,
        "T_below_half_share": float((T < Lv / 2).mean()) if len(ks) else None,
        "gamma_q": [float(x) for x in np.quantile(g, [0.1, 0.5, 0.9])] if len(ks) else None,
        "rho_q": [float(x) for x in np.quantile(rho, [0.1, 0.5, 0.9])] if len(ks) else None,
        "series": {
            "t": tt[::10],
            "T_s": [th[k][0] for k in tt[::10]],
            "nominal_s": [nom.get(k, math.nan) for k in tt[::10]],
        },
    }


_THETA_NAME = re.compile(r"^(?P<sc>[a-z_]+)_s(?P<seed>\d+)_(?P<var>[a-z0-9]+)$")


def theta(d: Path) -> dict[str, dict[str, dict[int, dict[str, Any]]]]:
    out: dict[str, dict[str, dict[int, dict[str, Any]]]] = {}
    for p in sorted(d.glob("*.mcap")):
        m = _THETA_NAME.match(p.stem)
        if m:
            r = theta_run(p)
            out.setdefault(m["sc"], {}).setdefault(m["var"], {})[int(m["seed"])] = r
    return out


def _with_builds_note(md: str, created: str) -> str:
    """Say at the top which parts of REPORT.md come from which build (this line replaced)."""
    return report_builds.with_builds_note(md, "platoons", report_builds.platoons_line(created))


def build(runs_dir: Path, out: Path) -> dict[str, Any]:
    if not runs_dir.is_dir():
        raise UsageError(f"--platoons {runs_dir}: no such directory")
    t0 = time.perf_counter()
    hard = {n: sweep_summary(runs_dir / f"sweep-{n}" / "sweep.json") for n in SWEEPS}
    soft = {n: sweep_summary(runs_dir / "soft" / f"sweep-{n}" / "sweep.json") for n in SWEEPS}
    cls = {n: closed_loop(runs_dir / CL_DIRS[n]) for n in SWEEPS}
    res = {
        "runs_dir": str(runs_dir),
        "created_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "sweeps_hard": hard,
        "sweeps_soft": soft,
        "closed_loop": cls["stationary"],
        "closed_loops": cls,
        "gain_capture": {n: gain_capture(hard[n], cls[n]) for n in SWEEPS},
        "mechanism": mechanism(runs_dir / "mech"),
        "theta": theta(runs_dir / "theta"),
    }
    out.mkdir(parents=True, exist_ok=True)
    res["figures"] = report_platoons_md.figures(out, res)
    md = report_platoons_md.section(res, BEGIN, END)
    rep = out / "REPORT.md"
    old = rep.read_text() if rep.exists() else ""
    if BEGIN in old and END in old:
        new = old[: old.index(BEGIN)] + md + old[old.index(END) + len(END) :]
    else:
        new = old.rstrip("\n") + ("\n\n" if old else "") + md + "\n"
    rep.write_text(_with_builds_note(new, res["created_utc"]))
    res["wall_s"] = time.perf_counter() - t0
    (out / "platoons.json").write_text(json.dumps(clean_json(res), indent=1))
    return res
