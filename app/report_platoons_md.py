"""Figures and markdown of ``hqm report --platoons`` (see :mod:`hqm_twin.report_platoons`).

- ``platoons_sweep.png``: mean trip delay against Δ (95 % intervals) and the paired
  difference to Δ = 0, soft and hard platoons side by side; the simulated optimum, its
  not-significantly-worse set, the twin's closed-form Δ* (median, p10–p90) and the closed
  loop's applied Δ marked.
- ``platoons_mechanism.png``: discharge over the lane drop and the delay of the humans that
  crossed, per minute class (two platoons within 10 s / one / none), per platoon kind.
- ``platoons_theta.png``: learned T against L/v(t) per seed; γ and ρ p10–p50–p90 per run.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from hqm_twin.report_figures import _plt

KINDS = (("soft", "soft platoons (first build: Krauss, any lane, 0.5-s step)"),
         ("hard", "hard platoons (CACC string in one lane, 0.1-s step)"))  # fmt: skip
CLASSES = ("clustered", "single", "none")


def _f(x: float | None, d: int = 2) -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def _pm(v: list[float] | None, d: int = 2) -> str:
    if not v:
        return "—"
    return f"{_f(v[0], d)} ± {_f(v[1], d)}"


def _q(v: list[float] | None, d: int = 2) -> str:
    return "—" if not v else f"{v[1]:.{d}f} ({v[0]:.{d}f}–{v[2]:.{d}f})"


def _marks(
    res: dict[str, Any], name: str = "stationary"
) -> tuple[list[float] | None, dict[str, float] | None]:
    """The twin's closed-form Δ* (p10, p50, p90 over the free runs' medians) and the closed
    loop's applied Δ (share of steps > 0, median of those, max), for one sweep demand."""
    cl = (res.get("closed_loops") or {}).get(name)
    if not cl:
        return None, None
    cf = [r["free_closed_form_s"] for r in cl["rows"] if r["free_closed_form_s"]]
    ds = [float(np.median([c[i] for c in cf])) for i in range(3)] if cf else None
    loop = [r["loop"] for r in cl["rows"]]
    ap = {
        "share": float(np.mean([p["applied_share"] for p in loop])),
        "median_s": float(np.median([p["applied_median_s"] for p in loop if p["applied_share"]]))
        if any(p["applied_share"] for p in loop)
        else 0.0,
        "max_s": max(p["applied_max_s"] for p in loop),
    }
    return ds, ap


def figures(out: Path, res: dict[str, Any]) -> dict[str, str]:
    figs: dict[str, str] = {}
    plt = _plt()
    panels = [
        (k, n, res[f"sweeps_{k}"][n]) for n in ("stationary", "low") for k in ("soft", "hard")
    ]
    panels = [p for p in panels if p[2] is not None]
    if panels:
        fig, axes = plt.subplots(2, len(panels), figsize=(5 * len(panels), 7), squeeze=False,
                                 gridspec_kw={"height_ratios": [3, 2]})  # fmt: skip
        for j, (kind, name, sw) in enumerate(panels):
            top, bot = axes[0, j], axes[1, j]
            for cls, color, off in (("all", "k", 0.0), ("human", "tab:red", -0.1),
                                    ("cav", "tab:olive", 0.1)):  # fmt: skip
                rows = sw["stats"]["by_class"][cls]["rows"]
                x = np.asarray([r["delta_s"] for r in rows]) + off
                y = np.asarray([np.nan if r["mean_s"] is None else r["mean_s"] for r in rows])
                e = np.asarray([np.nan if r["ci95_s"] is None else r["ci95_s"] for r in rows])
                top.errorbar(x, y, yerr=np.nan_to_num(e), fmt="o-", ms=3, lw=1, capsize=2,
                             color=color, label=cls)  # fmt: skip
            rows = sw["stats"]["by_class"]["all"]["rows"]
            x = np.asarray([r["delta_s"] for r in rows])
            dy = np.asarray([np.nan if r["diff_vs_ref_s"] is None else r["diff_vs_ref_s"]
                             for r in rows])  # fmt: skip
            de = np.asarray([np.nan if r["diff_ci95_s"] is None else r["diff_ci95_s"]
                             for r in rows])  # fmt: skip
            bot.errorbar(x, dy, yerr=np.nan_to_num(de), fmt="o-", ms=3, lw=1, capsize=2, color="k")
            bot.axhline(0.0, color="0.5", lw=0.8)
            opt = sw["optimum"]
            near = opt["indistinguishable_s"] if opt else []
            bot.plot(near, [0.0] * len(near), "s", color="tab:green", ms=5, alpha=0.6,
                     label="not significantly worse than the optimum")  # fmt: skip
            ds, ap = _marks(res, name)
            for ax in (top, bot):
                if opt:
                    ax.axvline(opt["delta_s"], color="tab:green", lw=1.2, label="simulated optimum")
                if kind == "hard":
                    if ds is not None:
                        ax.axvspan(ds[0], ds[2], color="tab:blue", alpha=0.10,
                                   label="twin's closed-form Δ* p10–p90")  # fmt: skip
                        ax.axvline(ds[1], color="tab:blue", lw=1.5, ls="--",
                                   label=f"twin's closed-form Δ* {ds[1]:.1f} s")  # fmt: skip
                    if ap is not None:
                        ax.axvline(ap["median_s"], color="tab:orange", lw=2, ls="-.",
                                   label=f"closed loop's Δ: {ap['median_s']:.1f} s in "
                                   f"{ap['share']:.2%} of steps, else 0")  # fmt: skip
                if name == "stationary":
                    ax.axvline(4.5, color="tab:purple", lw=0.8, ls=":", label="paper's 4.5 s")
            dem = sw["demand"]
            top.set_title(
                f"{kind}, {name}: {dem['human_veh_per_h']:.0f} + {dem['cav_veh_per_h']:.0f} "
                f"veh/h\n{sw['duration_s']:g} s demand, {sw['replications']} CRN replications",
                fontsize=9,
            )
            top.set_ylabel("mean trip delay [s]")
            bot.set_ylabel("paired diff. to Δ = 0 [s]")
            bot.set_xlabel("platoon headway Δ [s]")
            top.grid(alpha=0.3)
            bot.grid(alpha=0.3)
            top.legend(fontsize=6, loc="upper left")
            bot.legend(fontsize=6, loc="upper left")
        fig.tight_layout()
        fig.savefig(out / "platoons_sweep.png", dpi=110)
        plt.close(fig)
        figs["sweep"] = "platoons_sweep.png"
    mech = res.get("mechanism") or {}
    if mech:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        names = sorted(mech)
        w = 0.8 / max(1, len(names))
        for i, n in enumerate(names):
            s = mech[n]
            x = np.arange(len(CLASSES)) + (i - (len(names) - 1) / 2) * w
            for ax, k in zip(axes, ("discharge_veh_per_h", "human_delay_s"), strict=True):
                y = [s[c][k][0] for c in CLASSES]
                e = [s[c][k][1] if math.isfinite(s[c][k][1]) else 0 for c in CLASSES]
                ax.bar(x, y, w, yerr=e, capsize=3, label=n)
        for ax, lab in zip(axes, ("discharge over the lane drop [veh/h]",
                                  "delay of the humans crossing [s]"), strict=True):  # fmt: skip
            ax.set_xticks(range(len(CLASSES)))
            ax.set_xticklabels(["≥ 2 platoons\nwithin 10 s", "one platoon", "no platoon"])
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3, axis="y")
            ax.legend(fontsize=7)
        fig.suptitle("per minute, SUMO's instant induction loops + tripinfo (95 % intervals)",
                     fontsize=9)  # fmt: skip
        fig.tight_layout()
        fig.savefig(out / "platoons_mechanism.png", dpi=110)
        plt.close(fig)
        figs["mechanism"] = "platoons_mechanism.png"
    th = res.get("theta") or {}
    ns = th.get("nonstationary", {})
    if ns:
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        for var, ls in (("off", ":"), ("band", "-")):
            for seed, r in sorted(ns.get(var, {}).items()):
                s = r["series"]
                lab = f"T, {var}, seed {seed} (corr {_f(r['corr_T_Lv'])})"
                axes[0].plot(s["t"], s["T_s"], ls, lw=0.8, label=lab)
        any_r = next(iter(next(iter(ns.values())).values()))
        axes[0].plot(any_r["series"]["t"], any_r["series"]["nominal_s"], "k", lw=1.5,
                     label="L/v(t)")  # fmt: skip
        axes[0].set_xlabel("t [s]")
        axes[0].set_ylabel("T [s]")
        axes[0].set_title("non-stationary: learned T against L/v(t)", fontsize=9)
        axes[0].legend(fontsize=6)
        labels, gq, rq = [], [], []
        for sc in sorted(th):
            for var in sorted(th[sc]):
                for seed, r in sorted(th[sc][var].items()):
                    if r["gamma_q"]:
                        labels.append(f"{sc[:4]} {var} s{seed}")
                        gq.append(r["gamma_q"])
                        rq.append(r["rho_q"])
        for ax, q, name, ref in ((axes[1], gq, "γ", (2.5, 3.0)), (axes[2], rq, "ρ", None)):
            q = np.asarray(q, float).reshape(-1, 3)
            if not len(q):
                ax.set_title(f"{name}: no step after 400 s", fontsize=9)
                continue
            x = np.arange(len(q))
            ax.errorbar(x, q[:, 1], yerr=[q[:, 1] - q[:, 0], q[:, 2] - q[:, 1]], fmt="o",
                        capsize=3)  # fmt: skip
            if ref:
                ax.axhspan(*ref, color="tab:purple", alpha=0.15, label="paper 2.5–3")
                ax.legend(fontsize=7)
            ax.set_xticks(x)
            ax.set_xticklabels(labels, rotation=60, fontsize=6, ha="right")
            ax.set_title(f"{name} after 400 s: median and p10–p90", fontsize=9)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "platoons_theta.png", dpi=110)
        plt.close(fig)
        figs["theta"] = "platoons_theta.png"
    return figs


def _sweep_table(sw: dict[str, Any]) -> list[str]:
    st = sw["stats"]["by_class"]
    lines = [
        "| Δ [s] | mean delay, all [s] | paired diff. to Δ = 0 [s] | humans [s] | CAVs [s] |",
        "|---|---|---|---|---|",
    ]
    for r, h, c in zip(st["all"]["rows"], st["human"]["rows"], st["cav"]["rows"], strict=True):
        lines.append(
            f"| {r['delta_s']:g} | {_f(r['mean_s'])} ± {_f(r['ci95_s'])} | "
            f"{_f(r['diff_vs_ref_s'])} ± {_f(r['diff_ci95_s'])} | {_f(h['mean_s'])} | "
            f"{_f(c['mean_s'])} |"
        )
    return lines


def section(res: dict[str, Any], begin: str, end: str) -> str:
    L = [
        begin,
        "## Hard platoons (issue 11) — this build",
        "",
        f"Made by `hqm report --platoons {res['runs_dir']}` on {res['created_utc']} UTC from "
        "runs already made on this build (listed with each table); nothing in this section is "
        "from the first build except the soft-platoon sweeps, which are that build's own "
        "(`report/sweep-*`, soft platoons, 2-h demand) and are drawn beside the hard ones "
        "as they are.",
        "",
    ]
    figs = res.get("figures", {})
    # ---------------------------------------------------------------- mechanism
    mech = res.get("mechanism") or {}
    L += ["### The mechanism, from SUMO's own outputs", ""]
    if mech:
        L += [
            "Per minute after a 5-min warm-up (stationary, Δ = 0): discharge over the lane "
            "drop (SUMO instant induction loops 1 m into each bottleneck lane) and the mean "
            "trip delay of the humans that crossed in that minute (tripinfo), by minute class: "
            "*≥ 2 platoons* = a platoon arrived ≤ 10 s after the one before it; *none* = no "
            "platoon arrived. Mean ± 95 % t-interval over the minutes "
            "(`benchmarks/mechanism.py --scenario S --seed 1 --out DIR`).",
            "",
            "| run | minute class | minutes | discharge [veh/h] | humans' delay [s] |",
            "|---|---|---|---|---|",
        ]
        for n in sorted(mech):
            for c in CLASSES:
                s = mech[n][c]
                L.append(
                    f"| {n} | {c} | {s['minutes']} | {_pm(s['discharge_veh_per_h'], 0)} | "
                    f"{_pm(s['human_delay_s'], 1)} |"
                )
        for n in sorted(mech):
            s = mech[n]
            cq, nq = s["clustered"]["discharge_veh_per_h"][0], s["none"]["discharge_veh_per_h"][0]
            verdict = (
                "no capacity loss from clustering (the clustered minutes discharge more)"
                if cq >= nq
                else "clustered minutes discharge less than minutes without platoons"
            )
            L.append(f"- {n}: {verdict}: {cq:.0f} against {nq:.0f} veh/h.")
        L += [
            "",
            "The paper's mechanism (clusters of platoons cut the bottleneck's capacity, which "
            "headway regulation relieves) does not appear on this testbed: a CACC string at "
            "τ = 0.5 s carries more vehicles per hour in its lane than the human flow it "
            "displaces.",
            "",
        ]
        if "mechanism" in figs:
            L += [f"![mechanism]({figs['mechanism']})", ""]
    else:
        L += ["(no `mech/*.json` in the runs directory: not shown)", ""]
    # ---------------------------------------------------------------- sweeps
    L += ["### The headway sweep, both platoon kinds", ""]
    for n in ("stationary", "low"):
        for kind, kname in KINDS:
            sw = res[f"sweeps_{kind}"][n]
            if sw is None:
                L += [f"- {kname}, {n}: no sweep in the runs directory.", ""]
                continue
            opt = sw["optimum"]
            dem = sw["demand"]
            bp = sw["best_positive"]
            L += [
                f"**{n}, {kname}** — {dem['human_veh_per_h']:.0f} + {dem['cav_veh_per_h']:.0f} "
                f"veh/h, {sw['duration_s']:g} s of demand + drain (≤ {sw['drain_s']:g} s), "
                f"{sw['replications']} common-random-number replications per Δ, "
                f"{sw['runs_total']} runs, {sw['collisions']} collisions, {sw['teleports']} "
                f"teleports (`{sw['source']}`).",
                "",
                *_sweep_table(sw),
                "",
                f"Simulated optimum Δ = {opt['delta_s']:g} s (bootstrap 95 % "
                f"{opt['bootstrap']['lo_s']:g}–{opt['bootstrap']['hi_s']:g} s); not "
                "significantly worse than it (the near-optimal set): "
                + ", ".join(f"{d:g}" for d in opt["indistinguishable_s"])
                + " s."
                + (
                    f" Best Δ > 0: {bp['delta_s']:g} s, {bp['diff_s']:+.2f} ± {bp['ci95_s']:.2f} s "
                    f"against Δ = 0 ({'significant' if bp['significant'] else 'not significant'})."
                    if bp
                    else ""
                ),
                "",
            ]
        ds, ap = _marks(res, n)
        if ds is not None:
            L += [
                f"The twin's closed-form Δ* = (l/γ)/(F − b) on the {n} closed-loop pairs' free "
                f"runs (median of the per-seed second-half medians): {ds[1]:.2f} s (p10–p90 "
                f"{ds[0]:.2f}–{ds[2]:.2f} s); the closed loop applied Δ > 0 in {ap['share']:.2%} "
                f"of its steps (median of those {ap['median_s']:.2f} s, at most "
                f"{ap['max_s']:.2f} s), else 0.",
                "",
            ]
    if "sweep" in figs:
        L += [f"![sweep]({figs['sweep']})", ""]
    for n in ("stationary", "low"):
        L += _closed_loop_md(res, n)
    return _theta_md(res, L, figs, end)


def _closed_loop_md(res: dict[str, Any], n: str) -> list[str]:
    cl = (res.get("closed_loops") or {}).get(n)
    L = [f"### Closed loop against no control ({n})", ""]
    if cl:
        dur = cl.get("duration_s")
        L += [
            f"`hqm run --scenario {n} --seed N --tripinfo [--close-loop]`"
            + (f" ({dur:g} s)" if dur else "")
            + ", trainer and decision defaults (guarded); mean trip delay = timeLoss + "
            "departDelay of every vehicle in SUMO's tripinfo.",
            "",
            "| seed | no control [s] | closed loop [s] | change | steps with Δ > 0 | "
            "decisions | twin T_free_band |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in cl["rows"]:
            p = r["loop"]
            tot = sum(p["codes"].values()) or 1
            dec = ", ".join(f"{k} {v / tot:.0%}" for k, v in p["codes"].items())
            L.append(
                f"| {r['seed']} | {r['free_s']:.2f} | {r['loop_s']:.2f} | {r['rel_pct']:+.2f} % "
                f"| {p['applied_share']:.1%} | {dec} | {p['T_free_band']} |"
            )
        m, h = cl["paired_diff_s"]
        L += [
            f"| paired (loop − free), n = {len(cl['rows'])} | | {m:+.3f} ± {h:.3f} s | | | | |",
            "",
            f"Seeds 1–4 within 2 % of no control (|change| ≤ 2 %): "
            f"{'yes' if cl['within_pct_seeds_1_4'] else 'NO'}; no worse than +2 %: "
            f"{'yes' if cl['no_worse_pct_seeds_1_4'] else 'NO'}. Over all seeds the change "
            f"runs from {cl['min_rel_pct']:+.2f} % to {cl['max_rel_pct']:+.2f} %.",
        ]
        gc = (res.get("gain_capture") or {}).get(n)
        sw = res["sweeps_hard"][n]
        if gc:
            L.append(
                f"The sweep's best fixed Δ gains {gc['gain_s']:.2f} s over Δ = 0; the closed loop "
                f"captures {gc['captured_s']:+.2f} s of it, a share of {gc['share']:.0%} ± "
                f"{gc['ci95_share']:.0%} (paired, {len(cl['rows'])} seeds)."
            )
        elif sw is not None:
            L.append(
                "No fixed Δ > 0 is significantly better than Δ = 0 in the hard-platoon sweep at "
                "this demand, so there is no gain for the closed loop to capture; doing no harm "
                "is the whole criterion here."
            )
        L.append("")
    else:
        L += ["(no `free-sN` + `loop-sN` pairs in the runs directory)", ""]
    return L


def _theta_md(res: dict[str, Any], L: list[str], figs: dict[str, str], end: str) -> str:
    th = res.get("theta") or {}
    L += ["### θ: T tracking, γ and ρ with their spread", ""]
    if th:
        L += [
            "After 400 s. *band* = the trainer defaults of this build (T searched within "
            "`T_free_band` = 0.85 of the obs' L/v_free(t)); *off* = the same obs with the band "
            "off (the recordings were made with it off; the band variant is an `hqm replay --out "
            "--set T_free_band=0.85` what-if of them, which is what `hqm run` now does: the twin "
            "does not act on SUMO without `--close-loop`).",
            "",
            "| scenario | variant | seed | nowcast error, whole run | corr(T, L/v) | "
            "T < L/(2v) | γ p50 (p10–p90) | ρ p50 (p10–p90) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for sc in sorted(th):
            for var in sorted(th[sc]):
                runs = th[sc][var]
                for seed, r in sorted(runs.items()):
                    low = r["T_below_half_share"]
                    L.append(
                        f"| {sc} | {var} | {seed} | {100 * r['error_whole_run']:.2f} % | "
                        f"{_f(r['corr_T_Lv'])} | "
                        f"{'—' if low is None else f'{low:.1%}'} | {_q(r['gamma_q'])} | "
                        f"{_q(r['rho_q'])} |"
                    )
                g = [r["gamma_q"][1] for r in runs.values() if r["gamma_q"]]
                rh = [r["rho_q"][1] for r in runs.values() if r["rho_q"]]
                if len(g) > 1:
                    L.append(
                        f"| {sc} | {var} | mean ± sd of the medians | | | | "
                        f"{np.mean(g):.2f} ± {np.std(g, ddof=1):.2f} | "
                        f"{np.mean(rh):.2f} ± {np.std(rh, ddof=1):.2f} |"
                    )
        L += [
            "",
            "γ is learned well below the paper's 2.5–3 on every run; ρ spreads over most of its "
            "range between seeds: neither is identified as sharply as the paper reports.",
            "",
        ]
        if "theta" in figs:
            L += [f"![theta]({figs['theta']})", ""]
    L.append(end)
    return "\n".join(L)
