"""Online trainer: identification, determinism, fast vs exact cost, forecasts, config."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from core_data import START, TRUE, hqm_series
from hqm_twin.twin.hqm import Theta, simulate
from hqm_twin.twin.trainer import Trainer, TrainerConfig, with_theta0

L = 10


def run(cfg: TrainerConfig, series, seed: int = 0):
    """Feed a series through a Trainer; return the StepResults and the trainer."""
    a, b, m, n = series
    tr = Trainer(cfg, np.random.default_rng(seed), l=L)
    out = [tr.update(float(a[i]), int(b[i]), float(m[i]), float(n[i])) for i in range(len(a))]
    return out, tr


def theta_path(res) -> np.ndarray:
    return np.array([r.theta.as_tuple() for r in res])


def nowcast(res) -> np.ndarray:
    return np.array([r.m_hat + r.n_hat for r in res])


def mean_error(res, series) -> float:
    tot = series[2] + series[3]
    ok = tot > 0
    return float(np.mean(np.abs(nowcast(res) - tot)[ok] / tot[ok]))


# ----------------------------------------------------------------------------- identification
# Data: the HQM itself with theta = (31 s, 0.9, 4000 veh/h, 3), 1 h at 1-s steps, non-CAV
# Poisson 3000 veh/h + platoons of 10 CAVs at 1270 veh/h (utilisation 0.86 of F in equivalents:
# queues of up to 45-76 veh build and clear; the bottleneck queue is above 5 veh about half the
# time), plus N(0, 1) noise on m. The trainer starts at the paper's nominal (37, 0.5, 3600, 2).
# Measured (seeds 0-3, both rules, J1 and J2, fast mode): final T = 31 s exactly, rho within
# 0.004, F within 0.4 %, gamma within 0.13 in all 16 runs.


@pytest.mark.parametrize("objective", ["J1", "J2"])
@pytest.mark.parametrize("rule", ["work_conserving", "paper"])
def test_identification(rule: str, objective: str) -> None:
    series = hqm_series(3600, seed=0, rule=rule)
    a, b, m, n = series
    free_m, free_n = simulate(replace(TRUE, F_veh_per_h=1e6), a, b, l=L, rule=rule)
    queue = (m + n) - (free_m + free_n)
    assert np.mean(queue > 5) > 0.3 and queue.max() > 40  # the demand really queues

    cfg = TrainerConfig(objective=objective, rule=rule, theta0=START)
    res, _ = run(cfg, series, seed=100)
    T, rho, F, gamma = res[-1].theta.as_tuple()
    assert abs(T - TRUE.T_s) <= 2.0
    assert abs(F / TRUE.F_veh_per_h - 1) <= 0.05
    assert abs(rho - TRUE.rho) <= 0.1
    assert abs(gamma - TRUE.gamma) <= 0.3
    # and it stays there: the last 10 minutes of the path are all within the tolerances
    P = theta_path(res)[-600:]
    assert np.all(np.abs(P[:, 0] - 31) <= 2) and np.all(np.abs(P[:, 2] / 4000 - 1) <= 0.05)
    assert np.all(np.abs(P[:, 1] - 0.9) <= 0.1) and np.all(np.abs(P[:, 3] - 3) <= 0.3)
    # the path stays inside the configured bounds
    P = theta_path(res)
    assert P[:, 0].min() >= cfg.T_min_s and P[:, 0].max() <= cfg.T_max_s
    assert P[:, 1].min() >= cfg.rho_min and P[:, 1].max() <= cfg.rho_max
    assert P[:, 3].min() >= cfg.gamma_min and P[:, 3].max() <= cfg.gamma_max
    # the nowcast error over the second half is at the noise level (noise sd 1 veh, ~45 veh)
    half = (series[0][1800:], series[1][1800:], series[2][1800:], series[3][1800:])
    assert mean_error(res[1800:], half) < 0.03


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_path_bit_for_bit() -> None:
    series = hqm_series(900, seed=1)
    cfg = TrainerConfig(theta0=START)
    r1, _ = run(cfg, series, seed=7)
    r2, _ = run(cfg, series, seed=7)
    assert [r.theta for r in r1] == [r.theta for r in r2]
    assert [r.cost for r in r1] == [r.cost for r in r2]
    assert [(r.m_hat, r.n_hat, r.forecast_total, r.verified_total) for r in r1] == [
        (r.m_hat, r.n_hat, r.forecast_total, r.verified_total) for r in r2
    ]
    r3, _ = run(cfg, series, seed=8)
    assert [r.theta for r in r1] != [r.theta for r in r3]


# ----------------------------------------------------------------------------- fast vs exact
# With theta fixed (max_iter = 0) the fast mode's trajectory is the exact one bit for bit: every
# window restarts from the state the same fixed-theta run stored, so the floating-point
# operations are the same ones in the same order. The costs differ only by what the window
# leaves out: fast J2 = exact J2 - sum_{tau < t-W+1} alpha^(t-tau) e(tau)^2 (to 1e-12 relative,
# the summation order differs), fast J1 = mean of e^2 over the last W steps.

FIXED_N = 2500  # > the fast ring (2048 slots at the defaults): the ring wraps


@pytest.fixture(scope="module")
def fixed_runs():
    series = hqm_series(FIXED_N, seed=2)
    out = {}
    for objective in ("J1", "J2"):
        for mode in ("fast", "exact"):
            cfg = TrainerConfig(objective=objective, mode=mode, max_iter=0, theta0=START)
            res, tr = run(cfg, series)
            out[objective, mode] = (res, tr)
    return series, out


@pytest.mark.parametrize("objective", ["J1", "J2"])
def test_fixed_theta_fast_nowcast_equals_exact(fixed_runs, objective: str) -> None:
    _, out = fixed_runs
    fast, tr_fast = out[objective, "fast"]
    exact, _ = out[objective, "exact"]
    assert tr_fast.ring.size < FIXED_N  # the fast ring really wrapped
    assert all(r.theta == Theta(*START) for r in fast + exact)
    np.testing.assert_array_equal([r.m_hat for r in fast], [r.m_hat for r in exact])
    np.testing.assert_array_equal([r.n_hat for r in fast], [r.n_hat for r in exact])
    # ... and the exact-mode nowcast is the plain whole-series simulation
    series = fixed_runs[0]
    mh, nh = simulate(Theta(*START), series[0], series[1], l=L, rule="work_conserving")
    np.testing.assert_array_equal([r.m_hat for r in exact], mh)
    np.testing.assert_array_equal([r.n_hat for r in exact], nh)


def test_fixed_theta_fast_J2_is_exact_minus_tail(fixed_runs) -> None:
    series, out = fixed_runs
    fast, tr = out["J2", "fast"]
    exact, _ = out["J2", "exact"]
    alpha, W = tr.cfg.alpha, tr.W
    assert W == 459 and alpha**W <= tr.cfg.tail < alpha ** (W - 1)
    e2 = (nowcast(exact) - (series[2] + series[3])) ** 2
    worst = 0.0
    for t in range(0, FIXED_N, 7):
        s0 = max(0, t - W + 1)
        w = alpha ** (t - np.arange(t + 1))
        tail = float(np.sum(w[:s0] * e2[:s0]))
        window = float(np.sum(w[s0:] * e2[s0 : t + 1]))
        assert exact[t].cost == pytest.approx(tail + window, rel=1e-12, abs=1e-12)
        assert fast[t].cost == pytest.approx(window, rel=1e-12, abs=1e-12)
        worst = max(worst, abs(fast[t].cost - (exact[t].cost - tail)) / max(exact[t].cost, 1e-300))
        if s0 == 0:
            assert fast[t].cost == exact[t].cost  # no tail yet: same sum, same order
    assert worst <= 1e-12


def test_fixed_theta_fast_J1_is_window_mean(fixed_runs) -> None:
    series, out = fixed_runs
    fast, tr = out["J1", "fast"]
    exact, _ = out["J1", "exact"]
    W = tr.W
    assert W == 600
    e2 = (nowcast(exact) - (series[2] + series[3])) ** 2
    for t in range(0, FIXED_N, 7):
        s0 = max(0, t - W + 1)
        assert exact[t].cost == pytest.approx(float(np.mean(e2[: t + 1])), rel=1e-12)
        assert fast[t].cost == pytest.approx(float(np.mean(e2[s0 : t + 1])), rel=1e-12)


def test_exact_cost_method(fixed_runs) -> None:
    series, out = fixed_runs
    exact, tr = out["J2", "exact"]
    assert tr.exact_cost(Theta(*START)) == exact[-1].cost
    _, tr_fast = out["J2", "fast"]
    with pytest.raises(ValueError, match="wrapped"):
        tr_fast.exact_cost(Theta(*START))
    # before the ring wraps, a fast trainer's exact_cost is the full-history J
    a, b, m, n = series
    cfg = TrainerConfig(theta0=START)
    res, tr = run(cfg, (a[:1000], b[:1000], m[:1000], n[:1000]))
    ref = TrainerConfig(theta0=START, mode="exact", max_iter=0)
    res_ref, _ = run(with_theta0(ref, res[-1].theta), (a[:1000], b[:1000], m[:1000], n[:1000]))
    assert tr.exact_cost(res[-1].theta) == pytest.approx(res_ref[-1].cost, rel=1e-12)


# Fast vs exact when theta moves: the two searches draw the same random numbers but see
# different costs, so their paths part after the first window. Measured on this 30-min series
# (seed 3, work-conserving, same generator seed): see the report; bounds below are loose.
@pytest.mark.parametrize("objective", ["J1", "J2"])
def test_fast_vs_exact_moving_theta(objective: str) -> None:
    series = hqm_series(1800, seed=3)
    res = {}
    for mode in ("fast", "exact"):
        cfg = TrainerConfig(objective=objective, mode=mode, theta0=START)
        res[mode], _ = run(cfg, series, seed=5)
    Pf, Pe = theta_path(res["fast"]), theta_path(res["exact"])
    d = np.abs(Pf - Pe)
    d[:, 2] /= Pe[:, 2]
    err = {k: mean_error(v, series) for k, v in res.items()}
    print(
        f"\n{objective} fast vs exact: final theta fast {np.round(Pf[-1], 3)} exact "
        f"{np.round(Pe[-1], 3)}; max |dT| {d[:, 0].max():.1f} s, max |drho| {d[:, 1].max():.3f}, "
        f"max |dF|/F {d[:, 2].max():.3f}, max |dgamma| {d[:, 3].max():.3f}; over the second "
        f"half: mean |dT| {d[900:, 0].mean():.2f}, |drho| {d[900:, 1].mean():.4f}, |dF|/F "
        f"{d[900:, 2].mean():.4f}, |dgamma| {d[900:, 3].mean():.3f}; nowcast error fast "
        f"{err['fast']:.4f} exact {err['exact']:.4f}"
    )
    # loose: both land near the truth, and their errors are within a point of each other
    for P in (Pf, Pe):
        assert abs(P[-1, 0] - 31) <= 2 and abs(P[-1, 2] / 4000 - 1) <= 0.05
        assert abs(P[-1, 1] - 0.9) <= 0.1 and abs(P[-1, 3] - 3) <= 0.3
    assert abs(err["fast"] - err["exact"]) <= 0.01
    assert d[900:, 0].max() <= 2 and d[900:, 2].max() <= 0.05


def test_step_never_makes_theta_worse() -> None:
    # delta = 0 is in every candidate set: J(t; theta*(t)) <= J(t; theta*(t-1)).
    series = hqm_series(300, seed=4)
    a, b, m, n = series
    cfg = TrainerConfig(mode="exact", theta0=START)
    tr = Trainer(cfg, np.random.default_rng(0), l=L)
    prev = tr.theta
    moved = 0
    for i in range(300):
        r = tr.update(float(a[i]), int(b[i]), float(m[i]), float(n[i]))
        assert r.cost <= tr.exact_cost(prev)
        assert r.cost == pytest.approx(tr.exact_cost(r.theta), rel=1e-12)
        moved += r.theta != prev
        rounds, rest = divmod(r.evaluations - 1, cfg.candidates)
        assert rest == 0 and r.iterations <= rounds <= r.iterations + 1
        prev = r.theta
    assert moved > 10


# ----------------------------------------------------------------------------- forecasts


def test_verified_equals_nowcast_with_fixed_theta() -> None:
    # With theta fixed, the forecast issued at t-H with the inflows that then arrived is the
    # nowcast at t: the same trajectory.
    series = hqm_series(800, seed=5)
    cfg = TrainerConfig(max_iter=0, theta0=START, horizons_s=(60, 300))
    res, _ = run(cfg, series)
    for t, r in enumerate(res):
        for H, v in zip((60, 300), r.verified_total, strict=True):
            if t < H:
                assert v is None
            else:
                assert v == pytest.approx(r.m_hat + r.n_hat, abs=1e-9)


def test_forecast_with_constant_inflow_is_exact() -> None:
    # Constant inflow (0.5 veh/step, no platoons): the hold_mean forecast holds the last
    # minute's mean inflow, which is the inflow that then comes, so forecast(t -> t+H) =
    # nowcast(t+H).
    n = 900
    series = (np.full(n, 0.5), np.zeros(n, dtype=np.int64), np.zeros(n), np.zeros(n))
    cfg = TrainerConfig(
        max_iter=0,
        theta0=(31.0, 0.9, 1800.0, 3.0),
        horizons_s=(60, 300),
        forecast_method="hold_mean",
    )
    res, _ = run(cfg, series)
    for t in range(100, n - 300):
        assert res[t].forecast_total[0] == pytest.approx(res[t + 60].m_hat, abs=1e-9)
        assert res[t].forecast_total[1] == pytest.approx(res[t + 300].m_hat, abs=1e-9)


def test_b_rate() -> None:
    n = 1200
    b = np.zeros(n, dtype=np.int64)
    b[10] = b[700] = 10
    series = (np.zeros(n), b, np.zeros(n), np.zeros(n))
    res, _ = run(TrainerConfig(max_iter=0), series)
    assert res[0].b_veh_per_h == 0.0
    assert res[10].b_veh_per_h == pytest.approx(10 / 11 * 3600)  # 11 steps seen so far
    assert res[599].b_veh_per_h == pytest.approx(60.0)  # one platoon in the last 600 s
    assert res[650].b_veh_per_h == 0.0  # it left the 600-s window
    assert res[1199].b_veh_per_h == pytest.approx(60.0)


def test_rejects_partial_platoon() -> None:
    tr = Trainer(TrainerConfig(), np.random.default_rng(0), l=L)
    with pytest.raises(ValueError, match="whole platoons"):
        tr.update(1.0, 5, 0.0, 0.0)
    assert tr.t == -1  # nothing was taken in


# ----------------------------------------------------------------------------- config


def test_config_round_trip_and_set() -> None:
    cfg = TrainerConfig()
    assert TrainerConfig.from_dict(cfg.to_dict()) == cfg
    p = TrainerConfig.paper()
    assert (p.objective, p.rule) == ("J1", "paper")
    c2 = cfg.with_set(["alpha=0.995", "mode=exact", "candidates=4", "theta0=31,0.9,4000,3"])
    assert (c2.alpha, c2.mode, c2.candidates, c2.theta0) == (0.995, "exact", 4, TRUE.as_tuple())
    assert c2.with_set(["horizons_s=(30, 120)"]).horizons_s == (30, 120)
    for bad in (["nope=1"], ["alpha"], ["candidates=x"], ["alpha=1.5"], ["mode=slow"]):
        with pytest.raises(ValueError):
            cfg.with_set(bad)
    with pytest.raises(ValueError, match="unknown trainer config keys"):
        TrainerConfig.from_dict({"foo": 1})
    with pytest.raises(ValueError, match="objective"):
        TrainerConfig(objective="J3")
    with pytest.raises(ValueError, match="rule"):
        TrainerConfig(rule="fifo")


def test_window_steps() -> None:
    assert TrainerConfig().window_steps(1.0) == math.ceil(math.log(0.01) / math.log(0.99)) == 459
    assert TrainerConfig(objective="J1").window_steps(1.0) == 600
    assert TrainerConfig(objective="J1").window_steps(0.5) == 1200


def test_theta0_is_clipped_to_bounds() -> None:
    cfg = TrainerConfig(theta0=(500.0, 0.0, 1e6, 9.0))
    tr = Trainer(cfg, np.random.default_rng(0), l=L)
    assert tr.theta == Theta(200.0, 0.05, 18000.0, 6.0)


# ----------------------------------------------------------------------------- T_free_band
def test_free_band_keeps_T_near_the_obs_free_traverse_time() -> None:
    """T_free_band: T is searched in [band · L/v, L/v / band] of each step's obs; the band
    follows L/v(t) when the speed limit changes; without a nominal (or band 0) nothing is
    bounded beyond T_min_s..T_max_s. Data: TRUE's HQM (T = 31 s), the trainer told a free
    traverse of 50 s, then 40 s: it cannot fit T = 31 s and is held at the band's edge."""
    series = hqm_series(600, seed=3)
    a, b, m, n = series
    cfg = TrainerConfig()
    assert cfg.T_free_band == 0.85
    tr = Trainer(cfg, np.random.default_rng(0), l=L)
    Ts = []
    for i in range(600):
        nom = 50.0 if i < 300 else 40.0
        Ts.append(tr.update(float(a[i]), int(b[i]), float(m[i]), float(n[i]), nom).theta.T_s)
    Ts = np.asarray(Ts)
    assert (Ts[:300] >= math.ceil(0.85 * 50.0)).all() and (Ts[:300] <= 50 / 0.85).all()
    assert (Ts[300:] >= math.ceil(0.85 * 40.0)).all() and (Ts[300:] <= 40 / 0.85).all()
    assert Ts[299] == 43  # held at the lower edge, toward the true 31 s ...
    assert Ts[-1] < 43  # ... and it moves down as soon as the band lets it
    # no nominal, or band 0: the unbounded search finds the true T as before
    free, _ = run(cfg, series)
    off, _ = run(replace(cfg, T_free_band=0.0), series)
    assert theta_path(free).tolist() == theta_path(off).tolist()
    tr0 = Trainer(replace(cfg, T_free_band=0.0), np.random.default_rng(0), l=L)
    path0 = [tr0.update(float(a[i]), int(b[i]), float(m[i]), float(n[i]), 50.0) for i in range(600)]
    assert theta_path(path0).tolist() == theta_path(off).tolist()
    # a band narrower than one step still leaves one T: round(L/v) inside T_min..T_max
    trn = Trainer(replace(cfg, T_free_band=0.999), np.random.default_rng(0), l=L)
    assert trn.update(1.0, 0, 1.0, 0.0, 40.4).theta.T_s == 41.0


def test_free_band_is_validated_and_absent_means_off() -> None:
    for bad in (-0.1, 1.0, 1.5, math.nan):
        with pytest.raises(ValueError, match="T_free_band"):
            TrainerConfig(T_free_band=bad)
    assert TrainerConfig().with_set(["T_free_band=0"]).T_free_band == 0.0
