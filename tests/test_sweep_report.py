"""``hqm sweep`` and ``hqm report``: statistics on known numbers, then a tiny real report.

The tiny report is real end to end: ``hqm run`` (libsumo + zenoh + MCAP) on the five
scenarios (the shipped two and the three extra ones) for a short run, what-if replays with
the paper's trainer, and three SUMO sweeps of two Δ values × two replications. Its files are
checked for existence and sane values, its PNGs for validity, and REPORT.md's table against
results.json and the per-run summaries.
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from hqm_twin.bus import session as bus
from hqm_twin.report import ReportOptions, build_report, parse_seeds
from hqm_twin.report_md import NUM_RE, parse_table
from hqm_twin.report_platoons import BEGIN, END, build, gain_capture, trip_delay
from hqm_twin.run import RunOptions
from hqm_twin.run import run as hqm_run
from hqm_twin.sweep import analyze, contains, parse_deltas, t95

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DURATION = 150.0
DELTAS = (0.0, 4.0)


# --------------------------------------------------------------------------- pure parts


def test_parse_deltas_grid_and_list() -> None:
    g = parse_deltas("0:10:0.5")
    assert len(g) == 21 and g[0] == 0.0 and g[-1] == 10.0 and g[9] == 4.5
    assert parse_deltas("4,0,2.5") == (0.0, 2.5, 4.0)
    for bad in ("", "0:10", "10:0:1", "0:10:0", "a,b", "-1,2"):
        with pytest.raises(ValueError):
            parse_deltas(bad)


def test_parse_seeds() -> None:
    assert parse_seeds("3") == (1, 2, 3)
    assert parse_seeds("2,7") == (2, 7)
    with pytest.raises(ValueError):
        parse_seeds("0")


def test_t_quantiles() -> None:
    # scipy's Student t: exact where the old table-plus-formula was off by -0.003 at df 31
    assert t95(1) == pytest.approx(12.7062047, abs=1e-6)
    assert t95(9) == pytest.approx(2.2621572, abs=1e-6)
    assert t95(31) == pytest.approx(2.0395134, abs=1e-6)
    assert t95(40) == pytest.approx(2.0210754, abs=1e-6)
    assert t95(10_000) == pytest.approx(1.9602012, abs=1e-6)
    assert math.isnan(t95(0))


def _synthetic_runs(deltas, reps, curve, spread, noise, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, spread, size=len(reps))  # the seed effect, common to every Δ
    runs = []
    for j, r in enumerate(reps):
        for d in deltas:
            v = 30.0 + base[j] + curve(d) + rng.normal(0.0, noise)
            runs.append({"delta_s": d, "rep": r, "delay_all_s": v, "delay_human_s": v,
                         "delay_cav_s": v + 1})  # fmt: skip
    return runs


def test_analyze_finds_the_optimum_and_pairing_narrows_the_interval() -> None:
    deltas = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    reps = list(range(12))
    runs = _synthetic_runs(deltas, reps, lambda d: 0.5 * (d - 4.0) ** 2, spread=20.0, noise=0.3)
    st = analyze(runs, deltas, reps, n_boot=500)
    rows = st["by_class"]["all"]["rows"]
    opt = st["optimum"]
    assert opt["delta_s"] == 4.0
    assert opt["bootstrap"]["lo_s"] <= 4.0 <= opt["bootstrap"]["hi_s"]
    assert opt["bootstrap"]["hi_s"] - opt["bootstrap"]["lo_s"] <= 2.0
    assert sum(opt["bootstrap"]["share"].values()) == pytest.approx(1.0)
    assert 0.0 not in opt["indistinguishable_s"] and 4.0 in opt["indistinguishable_s"]
    # the seed spread (20 s) swamps the per-Δ intervals; the paired ones do not see it
    assert rows[4]["ci95_s"] > 5.0
    assert rows[4]["diff_ci95_s"] < 1.0
    assert rows[4]["diff_vs_ref_s"] == pytest.approx(-8.0, abs=0.6)
    assert rows[0]["diff_vs_ref_s"] == 0.0
    # the mean is the plain mean over replications
    vals = [r["delay_all_s"] for r in runs if r["delta_s"] == 2.0]
    assert rows[2]["mean_s"] == pytest.approx(float(np.mean(vals)))
    assert st["by_class"]["cav"]["rows"][2]["mean_s"] == pytest.approx(float(np.mean(vals)) + 1)
    inside = contains(opt, 4.2, grid_step=1.0)
    assert inside == {"bootstrap": True, "indistinguishable": True}
    assert contains(opt, 0.0, grid_step=1.0)["indistinguishable"] is False


def test_analyze_flat_curve_gives_a_wide_set() -> None:
    deltas = [0.0, 1.0, 2.0, 3.0]
    reps = list(range(4))
    runs = _synthetic_runs(deltas, reps, lambda d: 0.0, spread=5.0, noise=1.0, seed=3)
    opt = analyze(runs, deltas, reps, n_boot=500)["optimum"]
    assert len(opt["indistinguishable_s"]) >= 3  # nothing resolves a flat curve


# --------------------------------------------------------------------------- tiny real report


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, ReportOptions]:
    out = tmp_path_factory.mktemp("report")
    opts = ReportOptions(
        out=out,
        seeds=(1,),
        duration_s=DURATION,
        upstream_m=1500,  # the 1.5-km road: 150 s of traffic reach the section
        deltas=DELTAS,
        replications=2,
        jobs=2,
        progress=False,
        command="pytest tiny report",
    )
    return out, build_report(opts), opts


def test_every_file_is_written(tiny) -> None:
    out, _, _ = tiny
    for name in ("REPORT.md", "results.json", "runs.csv", "counts.png", "forecast.png",
                 "theta_T.png", "sweep.png", "scenarios/moderate.toml", "scenarios/low.toml",
                 "scenarios/long.toml"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for sw in ("stationary", "low", "moderate"):
        for name in ("sweep.csv", "sweep.json", "runs.jsonl"):
            assert (out / f"sweep-{sw}" / name).stat().st_size > 0
    for sc in ("stationary", "nonstationary", "moderate", "low", "long"):
        d = out / "runs" / f"{sc}-s1"
        for name in ("run.mcap", "summary.json", "paper.mcap", "paper.summary.json",
                     "paper_windowed.mcap", "paper_windowed.summary.json"):  # fmt: skip
            assert (d / name).stat().st_size > 0, (sc, name)


def test_the_road_is_shown_with_the_scenarios(tiny) -> None:
    out, res, _ = tiny
    assert {sc["upstream_m"] for sc in res["scenarios"].values()} == {1500.0}
    assert all(sw["upstream_m"] == 1500.0 for sw in res["sweeps"].values())
    assert "road before the section (`road.upstream_m`) 1500 m" in (out / "REPORT.md").read_text()


def test_figures_are_valid_pngs(tiny) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.image as mpimg

    out, res, _ = tiny
    assert set(res["figures"]) == {"counts", "forecast", "theta_T", "sweep"}
    for f in res["figures"].values():
        data = (out / f).read_bytes()
        assert data[:8] == PNG_MAGIC
        img = mpimg.imread(out / f)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert float(np.std(img)) > 0.01  # not a blank canvas
        assert f"]({f})" in (out / "REPORT.md").read_text()


def test_run_values_are_sane(tiny) -> None:
    _, res, _ = tiny
    assert [r["scenario"] for r in res["runs"]] == ["stationary", "nonstationary", "moderate",
                                                    "low", "long"]  # fmt: skip
    for r in res["runs"]:
        for var in ("defaults", "paper", "paper_windowed"):
            v = r[var]
            assert 0.0 < v["error"]["whole_run"] < 0.5, (r["scenario"], var)
            assert v["error"]["after_warmup"] is None  # the run is shorter than 400 s
            th = v["theta"]
            assert 2 <= th["T_s"] <= 200 and 0.05 <= th["rho"] <= 1
            assert 720 <= th["F_veh_per_h"] <= 18000 and 1 <= th["gamma"] <= 6
            assert v["messages"]["obs"] == DURATION
        assert all(r["defaults"]["checks"].values())
        assert r["defaults"]["publisher"]["collisions"] == 0
    # the paper's trainer is another trainer on the same data: other θ paths
    st = next(r for r in res["runs"] if r["scenario"] == "stationary")
    assert st["defaults"]["error"]["whole_run"] != st["paper"]["error"]["whole_run"]
    # with less history than J1's 600-s window, the windowed and the full J1 are the same
    assert st["paper"]["theta"] == st["paper_windowed"]["theta"]
    assert st["paper"]["error"] == st["paper_windowed"]["error"]


def test_sweep_values_are_sane_and_csv_matches_json(tiny) -> None:
    out, res, _ = tiny
    for name, sw in res["sweeps"].items():
        assert sw["deltas_s"] == list(DELTAS) and sw["replications"] == 2
        assert sw["collisions"] == 0 and sw["unfinished"] == 0
        data = json.loads((out / f"sweep-{name}" / "sweep.json").read_text())
        with (out / f"sweep-{name}" / "sweep.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == len(DELTAS) * 2 == len(data["runs"])
        for row, run in zip(rows, data["runs"], strict=True):
            assert float(row["delta_s"]) == run["delta_s"]
            assert float(row["delay_all_s"]) == pytest.approx(run["delay_all_s"], rel=1e-12)
            assert 0.0 < run["delay_all_s"] < 300.0 and run["trips"] > 100
            assert run["delay_human_s"] > 0 and run["delay_cav_s"] > 0
            if run["delta_s"] > 0 and run["platoons_passed"] > 1:
                assert run["platoon_gap_min_s"] >= run["delta_s"] - 0.5  # the controller acts
        # CRN: the same seeds at every Δ, so the same number of demanded vehicles
        for rep in (0, 1):
            trips = {r["trips"] for r in data["runs"] if r["rep"] == rep}
            assert len(trips) == 1
        allrows = sw["stats"]["by_class"]["all"]["rows"]
        m0 = np.mean([r["delay_all_s"] for r in data["runs"] if r["delta_s"] == 0.0])
        assert allrows[0]["mean_s"] == pytest.approx(m0)
        assert sw["optimum"]["delta_s"] in DELTAS


def _cell_numbers(cell: str) -> list[float]:
    return [float(x) for x in NUM_RE.findall(cell.replace("−", "-"))]


def _subsequence(want: list[float], got: list[float]) -> bool:
    """Every wanted number appears in ``got``, in order (labels like p10 may sit between)."""
    it = iter(got)
    return all(any(abs(g - w) < 1e-9 for g in it) for w in want)


def test_report_table_figures_are_the_json_results(tiny) -> None:
    out, _, _ = tiny
    md = (out / "REPORT.md").read_text()
    table = parse_table(md)
    results = json.loads((out / "results.json").read_text())
    assert len(table) == len(results["table"]) >= 15
    for row in results["table"]:
        cells = table[row["figure"]]
        assert cells[0] == row["paper"]
        for cell, col in zip(cells[1:], ("defaults", "paper", "paper_windowed"), strict=True):
            want = [round(v, d) for v, d in row["cells"][col]["values"]]
            assert _subsequence(want, _cell_numbers(cell)), (row["figure"], cell, want)
    # and the JSON's table comes from the per-run summaries
    runs = {(r["scenario"], r["seed"]): r for r in results["runs"]}
    st = runs[("stationary", 1)]
    cell = table["nowcast error, whole run, stationary"]
    assert _cell_numbers(cell[1])[0] == pytest.approx(
        round(100 * st["defaults"]["error"]["whole_run"], 2)
    )
    assert _cell_numbers(cell[2])[0] == pytest.approx(
        round(100 * st["paper"]["error"]["whole_run"], 2)
    )
    assert _cell_numbers(cell[3])[0] == pytest.approx(
        round(100 * st["paper_windowed"]["error"]["whole_run"], 2)
    )
    ns = runs[("nonstationary", 1)]
    cell = table["nowcast error, whole run, non-stationary"]
    assert _cell_numbers(cell[1])[0] == pytest.approx(
        round(100 * ns["defaults"]["error"]["whole_run"], 2)
    )
    th = st["defaults"]["theta_second_half"]
    nums = _cell_numbers(table["learned T / F / γ / ρ (median over the 2nd half), stationary"][1])
    assert nums[0] == pytest.approx(round(th["T_s"], 1))
    assert nums[2] == pytest.approx(round(th["F_veh_per_h"], 0))
    opt = results["sweeps"]["stationary"]["optimum"]
    key = "simulated optimal headway (sweep, average delay), paper's demand"
    assert _cell_numbers(table[key][1])[0] == pytest.approx(opt["delta_s"])
    med = st["defaults"]["delta_star_second_half"]["median"]
    key = "model headway Δ* = (l/γ)/(F−b), 2nd half, paper's demand"
    assert _cell_numbers(table[key][1])[0] == pytest.approx(round(med, 2))
    fc = st["defaults"]["error"]["forecast_60s"]
    pers = st["defaults"]["error"]["persistence_60s"]
    cell = table["forecast error 60 s ahead, stationary"][1]
    if fc is None:  # a tiny report's runs end inside the warm-up: nothing scored, said so
        assert pers is None and _cell_numbers(cell) == [], cell
    else:
        nums = _cell_numbers(cell)
        assert nums[0] == pytest.approx(round(100 * fc, 2))
        assert nums[2] == pytest.approx(round(100 * pers, 2))
    assert re.search(r"^\| figure \| paper \|", md, re.M)
    # the forecast table: published forecast, persistence, recent mean, hindcast, coverage, width
    e = st["defaults"]["error"]
    row = re.search(r"^\| stationary \| [^|]+ \| 60 s \| (.+) \|$", md, re.M)
    assert row is not None
    cells = [c.strip() for c in row.group(1).split("|")]

    def shown(x: float | None, d: int) -> str:  # a mean ± sd cell starts with the mean
        return "—" if x is None else f"{100 * x:.{d}f} "

    for i, (k, d) in enumerate(
        (("forecast_60s", 2), ("persistence_60s", 2), (None, 0), ("recent_mean_60s", 2),
         ("hindcast_60s", 2), ("coverage_60s", 1))
    ):  # fmt: skip
        if k is not None:
            assert (cells[i] + " ").startswith(shown(e[k], d)), (k, cells[i])


def test_runs_csv_matches_results(tiny) -> None:
    out, res, _ = tiny
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * len(res["runs"])
    for row in rows:
        r = next(x for x in res["runs"] if x["scenario"] == row["scenario"])
        v = r[row["variant"]]
        assert float(row["whole_run"]) == pytest.approx(v["error"]["whole_run"])
        assert float(row["T_s"]) == pytest.approx(v["theta"]["T_s"])


def test_a_second_report_reuses_every_run(tiny) -> None:
    _, res, opts = tiny
    again = build_report(opts)
    assert again["compute"]["runs_reused"] == len(res["runs"])
    for sw in again["sweeps"].values():
        assert sw["runs_reused"] == sw["runs_total"] == len(DELTAS) * 2
    assert [r["defaults"]["error"] for r in again["runs"]] == [
        r["defaults"]["error"] for r in res["runs"]
    ]
    assert again["table"] == res["table"]


def test_hqm_sweep_cli(tmp_path: Path) -> None:
    from hqm_twin.cli import main

    args = ["--duration", "60", "--deltas", "0,3", "--replications", "1", "--jobs", "1"]
    args += ["--upstream", "1500"]
    rc = main(["sweep", "--scenario", "stationary", *args, "--quiet", "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert data["upstream_m"] == 1500.0  # the road is shown with the scenario
    assert [r["delta_s"] for r in data["runs"]] == [0.0, 3.0]
    assert data["stats"]["optimum"]["delta_s"] in (0.0, 3.0)
    assert main(["sweep", "--deltas", "x", "--out", str(tmp_path)]) == 2


# --------------------------------------------------------------------------- hqm report --platoons
def test_platoons_section_from_runs_already_made(tiny, tmp_path: Path) -> None:
    """``hqm report --platoons RUNS``: the section is built from the runs under RUNS (here the
    tiny report's sweeps and recordings, and a real 120-s free/closed-loop pair with SUMO's
    tripinfo), its numbers are those files' numbers, a part that is missing is said to be
    missing, and a second call replaces the section, leaving the rest of REPORT.md as it is."""
    rep, _, _ = tiny
    runs = tmp_path / "runs"
    for n in ("stationary", "low"):
        (runs / f"sweep-{n}").mkdir(parents=True)
        shutil.copy(rep / f"sweep-{n}" / "sweep.json", runs / f"sweep-{n}" / "sweep.json")
    (runs / "theta").mkdir()
    ns = rep / "runs" / "nonstationary-s1" / "run.mcap"
    shutil.copy(ns, runs / "theta" / "nonstationary_s1_band.mcap")
    for kind, loop in (("free", False), ("loop", True)):
        ep, d = f"tcp/127.0.0.1:{bus.free_port()}", runs / "cl" / f"{kind}-s1"
        hqm_run(
            RunOptions(scenario="stationary", upstream_m=1500, duration_s=120, seed=1, out=d,
                       progress=False, rrd=False, close_loop=loop, tripinfo=True,
                       bus=bus.BusOptions(listen=(ep,)))
        )  # fmt: skip
    out = tmp_path / "out"
    out.mkdir()
    (out / "REPORT.md").write_text("# the first build\n\nkept as it is\n")
    res = build(runs, out)
    md = (out / "REPORT.md").read_text()
    assert md.startswith("# the first build\n<!-- builds: begin -->\n> **Two builds in this")
    assert "<!-- builds: end -->\n\nkept as it is\n" in md
    assert md.count(BEGIN) == md.count(END) == 1
    sw = json.loads((runs / "sweep-stationary" / "sweep.json").read_text())
    opt = sw["stats"]["optimum"]
    assert res["sweeps_hard"]["stationary"]["optimum"] == opt
    near = ", ".join(f"{d:g}" for d in opt["indistinguishable_s"])
    assert f"the near-optimal set): {near} s." in md
    assert "soft platoons" in md and "no sweep in the runs directory" in md  # no soft/ given
    assert "(no `mech/*.json` in the runs directory: not shown)" in md
    cl = res["closed_loop"]
    assert cl["seeds"] == [1]
    free, _ = trip_delay(runs / "cl" / "free-s1")
    assert cl["rows"][0]["free_s"] == free and f"| 1 | {free:.2f} |" in md
    assert cl["rows"][0]["loop"]["decision"] == "model"  # the default
    assert cl["rows"][0]["loop"]["applied_share"] == 0.0  # 120 s: still warming up
    th = res["theta"]["nonstationary"]["band"][1]
    assert 0 <= th["error_whole_run"] < 1 and len(th["series"]["t"]) == 15  # every 10th of 150
    assert th["gamma_q"] is None and th["corr_T_Lv"] is None  # nothing after 400 s in 150 s
    assert "| nonstationary | band | 1 |" in md
    for name in res["figures"].values():
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    assert set(res["figures"]) == {"sweep", "theta"}
    assert json.loads((out / "platoons.json").read_text())["closed_loop"]["seeds"] == [1]
    build(runs, out)  # again: the section is replaced, not appended
    again = (out / "REPORT.md").read_text()
    assert again.count(BEGIN) == again.count("<!-- builds: begin -->") == 1
    # the share of a gain: only where the best fixed Δ > 0 is significantly better than 0
    s = {"best_positive": {"delta_s": 6.0, "diff_s": -2.0, "ci95_s": 1.0, "significant": True}}
    c = {"paired_diff_s": [-1.5, 0.5]}
    assert gain_capture(s, c) == {"gain_s": 2.0, "captured_s": 1.5, "share": 0.75,
                                  "ci95_share": 0.25}  # fmt: skip
    s["best_positive"]["significant"] = False
    assert gain_capture(s, c) is None
