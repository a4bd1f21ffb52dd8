"""The PNG figures of ``hqm report`` (matplotlib, Agg backend: no display needed).

- ``counts.png``: total vehicles m+n on the section, SUMO against the twin's nowcast m̂+n̂
  (defaults and the paper's trainer, both J₁ forms), first seed, one panel per scenario.
- ``forecast.png``: the published forecast for t+H (issued at t, drawn at t+H) with its 90 %
  interval as a band against the observed m+n, per horizon, first seed, one row per scenario;
  titles carry the run's forecast / persistence error and coverage.
- ``theta_T.png``: learned T against its nominal L/v(t), every seed, per scenario.
- ``sweep.png``: average trip delay against Δ with 95 % intervals (top), the paired
  difference to Δ = 0 (bottom), the simulated optimum's bootstrap interval and the twin's Δ*
  (median and p10–p90 band), per sweep demand.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _series(run: dict[str, Any], which: str) -> dict[str, np.ndarray]:
    stem = run[which].get("stem", which)
    name = "series.npz" if which == "defaults" else f"{stem}_series.npz"
    with np.load(Path(run["dir"]) / name) as z:
        return {k: z[k] for k in z.files}


def counts_figure(path: Path, runs: list[dict[str, Any]], names: list[str]) -> None:
    plt = _plt()
    first = {n: min((r for r in runs if r["scenario"] == n), key=lambda r: r["seed"])
             for n in names if any(r["scenario"] == n for r in runs)}  # fmt: skip
    fig, axes = plt.subplots(len(first), 1, figsize=(11, 2.6 * len(first)), squeeze=False)
    for ax, (n, r) in zip(axes[:, 0], first.items(), strict=True):
        d, p, x = _series(r, "defaults"), _series(r, "paper"), _series(r, "paper_windowed")
        t = d["pred_t"] / 60.0
        ax.plot(t, d["pred_total"], color="0.45", lw=0.8, label="SUMO m+n")
        ax.plot(t, d["pred_total_hat"], color="tab:blue", lw=0.8, label="twin (defaults)")
        ax.plot(p["pred_t"] / 60.0, p["pred_total_hat"], color="tab:orange", lw=0.6,
                alpha=0.7, label="paper's trainer (full J1)")  # fmt: skip
        ax.plot(x["pred_t"] / 60.0, x["pred_total_hat"], color="tab:green", lw=0.6,
                alpha=0.7, label="paper's trainer, windowed J1")  # fmt: skip
        e = [r[v]["error"]["whole_run"] or 0.0 for v in ("defaults", "paper", "paper_windowed")]
        ax.set_title(
            f"{n}, seed {r['seed']}: nowcast error {100 * e[0]:.2f} % (paper's trainer: "
            f"full J1 {100 * e[1]:.2f} %, windowed J1 {100 * e[2]:.2f} %)",
            fontsize=10,
        )
        ax.set_ylabel("vehicles")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [min]")
    axes[0, 0].legend(loc="upper left", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def forecast_figure(path: Path, runs: list[dict[str, Any]], names: list[str]) -> None:
    first = {n: min((r for r in runs if r["scenario"] == n), key=lambda r: r["seed"])
             for n in names if any(r["scenario"] == n for r in runs)}  # fmt: skip
    forecast_panels(
        path,
        [(f"{n}, seed {r['seed']}", _series(r, "defaults"), r["defaults"]["error"])
         for n, r in first.items()],
    )  # fmt: skip


def forecast_panels(
    path: Path, rows: list[tuple[str, dict[str, np.ndarray], dict[str, Any]]]
) -> None:
    """One row per (title, series of :func:`report.extract_series`, summary error), one column
    per horizon: the forecast issued H s before, drawn at the time it is for, with its band."""
    plt = _plt()
    hs = (60, 300)
    fig, axes = plt.subplots(
        len(rows), len(hs), figsize=(12, 2.6 * len(rows)), squeeze=False, sharex=True
    )
    for row, (name, d, e) in zip(axes, rows, strict=True):
        for ax, h in zip(row, hs, strict=True):
            ax.plot(d["pred_t"] / 60.0, d["pred_total"], color="0.35", lw=0.7, label="SUMO m+n")
            if f"fc_{h}" in d:
                tgt = d["pred_t"] + round(h / 1.0)  # drawn at the time it is for (1-s steps)
                inside = tgt <= d["pred_t"][-1]  # targets the run observed
                t = tgt[inside] / 60.0
                lo, hi = d[f"lo_{h}"][inside], d[f"hi_{h}"][inside]
                if np.isfinite(lo).any():
                    ax.fill_between(t, lo, hi, color="tab:green", alpha=0.25, lw=0,
                                    label="90 % interval")  # fmt: skip
                ax.plot(t, d[f"fc_{h}"][inside], color="tab:green", lw=0.8,
                        label=f"forecast issued {h} s before")  # fmt: skip
            fc, pers = e.get(f"forecast_{h}s"), e.get(f"persistence_{h}s")
            cov = e.get(f"coverage_{h}s")
            title = f"{name}, {h} s ahead"
            if fc is not None and pers is not None:
                title += f": error {100 * fc:.1f} % (persistence {100 * pers:.1f} %)"
            if cov is not None:
                title += f", coverage {100 * cov:.1f} %"
            ax.set_title(title, fontsize=9)
            ax.grid(alpha=0.3)
        row[0].set_ylabel("vehicles")
    for ax in axes[-1]:
        ax.set_xlabel("time [min]")
    axes[0, 0].legend(loc="upper left", fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def theta_figure(path: Path, runs: list[dict[str, Any]], names: list[str]) -> None:
    plt = _plt()
    present = [n for n in names if any(r["scenario"] == n for r in runs)]
    fig, axes = plt.subplots(len(present), 1, figsize=(11, 2.6 * len(present)), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, n in zip(axes[:, 0], present, strict=True):
        rs = sorted((r for r in runs if r["scenario"] == n), key=lambda r: r["seed"])
        for i, r in enumerate(rs):
            d = _series(r, "defaults")
            ax.plot(d["params_t"] / 60.0, d["T_s"], lw=0.8, color=colors[i % len(colors)],
                    label=f"T, defaults, seed {r['seed']}")  # fmt: skip
        p = _series(rs[0], "paper")
        ax.plot(p["params_t"] / 60.0, p["T_s"], lw=0.7, ls=":", color="tab:green",
                label=f"T, paper's trainer (full J1), seed {rs[0]['seed']}")  # fmt: skip
        d0 = _series(rs[0], "defaults")
        ax.plot(d0["obs_t"] / 60.0, d0["nominal_T_s"], color="k", lw=1.5, ls="--",
                label="nominal L/v(t)")  # fmt: skip
        ax.set_title(f"{n}: learned traverse time T", fontsize=10)
        ax.set_ylabel("T [s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time [min]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_figure(path: Path, sweeps: dict[str, Any]) -> None:
    plt = _plt()
    names = list(sweeps)
    fig, axes = plt.subplots(2, len(names), figsize=(6 * len(names), 7), squeeze=False,
                             sharex="col", gridspec_kw={"height_ratios": [3, 2]})  # fmt: skip
    for j, n in enumerate(names):
        sw = sweeps[n]
        st = sw["stats"]["by_class"]
        top, bot = axes[0, j], axes[1, j]
        for cls, color, off in (("all", "k", 0.0), ("human", "tab:red", -0.08),
                                ("cav", "tab:olive", 0.08)):  # fmt: skip
            rows = st[cls]["rows"]
            x = np.asarray([r["delta_s"] for r in rows]) + off
            y = np.asarray([np.nan if r["mean_s"] is None else r["mean_s"] for r in rows])
            e = np.asarray([np.nan if r["ci95_s"] is None else r["ci95_s"] for r in rows])
            top.errorbar(x, y, yerr=np.nan_to_num(e), fmt="o-", ms=3, lw=1, capsize=2,
                         color=color, label=cls)  # fmt: skip
        rows = st["all"]["rows"]
        x = np.asarray([r["delta_s"] for r in rows])
        dy = np.asarray([np.nan if r["diff_vs_ref_s"] is None else r["diff_vs_ref_s"]
                         for r in rows])  # fmt: skip
        de = np.asarray([np.nan if r["diff_ci95_s"] is None else r["diff_ci95_s"]
                         for r in rows])  # fmt: skip
        bot.errorbar(x, dy, yerr=np.nan_to_num(de), fmt="o-", ms=3, lw=1, capsize=2, color="k")
        bot.axhline(0.0, color="0.5", lw=0.8)
        opt = sw["optimum"]
        for ax in (top, bot):
            if opt:
                b = opt["bootstrap"]
                ax.axvspan(b["lo_s"] - 0.1, b["hi_s"] + 0.1, color="tab:green", alpha=0.12,
                           label="optimum: bootstrap 95 %")  # fmt: skip
                ax.axvline(opt["delta_s"], color="tab:green", lw=1.2, label="simulated optimum")
            ds = sw["twin_delta_star_s"]
            if ds is not None:
                lo, hi = sw["twin_delta_star_p10_s"], sw["twin_delta_star_p90_s"]
                if lo is not None and hi is not None:
                    ax.axvspan(lo, hi, color="tab:blue", alpha=0.10, hatch="//",
                               label="twin Δ* p10–p90")  # fmt: skip
                ax.axvline(ds, color="tab:blue", lw=1.5, ls="--", label="twin Δ* (median)")
            if n == "stationary":
                ax.axvline(4.5, color="tab:purple", lw=0.8, ls=":", label="paper optimum 4.5 s")
        dem = sw["demand"]
        top.set_title(
            f"{n}: {dem['human_veh_per_h']:.0f} + {dem['cav_veh_per_h']:.0f} veh/h, "
            f"{sw['replications']} CRN replications",
            fontsize=10,
        )
        top.set_ylabel("mean trip delay [s]")
        bot.set_ylabel("paired diff. to Δ=0 [s]")
        bot.set_xlabel("platoon headway Δ [s]")
        top.grid(alpha=0.3)
        bot.grid(alpha=0.3)
        top.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_all(
    out: Path, runs: list[dict[str, Any]], sweeps: dict[str, Any], names: list[str]
) -> dict[str, str]:
    """Write every figure into ``out``; returns name -> file name (relative to ``out``)."""
    figs: dict[str, str] = {}
    if runs:
        counts_figure(out / "counts.png", runs, names)
        figs["counts"] = "counts.png"
        forecast_figure(out / "forecast.png", runs, names)
        figs["forecast"] = "forecast.png"
        theta_figure(out / "theta_T.png", runs, names)
        figs["theta_T"] = "theta_T.png"
    if sweeps:
        sweep_figure(out / "sweep.png", sweeps)
        figs["sweep"] = "sweep.png"
    return figs
