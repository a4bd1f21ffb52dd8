"""Many sections on one bus: the synthetic corridor, one twin for all, or two splitting them."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter

import pytest
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor, publish_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import decode, key_of
from zenoh_util import Collector, loopback_pair, wait_matching

N, STEPS = 12, 60


def _serve(keys: list[str]) -> tuple[Counter, list[int]]:
    listen, connect = loopback_pair()
    corridor = make_corridor(N, STEPS, seed=5)
    with (
        zenoh.open(bus.make_config(listen)) as s_pub,
        zenoh.open(bus.make_config(connect)) as s_twin,
    ):
        col = Collector(s_pub, "hqm/**")
        wait_matching(s_twin.declare_publisher("hqm/x/status"))
        svcs = []
        for i, k in enumerate(keys):
            svcs.append(TwinService(s_twin, TwinConfig(), key_expr=k, name=f"_twin{i}").start())
        assert col.wait(lambda s: sum(k.endswith("/status") for k, _ in s) >= len(keys))
        summary = publish_corridor(s_pub, corridor, run_id="corr")
        assert summary["messages"] == N * STEPS
        assert col.wait(lambda s: sum(k.endswith("/pred") for k, _ in s) >= N * STEPS)
        served = [len(svc.core.sections) for svc in svcs]
        for svc in svcs:
            svc.stop()
        preds = Counter()
        for k, p in col.samples:
            if k.endswith("/pred"):
                m = decode(p, expected="pred")
                preds[(m.section, m.t)] += 1
        col.close()
    return preds, served


def test_one_twin_serves_every_section() -> None:
    preds, served = _serve(["hqm/*/obs"])
    assert served == [N]
    assert len(preds) == N * STEPS and set(preds.values()) == {1}


def test_two_twins_split_the_sections_by_key_expression() -> None:
    preds, served = _serve(["hqm/syn-000$*/obs", "hqm/syn-001$*/obs"])
    assert served == [10, 2]
    assert len(preds) == N * STEPS and set(preds.values()) == {1}


@pytest.mark.parametrize("l", [1, 4, 10, 16])
def test_corridor_honours_the_platoon_size(l: int) -> None:
    corridor = make_corridor(2, 300, seed=3, l=l)
    core = TwinCore(TwinConfig())
    for s in corridor:
        assert any(s.b) and not any(s.b % l)
        for t in range(len(s.a)):
            obs = s.obs(t, "corr")
            assert obs.l == l
            assert core.handle(key_of(s.name, "obs"), obs.encode())
    assert not core.rejected and core.accepted == 2 * 300


def test_publish_synthetic_cli() -> None:
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "hqm_twin.cli",
            "publish",
            "--synthetic",
            "3",
            "--duration",
            "20",
            "--listen",
            f"tcp/127.0.0.1:{bus.free_port()}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "60 obs for 3 sections over 20 steps" in p.stdout
