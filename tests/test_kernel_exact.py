"""The compiled forms of the trainer's per-step work are the numpy / Python forms, bit for bit
(issue 14: recordings made before them must still replay identical).

* ``_kernel.pairwise_sum`` / n against ``ndarray.mean`` (numpy's pairwise order);
* ``_kernel.powers`` (the J₂ weights as a table) in ``batch_cost_w`` against ``batch_cost``;
* ``forecast.known_arrivals`` (compiled) against ``known_arrivals_np`` (cumsum and interp);
* the trainer's fused run-forward + path means, all-horizon forecast step and verified
  forecasts (computed in the search's call, with θ*(t−1)'s cost) against the per-horizon
  Python forms they replaced, over a run with a roadside unit on two steps of three, long
  enough for the history ring to wrap;
* ``_kernel.headway_delays`` (the ring read once, unwrapped) against its former loop.
"""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
from core_data import hqm_series
from hqm_twin.twin import _kernel
from hqm_twin.twin import forecast as fc
from hqm_twin.twin.policy import MODEL_GRID_S
from hqm_twin.twin.trainer import _NO_TRAJ, Trainer, TrainerConfig


def bits(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x, dtype=np.float64).tobytes()


def test_pairwise_sum_is_numpy_mean() -> None:
    rng = np.random.default_rng(1)
    for trial in range(3000):
        n = int(rng.integers(1, 700)) if trial % 2 else int(rng.integers(1, 140))
        a = rng.random(n + 9) * 10 ** rng.uniform(-3, 3, n + 9)
        if trial % 3 == 0:
            a = np.round(a * 7) / 7 - 3.0
        i0 = int(rng.integers(0, 9))
        got = (0.0 + _kernel.pairwise_sum(a, i0, n)) / n
        assert bits(np.array([got])) == bits(np.array([a[i0 : i0 + n].mean()])), (n, i0)


def test_j2_weight_table_gives_batch_cost_bits() -> None:
    rng = np.random.default_rng(2)
    R = 1024
    for alpha in (0.99, 0.95, 0.999, float(rng.random())):
        A = np.cumsum(rng.integers(0, 3, R).astype(float))
        BP = np.cumsum((rng.random(R) < 0.05).astype(float))
        TOT = rng.random(R) * 30
        ths = (
            rng.integers(2, 40, 8).astype(np.int64),
            rng.uniform(0.05, 1, 8),
            rng.uniform(0.2, 5, 8),
            rng.uniform(1, 10, 8),
        )
        model = (10.0, 1, _kernel.OBJ_J2, alpha)
        for s0, t in ((0, 300), (700, 1158), (1500, 1958)):
            state = (
                (float(A[(s0 - 1) % R]) - 3, float(BP[(s0 - 1) % R]) - 1, 0.5) if s0 else (0.0,) * 3
            )
            ref, got = np.empty((8, 6)), np.empty((8, 6))
            _kernel.batch_cost(ths, model, (A, BP, TOT), s0, t, state, ref)
            _kernel.batch_cost_w(
                ths, model, (A, BP, TOT), s0, t, state, got, _kernel.powers(alpha, 459)
            )
            assert bits(got) == bits(ref)


def test_known_arrivals_compiled_is_numpy() -> None:
    rng = np.random.default_rng(3)
    for _ in range(3000):
        k = int(rng.integers(0, 20))
        bin_s = float(rng.choice([5.0, 1.0, 2.5, 0.7, 3.3, rng.uniform(0.1, 20)]))
        dt_s = float(rng.choice([1.0, 0.5, 0.25, 0.1, 2.0, rng.uniform(0.05, 5)]))
        l = int(rng.integers(1, 12))
        a = tuple(int(x) for x in rng.integers(0, 40, k) * (rng.random(k) < 0.7))
        b = tuple(int(x) for x in rng.integers(0, 5, k) * l * (rng.random(k) < 0.4))
        up, n_max = fc.Upstream(bin_s, a, b), int(rng.integers(1, 400))
        A, P = fc.known_arrivals(up, l, dt_s, n_max)
        A0, P0 = fc.known_arrivals_np(up, l, dt_s, n_max)
        assert A.shape == A0.shape and bits(A) == bits(A0) and bits(P) == bits(P0)


def old_forecast_step(st: fc.ForecastState, cfg: fc.ForecastConfig, y: float, hqm: tuple) -> tuple:
    """forecast.step as it was: one ``_horizon_step`` call per horizon."""
    st.t += 1
    t = st.t
    g_l = math.exp(-cfg.dt_s / cfg.tau_level_s)
    st.lev = g_l * st.lev + (1 - g_l) * y
    st.lev_w = g_l * st.lev_w + (1 - g_l)
    level = st.lev / st.lev_w
    out: tuple[list, list, list] = ([], [], [])
    sc = np.empty(4)
    for hs, M in zip(st.hs, hqm, strict=True):
        sc[0], sc[1], sc[2], sc[3] = hs.wsum, hs.a_lo, hs.a_hi, hs.nz
        pred, lo, hi, nz = fc._horizon_step(
            t, float(y), float(M), level, fc.grid(cfg.grid_step), fc._params(cfg, hs.H), hs.L,
            hs.EX, hs.PRED, hs.LO, hs.HI, hs.VALID, hs.Z, hs.ZS, sc,
        )  # fmt: skip
        hs.wsum, hs.a_lo, hs.a_hi, hs.nz = float(sc[0]), float(sc[1]), float(sc[2]), int(nz)
        for o, v in zip(out, (pred, lo, hi), strict=True):
            o.append(float(v))
    return tuple(out[0]), tuple(out[1]), tuple(out[2])


def old_verified(tr: Trainer) -> tuple:
    c, t = tr.ring.cols, tr.t
    res = []
    for H in tr.H:
        if t - H < 0:
            res.append(None)
            continue
        j = tr._i(t - H)
        th = (
            int(c["T"][j]),
            float(c["RHO"][j]),
            float(c["F"][j]) * tr.dt_s / 3600.0,
            tr.l / float(c["P"][j]),
        )
        state = (float(c["D"][j]), float(c["DP"][j]), float(c["C"][j]))
        r = _kernel.run_one(th, tr._model_traj, tr._hist(), t - H + 1, t, state, _NO_TRAJ, _NO_TRAJ)
        res.append(float(r[4] + r[5]))
    return tuple(res)


def old_headway_delays(th, model, hist, s0, t, state, deltas, drain, out) -> None:
    """_kernel.headway_delays as it was (each read through _cum), in Python."""
    A, BP, _ = hist
    cum, step = _kernel._cum, _kernel.step
    T, l = th[0], model[0]
    n = t - s0 + 1 + drain
    cs = np.empty(n)
    base, A_end, BP_end = cum(BP, s0 - 1), cum(A, t), cum(BP, t)
    for j in range(deltas.shape[0]):
        d = deltas[j]
        cs[:] = 0.0
        last, last_in, moved = -1e18, s0 - 1, False
        for tau in range(s0, t + 1):
            for _ in range(int(cum(BP, tau) - cum(BP, tau - 1) + 0.5)):
                tpi = math.ceil(max(float(tau), last + d) - 1e-9)
                last = float(tpi)
                if tpi - s0 >= n:
                    tpi = s0 + n - 1
                moved = moved or tpi != tau
                cs[tpi - s0] += 1.0
                last_in = max(last_in, tpi)
        if j > 0 and deltas[0] == 0.0 and not moved:
            out[j, 0], out[j, 1] = out[0, 0], out[0, 1]
            continue
        acc = base
        for u in range(n):
            acc += cs[u]
            cs[u] = acc
        D, DP, c = state
        total, emptied = 0.0, 0.0
        for tau in range(s0, s0 + n):
            i = tau - T
            bp_arr = cum(BP, i) if i < s0 else cs[i - s0]
            a_ent = cum(A, min(tau, t))
            (D, DP, c), _m, _nn = step(
                (D, DP, c), (cum(A, min(i, t)), bp_arr), (a_ent, cs[tau - s0]), th, model
            )
            total += (a_ent - D) + l * (cum(BP, min(tau, t)) - DP)
            if tau >= t and i >= last_in and D >= A_end - 1e-9 and DP >= BP_end - 1e-9:
                emptied = 1.0
                break
        out[j, 0], out[j, 1] = total, emptied


def test_trainer_fused_forecast_verified_and_headways_are_the_old_forms() -> None:
    n = 2100
    a, b, m, nn = hqm_series(n, seed=4)
    cfg = TrainerConfig(horizons_s=(60, 300, 120))
    tr = Trainer(cfg, np.random.default_rng(5), l=10)
    ref = fc.new_state(tr.fc_cfg)
    ref_cfg = fc.ForecastConfig(horizons_s=(60, 300, 120))  # equal, another object
    assert tr.ring.size < n  # the history ring wraps
    seen = []
    orig_step = fc.step

    def capture(st, fcfg, y, hqm):
        r = orig_step(st, fcfg, y, hqm)
        seen.append((y, hqm, r))
        return r

    fc.step = capture
    try:
        for t in range(n):
            ua = tuple(int(x) for x in a[t + 1 : t + 10])
            up = fc.Upstream(5.0, ua, (0,) * len(ua)) if t % 3 else None
            res = tr.update(float(a[t]), int(b[t]), float(m[t]), float(nn[t]), None, up)
            y, hqm, r = seen[-1]
            # the path means: the trainer's run-forward through path_means
            known = fc.known_arrivals_np(up, tr.l, tr.dt_s, len(tr._fc_out)) if up else None
            path = tr._run_forward(*fc.inflow_rates(tr.fc_state), known=known)
            assert hqm == fc.path_means(tr.fc_cfg, path)
            assert old_forecast_step(ref, ref_cfg, y, hqm) == r
            assert res.verified_total == tr._verified() == old_verified(tr)
            if t % 300 == 150:
                s0 = max(0, tr.t - tr.W + 1)
                th = (tr.T, tr.rho, tr.F * tr.dt_s / 3600.0, tr.l / tr.gamma)
                got, want = np.empty((13, 2)), np.empty((13, 2))
                deltas = np.asarray(MODEL_GRID_S)
                args = (th, tr._model_traj, tr._hist(), s0, tr.t, tr._state_before(s0), deltas, 600)
                _kernel.headway_delays(*args, got)
                old_headway_delays(*args, want)
                assert bits(got) == bits(want)
    finally:
        fc.step = orig_step
    got, want = tr.fc_state.to_dict(), ref.to_dict()  # (the inflow EWMAs: the trainer's)
    assert [got[k] for k in ("t", "lev", "lev_w", "hs")] == [
        want[k] for k in ("t", "lev", "lev_w", "hs")
    ]
    assert all(h.nz > 0 for h in ref.hs)


def test_packed_forecast_state_copies_and_restores_step_alike() -> None:
    """forecast.step packs a state's arrays once (views rebound): a deep copy, a pickle and a
    snapshot dict of a packed state each step on exactly as the state itself."""
    cfg = fc.ForecastConfig()
    st = fc.new_state(cfg)
    rng = np.random.default_rng(7)
    ys = rng.integers(0, 40, 900).astype(float)
    for y in ys[:600]:
        fc.step(st, cfg, y, (y + 1.0, y - 2.0))
    others = [copy.deepcopy(st), pickle.loads(pickle.dumps(st))]
    others.append(fc.ForecastState.from_dict(st.to_dict(compact=True)))
    for y in ys[600:]:
        r = fc.step(st, cfg, y, (y + 0.5, y * 0.9))
        for o in others:
            assert fc.step(o, cfg, y, (y + 0.5, y * 0.9)) == r
    assert all(o.to_dict() == st.to_dict() for o in others)
