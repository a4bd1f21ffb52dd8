"""The batched, compiled step is the per-sample step, bit for bit.

* ``_kernel.search`` (the whole search in one compiled call) against the search written the
  way it was before, one Python iteration per draw over ``run_one`` per candidate: the same
  θ path, costs, moves and evaluations, and the generator left in the same state, over a run
  long enough for the history ring to wrap.
* ``TwinCore.handle_batch`` against ``handle`` per sample on a stream of several sections
  with junk, duplicates and gaps in it: the same output bytes and the same counters.
"""

from __future__ import annotations

import numpy as np
from core_data import hqm_series
from hqm_twin.twin import _kernel
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import Obs, key_of
from hqm_twin.twin.trainer import Trainer, TrainerConfig


def reference_update(tr: Trainer, a: float, b: int, m: float, n: float) -> tuple:
    """Trainer.update's search as a Python loop of draws over run_one (the pre-batch code)."""
    cfg = tr.cfg
    tr.t += 1
    t = tr.t
    c = tr.ring.cols
    i, ip = tr._i(t), tr._i(t - 1)
    c["a"][i] = a
    c["B"][i] = b // tr.l
    c["A"][i] = (c["A"][ip] if t > 0 else 0.0) + a
    c["BP"][i] = (c["BP"][ip] if t > 0 else 0.0) + b // tr.l
    c["TOT"][i] = m + n
    s0 = max(0, t - tr.W + 1)
    state = tr._state_before(s0)
    none = np.empty(0)

    def cost(T: int, rho: float, F: float, g: float) -> tuple:
        th = (int(T), rho, F * (tr.dt_s / 3600.0), tr.l / g)
        return _kernel.run_one(th, tr._model, tr._hist(), s0, t, state, none, none)

    best = cost(tr.T, tr.rho, tr.F, tr.gamma)
    evals, moves = 1, 0
    for _ in range(cfg.max_iter):
        if best[0] <= 0.0:
            break
        Ts, rhos, Fs, gs = tr._perturb(cfg.candidates)
        outs = [cost(Ts[j], rhos[j], Fs[j], gs[j]) for j in range(len(Ts))]
        evals += len(Ts)
        j = int(np.argmin([o[0] for o in outs]))
        if outs[j][0] <= best[0] * (1.0 - cfg.eps_rel) and outs[j][0] < best[0]:
            tr.T, tr.rho, tr.F, tr.gamma = int(Ts[j]), float(rhos[j]), float(Fs[j]), float(gs[j])
            best = outs[j]
            moves += 1
        else:
            break
    _, D, DP, cc, _, _ = best
    c["D"][i], c["DP"][i], c["C"][i] = D, DP, cc
    c["T"][i], c["RHO"][i], c["F"][i], c["P"][i] = tr.T, tr.rho, tr.F, tr.gamma
    return (tr.T, tr.rho, tr.F, tr.gamma, *best, moves, evals)


def test_compiled_search_is_the_python_search_bit_for_bit() -> None:
    steps = 2600  # past the ring's 2048 slots: the masked index wraps
    series = hqm_series(steps, seed=5)
    for objective in ("J2", "J1"):
        cfg = TrainerConfig(objective=objective)
        a_tr = Trainer(cfg, np.random.Generator(np.random.PCG64(7)), l=10)
        b_tr = Trainer(cfg, np.random.Generator(np.random.PCG64(7)), l=10)
        assert a_tr.ring.size < steps
        moved = 0
        for k in range(steps):
            a, b, m, n = (float(x[k]) for x in series)
            r = a_tr.update(a, int(b), m, n)
            want = reference_update(b_tr, a, int(b), m, n)
            got = (r.T_steps, r.theta.rho, r.theta.F_veh_per_h, r.theta.gamma, r.cost)
            assert got[:4] == want[:4] and r.cost == want[4], (objective, k)
            assert (r.m_hat, r.n_hat) == want[8:10]
            assert (r.iterations, r.evaluations) == want[10:12]
            moved += r.iterations
        assert moved > 50  # the search did move θ (not a run of immediate stops)
        assert a_tr.rng.bit_generator.state == b_tr.rng.bit_generator.state


def stream() -> list[tuple[str, bytes]]:
    base = {"v_free_kmh": 100.0, "L_m": 860.0, "l": 10, "dt_s": 1.0}
    series = hqm_series(300, seed=3)
    out: list[tuple[str, bytes]] = []
    for t in range(300):
        for s in ("s1", "s2", "s3"):
            a, b, m, n = (int(x[t]) for x in series)
            if s == "s3" and 100 <= t < 110:
                continue  # a gap
            o = Obs(run_id="r", section=s, seq=t, t=t, a=a, b=b, m=m, n=n, **base)
            out.append((key_of(s, "obs"), o.encode()))
            if t % 97 == 5:
                out.append((key_of(s, "obs"), o.encode()))  # a duplicate
        if t % 50 == 7:
            out.append((key_of("s1", "obs"), b'{"v":3,"type":"obs"'))  # junk
            out.append(("hqm/s2/nope", b"{}"))  # bad key
    return out


def test_handle_batch_is_handle_per_sample() -> None:
    samples = stream()
    cfg = TwinConfig(snapshot_s=60.0)
    one, many = TwinCore(cfg), TwinCore(cfg)
    want = [kp for key, p in samples for kp in one.handle(key, p)]
    got: list[tuple[str, bytes]] = []
    for i in range(0, len(samples), 37):  # batches cutting across steps and sections
        got += many.handle_batch(samples[i : i + 37])
    assert got == want
    assert any(k.endswith("/state") for k, _ in got)
    for attr in ("received", "accepted", "rejected", "events", "clock", "last_t"):
        assert getattr(many, attr) == getattr(one, attr), attr
    assert one.rejected["duplicate"] > 0 and one.rejected["bad_key"] > 0
