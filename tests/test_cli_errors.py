"""Every user mistake ends in one line on stderr and exit status 2 (usage) or 1 (failure):
no traceback, from any verb. The CLI (``hqm_twin.cli.main``) is the one place that prints."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from hqm_twin import cli
from hqm_twin.twin.errors import HqmError, UsageError
from synth_mcap import write_synthetic

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"

USAGE = [
    (["twin", "--key", "hqm//obs", "--duration", "1"], "--key 'hqm//obs'"),
    (["record", "--out", "{tmp}/x.mcap", "--key", "hqm//x", "--duration", "1"], "--key"),
    (["replay", str(GOLDEN), "--publish", "--rate", "fast"], "--rate"),
    (["replay", str(GOLDEN), "--publish", "--rate", "-1"], "--rate"),
    (["replay", str(GOLDEN), "--publish", "--key", "hqm//x"], "--key 'hqm//x'"),
    # the old spelling still works (a hidden alias)
    (["replay", str(GOLDEN), "--publish", "--topics", "hqm//x"], "--key 'hqm//x'"),
    (["replay", "{tmp}/missing.mcap", "--verify"], "no such file"),
    (["view", "{tmp}/missing.mcap", "--save", "{tmp}/x.rrd"], "no such file"),
    (["view"], "FILE.mcap, or --live"),
    (["publish", "--scenario", "no-such-scenario"], "no-such-scenario"),
    (["run", "--scenario", "no-such-scenario", "--out", "{tmp}/r"], "no-such-scenario"),
    (["sweep", "--scenario", "stationary", "--deltas", "a:b"], "--deltas"),
    (["report", "--out", "{tmp}/rep", "--seeds", "x"], "--seeds"),
    (["twin", "--config", "{tmp}/missing.toml", "--duration", "1"], "missing.toml"),
    (["twin", "--set", "no_such_knob=1", "--duration", "1"], "no_such_knob"),
    (["router", "--mode", "peer"], "router mode"),
    (["publish", "--synthetic", "0"], "--synthetic"),
    # issue 16: trainer knobs checked once, naming the field; flags share the file's limits
    (["twin", "--set", "window_s=nan", "--duration", "1"], "window_s"),
    (["twin", "--set", "T_max_s=1e9", "--duration", "1"], "T_max_s"),
    (["twin", "--set", "horizons_s=1000000000", "--duration", "1"], "horizons_s"),
    (["twin", "--set", "b_window_s=1e9", "--duration", "1"], "b_window_s"),
    (["twin", "--set", "alpha=0.99999999", "--duration", "1"], "history at dt_s"),
    (["twin", "--config", "{tmp}/bad.toml", "--duration", "1"], "candidates"),
    (["twin", "--seed", "-1", "--duration", "1"], "--seed"),
    (["replay", str(GOLDEN), "--verify", "--seed", "99999999999999999999"], "--seed"),
    (["publish", "--seed", "99999999999"], "seed"),
    (["publish", "--headway", "1e9"], "headway_s"),
    (["publish", "--duration", "0.4"], "duration_s"),
    (["publish", "--duration", "nan"], "duration_s"),
    (["publish", "--realtime", "-1"], "--realtime"),
    (["publish", "--synthetic", "3", "--realtime", "-1"], "--realtime"),
    (["publish", "--synthetic", "3", "--duration", "0.4"], "duration_s"),
    (["publish", "--synthetic", "3", "--seed", "99999999999"], "seed"),
    (["run", "--duration", "0.4", "--out", "{tmp}/r"], "duration_s"),
]


@pytest.mark.parametrize(("argv", "needle"), USAGE, ids=[" ".join(a[:3]) for a, _ in USAGE])
def test_usage_mistake_is_one_line_and_status_2(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    (tmp_path / "bad.toml").write_text('[trainer]\ncandidates = "8"\n')
    try:
        status = cli.main(argv)
    except SystemExit as e:  # argparse's own usage errors
        status = e.code
    err = capsys.readouterr().err
    assert status == 2, err
    assert needle in err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"hqm {argv[0]}"), last


def test_foreign_file_is_usage_damaged_file_is_failure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "picture.mcap"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    assert cli.main(["replay", str(png), "--verify"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"hqm replay: {png}: not an MCAP file (it looks like a PNG image)"
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(GOLDEN.read_bytes()[:8] + bytes(range(256)) * 4)
    assert cli.main(["replay", str(damaged), "--verify"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"hqm replay: {damaged}: corrupt MCAP file") and err.count("\n") == 1


def test_every_error_class_derives_from_the_base() -> None:
    from hqm_twin.bus.session import BusError
    from hqm_twin.publishers.scenario import ScenarioError
    from hqm_twin.recorder.mcap_format import FormatError
    from hqm_twin.recorder.writer import RecorderError
    from hqm_twin.replay.reader import RecordingError
    from hqm_twin.replay.verb import ReplayError
    from hqm_twin.twin.config_file import ConfigError
    from hqm_twin.twin.messages import MessageError
    from hqm_twin.viewer.view import ViewerError

    for cls in (
        BusError,
        ScenarioError,
        FormatError,
        RecorderError,
        RecordingError,
        ReplayError,
        ConfigError,
        MessageError,
        ViewerError,
    ):
        assert issubclass(cls, HqmError), cls
    assert UsageError.exit_status == 2 and HqmError.exit_status == 1
    assert issubclass(ScenarioError, UsageError) and issubclass(ConfigError, UsageError)


def test_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    """`hqm replay FILE --info | head -1` on a file whose listing outgrows the pipe's
    buffer: no traceback, no 'Exception ignored', the status a shell expects."""
    big = tmp_path / "many.mcap"
    sections = tuple(f"section-{i:05d}" for i in range(2500))
    write_synthetic(big, steps=1, sections=sections, malformed=False, keep=False)
    code = (
        "import sys; from hqm_twin import cli; "
        f"sys.exit(cli.main(['replay', {str(big)!r}, '--info']))"
    )
    with subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    ) as p:
        assert p.stdout is not None and p.stderr is not None
        first = p.stdout.readline()
        p.stdout.close()  # the reader goes away after one line
        err = p.stderr.read().decode()
        status = p.wait(timeout=60)
    assert str(big).encode() in first  # "path:  <file>"
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert status == 141, (status, err)


def test_version() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hqm_twin.cli", "--version"], capture_output=True, text=True
    )
    assert r.returncode == 0 and r.stdout.startswith("hqm 0.")
