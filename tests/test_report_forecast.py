"""``hqm report --forecast RUNS``: the forecast section from two short real runs (issue 12).

Two real ``hqm run``s (libsumo + zenoh + MCAP) of 480 s on the 1.5-km road: the 400-s warm-up
leaves 20 issue times for the 60-s forecast (none for the 300-s one, shown as —). The section's
numbers must be the runs' summary.json ``error`` fields, a second call must replace the section
(not add one), the rest of REPORT.md must stay as it was, and a RUNS without a finished free run
must be a clear UsageError.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hqm_twin.bus import session as bus
from hqm_twin.cli import main
from hqm_twin.report_forecast import BEGIN, END, PLATOONS_BEGIN, _is_closed_loop, build
from hqm_twin.run import RunOptions
from hqm_twin.run import run as hqm_run
from hqm_twin.twin.errors import UsageError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    for seed in (1, 2):
        ep = f"tcp/127.0.0.1:{bus.free_port()}"
        hqm_run(
            RunOptions(scenario="stationary", upstream_m=1500, duration_s=480, seed=seed,
                       out=d / f"stationary-s{seed}", progress=False, rrd=False,
                       bus=bus.BusOptions(listen=(ep,)))
        )  # fmt: skip
    (d / "stationary-s3").mkdir()  # a run still going: no summary.json yet
    (d / "notes").mkdir()  # not a <name>-s<N> folder: not looked at
    shutil.copytree(d / "stationary-s1", d / "copy-s9")  # the name is not what counts
    return d


def _row_cells(md: str, prefix: str) -> list[str]:
    line = next(x for x in md.splitlines() if x.startswith(prefix))
    return [c.strip() for c in line.strip("|").split("|")][3:]


def test_forecast_section_from_runs_already_made(runs: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    old = "# the first build\n\nkept as it is\n\n" + PLATOONS_BEGIN + "\nplatoons\n"
    (out / "REPORT.md").write_text(old)
    res = build(runs, out)
    md = (out / "REPORT.md").read_text()
    assert md.startswith("# the first build\n<!-- builds: begin -->\n> **Two builds in this")
    assert "<!-- note: forecast -->" in md and "--forecast" in md.split("<!-- builds: end -->")[0]
    assert "<!-- builds: end -->\n\nkept as it is\n\n" + BEGIN in md  # before the platoons
    assert md.endswith(END + "\n\n" + PLATOONS_BEGIN + "\nplatoons\n")
    assert [r["name"] for r in res["runs"]] == ["stationary-s1", "stationary-s2"]
    assert res["skipped"] == [
        {"dir": "copy-s9", "why": "the same scenario and seed as stationary-s1"},
        {"dir": "stationary-s3", "why": "no summary.json: not finished"},
    ]
    for r in res["runs"]:
        assert r["rescored_agrees"] and r["upstream_m"] == 1500.0
        e = json.loads((runs / r["name"] / "summary.json").read_text())["error"]
        assert e["forecast_60s"] is not None and e["forecast_300s"] is None  # 480 s
        p = e["persistence_60s"]
        cells = _row_cells(md, f"| stationary | {r['seed']} | 60 s |")
        assert cells == [
            f"{100 * e['forecast_60s']:.1f} % ({e['forecast_60s'] / p:.2f})",
            f"{100 * p:.1f} %",
            f"{100 * e['recent_mean_60s']:.1f} % ({e['recent_mean_60s'] / p:.2f})",
            f"{100 * e['hindcast_60s']:.1f} % ({e['hindcast_60s'] / p:.2f})",
            f"{100 * e['coverage_60s']:.1f} %",
            f"{e['width_60s']:.0f}",
        ]
        assert _row_cells(md, f"| stationary | {r['seed']} | 300 s |")[:2] == ["—", "—"]
        assert r["horizons"][60]["forecast"] == e["forecast_60s"]
    pooled = res["pooled"]["stationary"]
    assert pooled["seeds"] == [1, 2] and pooled["upstream_m"] == [1500.0]
    assert "- stationary (1,500 m; seeds 1, 2): 300-s forecast — of persistence" in md
    assert (out / "forecast.png").read_bytes()[:8] == PNG_MAGIC
    saved = json.loads((out / "forecast.json").read_text())
    assert [r["seed"] for r in saved["runs"]] == [1, 2] and "_series" not in saved["runs"][0]
    # again, through the command: the section and the note are replaced, not added
    assert main(["report", "--forecast", str(runs), "--out", str(out)]) == 0
    again = (out / "REPORT.md").read_text()
    assert again.count(BEGIN) == again.count(END) == again.count("<!-- builds: begin -->") == 1
    assert again.count("<!-- note: forecast -->") == 1 and again.count(PLATOONS_BEGIN) == 1
    assert again.endswith(PLATOONS_BEGIN + "\nplatoons\n")


def test_runs_dir_without_a_free_run_is_a_usage_error(runs: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UsageError, match="no finished free run"):
        build(empty, tmp_path / "out")
    (empty / "low-s1").mkdir()
    shutil.copy(runs / "stationary-s1" / "summary.json", empty / "low-s1" / "summary.json")
    with pytest.raises(UsageError, match=r"low-s1: no run\.mcap"):
        build(empty, tmp_path / "out")
    with pytest.raises(UsageError, match="no such directory"):
        build(tmp_path / "nowhere", tmp_path / "out")
    assert main(["report", "--forecast", str(empty), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "out" / "REPORT.md").exists()


def test_closed_loop_runs_are_recognised_from_the_recording() -> None:
    assert _is_closed_loop({"hqm.run": {"close_loop": "True"}})
    assert not _is_closed_loop({"hqm.run": {"close_loop": "False"}})
    assert _is_closed_loop({"hqm.twin": {"config": json.dumps({"close_loop": True})}})
    assert not _is_closed_loop({})
