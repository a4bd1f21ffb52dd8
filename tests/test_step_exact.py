"""The step's compiled shortcuts (issue 14's cost per obs) against the Python they replace, bit
for bit, on synthetic and SUMO-derived streams:

* shed level 4's persistence in one call over the packed rings (forecast._persist_all) against
  persist's own per-horizon loop (the state not packed): the same forecasts and intervals,
  and the same state after (its rings, VALID marks, fallback bands with HI = inf), through
  full steps and persistence steps interleaved;
* the step's platoon rate (computed in _kernel.step_search) against Trainer._b_rate, and the
  ring the step writes in its one call against the columns written one by one;
* a core's outputs at every shed level (changing per obs) equal those of a core whose sections'
  generators are handed to the search afresh at every step (the draws come from the generator
  itself, not from a stale handle), for a copy of a trainer too (its own generator).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
from core_data import hqm_series
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin import forecast as fc
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from hqm_twin.twin.trainer import Trainer, TrainerConfig

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"


def _unpacked_persist(st: fc.ForecastState, cfg: fc.ForecastConfig, y: float):
    """persist's per-horizon loop: the state's packing marked unfit for the one call."""
    pk = fc._packed(st, cfg)
    pk.persist_ok = False
    try:
        return fc.persist(st, cfg, y)
    finally:
        pk.persist_ok = True


def test_persist_in_one_call_is_the_loop() -> None:
    cfg = fc.ForecastConfig()
    st = fc.new_state(cfg)
    rng = np.random.default_rng(11)
    ys = rng.integers(0, 40, 1500).astype(float)
    ys[::97] = 0.0  # zero counts: lo clipped at 0
    ref = None
    for k, y in enumerate(ys):
        if k == 40:  # a few persistence steps before any full one issued a band (HI inf)
            ref = copy.deepcopy(st)
        if ref is None:
            if k % 2:
                fc.step(st, cfg, y, (y + 1.0, y - 2.0))
            else:
                fc.persist(st, cfg, y)
            continue
        if (k // 50) % 2 or k % 7 == 0:
            a = fc.persist(st, cfg, y)
            b = _unpacked_persist(ref, cfg, y)
            assert a == b, k
        else:
            a = fc.step(st, cfg, y, (y + 0.5, y * 0.9))
            assert fc.step(ref, cfg, y, (y + 0.5, y * 0.9)) == a, k
    assert st.to_dict() == ref.to_dict()
    assert any(not math.isfinite(x) for h in st.hs for x in h.HI)  # fallback bands were met


def test_step_writes_the_ring_and_the_platoon_rate_as_before() -> None:
    a, b, m, n = hqm_series(2600, seed=4)  # past the ring's wrap (2048 steps)
    tr = Trainer(TrainerConfig(), np.random.default_rng(5), l=10)
    for k in range(len(a)):
        prev = {c: tr.ring.cols[c].copy() for c in ("A", "BP")}
        r = tr.update(float(a[k]), int(b[k]), float(m[k]), float(n[k]), shed=k // 300 % 5)
        assert r.b_veh_per_h == tr._b_rate()
        c, t = tr.ring.cols, tr.t
        i, ip = t % tr.ring.size, (t - 1) % tr.ring.size
        before = (prev["A"][ip], prev["BP"][ip]) if t > 0 else (0.0, 0.0)
        assert c["A"][i] == before[0] + float(a[k]) and c["a"][i] == float(a[k])
        assert c["BP"][i] == before[1] + int(b[k]) // 10 and c["B"][i] == int(b[k]) // 10
        assert c["TOT"][i] == float(m[k]) + float(n[k])
        th = r.theta
        assert (c["T"][i], c["RHO"][i], c["F"][i], c["P"][i]) == (
            r.T_steps,
            th.rho,
            th.F_veh_per_h,
            th.gamma,
        )
        assert (c["D"][i], c["DP"][i], c["C"][i]) == tuple(tr._best[1:4])
        assert tr.ring.rows[0, i] == c["A"][i]  # the rows and the columns are one array


def _streams() -> dict[str, list[tuple[str, bytes]]]:
    cor = make_corridor(2, 520, seed=5)
    syn = [(key_of(s.name, "obs"), s.obs(t, "r1").encode()) for t in range(520) for s in cor]
    sumo = [(m.topic, bytes(m.data)) for m in open_recording(GOLDEN).messages() if m.kind == "obs"]
    return {"synthetic": syn, "sumo": sumo}


def test_outputs_do_not_depend_on_a_stale_generator_handle() -> None:
    for name, msgs in _streams().items():
        live, fresh = TwinCore(TwinConfig(snapshot_s=60.0)), TwinCore(TwinConfig(snapshot_s=60.0))
        for i, (k, p) in enumerate(msgs):
            t = json.loads(p)["t"]
            shed = 0 if t < 100 else (i * 2654435761 >> 7) % 5  # a level per obs, all five
            for st in fresh.sections.values():
                st.trainer._rng_of = None  # a handle made again before each step
            assert live.handle(k, p, shed) == fresh.handle(k, p, shed), (name, i)
        assert live.shed_counts == fresh.shed_counts and len(live.shed_counts) == 5, name
        # a copy of a trainer draws from its own generator, leaving the original's alone
        tr = next(iter(live.sections.values())).trainer
        twin = copy.deepcopy(tr)
        state = tr.rng.bit_generator.state
        r1 = twin.update(3.0, 0, 20.0, 0.0)
        assert tr.rng.bit_generator.state == state
        assert tr.update(3.0, 0, 20.0, 0.0) == r1


def test_a_copied_ring_keeps_its_columns_views_of_its_rows() -> None:
    import pickle

    tr = Trainer(TrainerConfig(), np.random.default_rng(5), l=10)
    for k in range(50):
        tr.update(2.0, 10 * (k % 9 == 0), 5.0, 0.0)
    others = (copy.deepcopy(tr), pickle.loads(pickle.dumps(tr)))
    r = tr.update(3.0, 0, 20.0, 0.0)
    for other in others:
        ring = other.ring
        assert all(np.shares_memory(ring.cols[c], ring.rows) for c in ring.cols)
        assert not np.shares_memory(ring.rows, tr.ring.rows)
        assert other.update(3.0, 0, 20.0, 0.0) == r
