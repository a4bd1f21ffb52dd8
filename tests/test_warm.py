"""The live twin loads its kernels before it subscribes (twin/core.warm_kernels): a throwaway
core, so nothing of it may reach a real core's outputs."""

from __future__ import annotations

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin import _kernel
from hqm_twin.twin.core import TwinConfig, TwinCore, warm_kernels
from hqm_twin.twin.messages import key_of


def _outputs(cfg: TwinConfig) -> list[tuple[str, bytes]]:
    core = TwinCore(cfg)
    out: list[tuple[str, bytes]] = []
    corridor = make_corridor(3, 240, seed=7)
    for t in range(240):
        for s in corridor:
            out += core.handle(key_of(s.name, "obs"), s.obs(t, "r1").encode(), (t // 40) % 5)
    return out


def test_warm_up_leaves_no_trace_in_later_outputs() -> None:
    cfg = TwinConfig(snapshot_s=30.0)
    before = _outputs(cfg)
    warm_kernels(cfg)
    warm_kernels(TwinConfig(decision="guarded", close_loop=True))
    after = _outputs(cfg)
    assert len(before) > 3 * 240 and before == after
    assert _kernel._REAL  # the kernels are the compiled (or plain) ones now
