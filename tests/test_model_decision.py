"""The model-based headway decision (TwinConfig.decision = "model"): candidate headways tested
through the learned HQM on the recent window (twin/policy.decide_model, Trainer.headway_delays,
_kernel.headway_delays), against an independent cell-by-cell reference."""

from __future__ import annotations

from dataclasses import astuple, replace
from pathlib import Path

import numpy as np
import pytest
from hqm_twin.bus import session as bus
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import verify
from hqm_twin.run import RunOptions, run
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.hqm import Theta, simulate_cells
from hqm_twin.twin.messages import Obs, Policy, decode, key_of
from hqm_twin.twin.policy import (
    MODEL_GAIN,
    MODEL_GRID_S,
    MODEL_NO_GAIN,
    UNSURE_MOVING,
    UNSURE_NO_SPARE,
    UNSURE_WARMUP,
    Decision,
    HeadwayPolicy,
    ModelChoice,
    decide_model,
    decide_model_values,
    decide_model_with,
    decide_values,
    decide_with,
    delta_star,
    model_choice,
)
from hqm_twin.twin.trainer import Trainer, TrainerConfig

F = 5000.0  # veh/h: 1.39 non-CAV equivalents per 1-s step
RHO = 0.05
T_S = 10.0


def _series(n: int, a_rate: float, every: int, cluster: int, l: int):
    """Non-CAVs at a constant rate; ``cluster`` platoons entering together every ``every`` s."""
    a = np.full(n, a_rate)
    b = np.zeros(n, dtype=np.int64)
    b[20::every] = cluster * l
    return a, b


def _pinned_trainer(a, b, l: int, gamma: float) -> Trainer:
    """A trainer whose θ stays θ0 (max_iter 0): the "learned" HQM is the synthetic one."""
    cfg = replace(TrainerConfig(), theta0=(T_S, RHO, F, gamma), max_iter=0, T_free_band=0.0)
    tr = Trainer(cfg, np.random.default_rng(0), l=l, dt_s=1.0)
    for x, y in zip(a, b, strict=True):
        tr.update(float(x), int(y), 0.0, 0.0)
    assert tr.theta == Theta(T_S, RHO, F, gamma)
    return tr


def _reference(a, b, l: int, gamma: float, s0: int, delta_s: float, drain: int) -> float:
    """Vehicle-seconds (on the section or held before it) from s0 on, with the platoon
    arrivals from s0 on re-timed to headway Δ, by the cell-by-cell HQM (twin.hqm)."""
    n = len(a)
    times = [t for t in range(s0, n) for _ in range(int(b[t]) // l)]
    shifted, last = [], -1e18
    for t in times:
        last = float(np.ceil(max(t, last + delta_s) - 1e-9))
        shifted.append(int(last))
    N = max(n, max(shifted, default=0) + 1) + drain
    ae = np.zeros(N)
    ae[:n] = a
    bo = np.zeros(N, dtype=np.int64)  # the platoons' own arrivals (vehicles)
    bo[:n] = b
    be = bo.copy()  # what enters the section: re-timed from s0 on
    be[s0:] = 0
    for t in shifted:
        be[t] += l
    mh, nh, _ = simulate_cells(Theta(T_S, RHO, F, gamma), ae, be, l=l, rule="work_conserving")
    held = np.cumsum(bo) - np.cumsum(be)  # arrived, not yet let in
    return float(np.sum(mh[s0:] + nh[s0:] + held[s0:]))


@pytest.mark.parametrize("n", [300, 700])  # the window from the empty road / inside the ring
@pytest.mark.parametrize(("l", "gamma", "cluster"), [(2, 2.0, 3), (8, 1.3, 2)])
def test_predicted_delays_match_the_cell_reference(n, l, gamma, cluster) -> None:
    a, b = _series(n, 1.3, 30, cluster, l)
    tr = _pinned_trainer(a, b, l, gamma)
    pr = tr.headway_delays(MODEL_GRID_S, 1800.0)
    s0 = max(0, n - tr.W)
    assert (s0 > 0) == (n > tr.W)
    assert all(pr.emptied)
    for d, got in zip(pr.deltas_s, pr.delay_veh_s, strict=True):
        want = _reference(a, b, l, gamma, s0, d, 4000)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-6), d
    assert pr.vehicles == pytest.approx(a[s0:].sum() + b[s0:].sum())
    assert pr.window_s == n - s0


def _decide(tr: Trainer, history_s: float = 600.0, history=None, b_veh_h: float = 1000.0):
    pr = tr.headway_delays(MODEL_GRID_S, 1800.0)
    mc = model_choice(*(pr.deltas_s, pr.delay_veh_s, pr.emptied, pr.vehicles, pr.window_s, 0.0))
    hp = delta_star(tr.l, tr.gamma, tr.F, b_veh_h)
    hist = history if history is not None else [(tr.F, tr.gamma)] * 10
    return mc, decide_model(hp, hist, history_s, mc, tr.l, 80.0)


def test_picks_a_headway_where_spacing_lowers_the_predicted_delay() -> None:
    # short platoons (l/γ = 1 equivalent < one step's capacity 1.39) clustered three at a time
    # on a bottleneck near capacity: the cluster squeezes the non-CAVs to ρF and leaves part
    # of a step's capacity unused when its last platoon leaves; spaced 1 s apart they do not
    a, b = _series(300, 1.3, 30, 3, 2)
    mc, dec = _decide(_pinned_trainer(a, b, 2, 2.0))
    assert mc.best_s > 0 and mc.gain_s > 1.0 and mc.complete
    assert dec.code == MODEL_GAIN and dec.applied_s == mc.best_s > 0
    assert dec.closed_form_s is not None and dec.model_gain_s == mc.gain_s
    assert f"{mc.best_s:g} s" in dec.reason


def test_keeps_zero_where_spacing_does_not_lower_the_predicted_delay() -> None:
    # the testbed's platoons (8 vehicles, γ 1.3: 6 equivalents, more than a step's capacity):
    # a head-to-head headway only holds them back, the model sees no saving
    a, b = _series(300, 1.3, 30, 2, 8)
    mc, dec = _decide(_pinned_trainer(a, b, 8, 1.3))
    assert mc.best_s == 0.0 and mc.gain_s == 0.0
    assert dec.code == MODEL_NO_GAIN and dec.applied_s == 0.0 and "no saving" in dec.reason


def test_a_gain_below_the_models_own_error_is_not_taken() -> None:
    a, b = _series(300, 1.3, 30, 3, 2)
    tr = _pinned_trainer(a, b, 2, 2.0)
    pr = tr.headway_delays(MODEL_GRID_S, 1800.0)
    exact = model_choice(pr.deltas_s, pr.delay_veh_s, pr.emptied, pr.vehicles, pr.window_s, 0.0)
    # an RMS count error that, held over the window, is worth more than the predicted gain
    rms = 1.1 * exact.gain_s * pr.vehicles / pr.window_s
    mc = model_choice(pr.deltas_s, pr.delay_veh_s, pr.emptied, pr.vehicles, pr.window_s, rms)
    assert mc.margin_s > mc.gain_s > 0
    dec = decide_model(delta_star(2, 2.0, F, 1000.0), [(F, 2.0)] * 10, 600.0, mc, 2, 80.0)
    assert dec.applied_s == 0.0 and dec.code == MODEL_NO_GAIN and "below the margin" in dec.reason


def test_keeps_zero_when_unsure_and_says_why() -> None:
    clear = ModelChoice(best_s=5.0, gain_s=3.0, margin_s=0.1, complete=True)
    hp = delta_star(8, 1.3, F, 1200.0)
    steady = [(F, 1.3)] * 10
    cases = [
        (hp, steady, 100.0, UNSURE_WARMUP),  # less than the 300-s θ window seen
        (hp, [(F * 0.9, 1.3), *steady], 600.0, UNSURE_MOVING),  # F moved 10 %
        (HeadwayPolicy(None, False, "F <= b"), steady, 600.0, UNSURE_NO_SPARE),
    ]
    for h, hist, span, code in cases:
        dec = decide_model(h, hist, span, clear, 8, 80.0)
        assert dec.applied_s == 0.0 and dec.code == code and dec.reason, code
        assert dec.model_best_s == 5.0  # what the model would do is still published
    incomplete = replace(clear, complete=False)
    dec = decide_model(hp, steady, 600.0, incomplete, 8, 80.0)
    assert dec.applied_s == 0.0 and dec.code == MODEL_NO_GAIN and "did not empty" in dec.reason
    assert decide_model(hp, steady, 600.0, clear, 8, 80.0).applied_s == 5.0


def test_model_choice_takes_the_first_least_delay_as_the_keyed_min() -> None:
    """The candidate is min(range(J), key=lambda i: (delay[i], i)) exactly: ties (the
    smaller Δ), -0.0 against 0.0, and NaNs (first or later, one object or many)."""
    rng = np.random.default_rng(7)
    nan = float("nan")
    cases = [
        (1.0, 1.0, 1.0),
        (3.0, 1.0, 2.0, 1.0),
        (0.0, -0.0, 0.0),
        (-0.0, 0.0),
        (nan, 1.0, 0.5),
        (2.0, nan, 1.0, nan, 1.0),
        (2.0, float("nan"), float("nan"), 2.0),
        (nan, nan),
    ]
    for _ in range(300):
        x = rng.integers(0, 4, size=int(rng.integers(1, 14))).astype(float).tolist()
        x = [nan if v == 3.0 and rng.random() < 0.3 else v for v in x]
        cases.append(tuple(x))
    for d in cases:
        deltas = tuple(float(i) for i in range(len(d)))
        mc = model_choice(deltas, d, (True,) * len(d), 10.0, 60.0, 1.0)
        j = min(range(len(d)), key=lambda i: (d[i], i))
        assert mc.best_s == deltas[j], d


def test_decision_values_are_the_decisions_fields() -> None:
    """decide_values / decide_model_values: the first six fields of the Decision that
    decide_with / decide_model_with return (what twin/core.py writes), on every branch."""
    hps = [delta_star(8, 1.3, F, 1200.0), delta_star(8, 1.3, F, 5200.0), delta_star(8, 6, F, 0)]
    choices = [
        ModelChoice(5.0, 3.0, 0.1, True),
        ModelChoice(5.0, 3.0, 0.1, False),
        ModelChoice(5.0, 0.01, 0.1, True),
        ModelChoice(0.0, 0.0, 0.1, True),
    ]
    for hp in hps:
        for change in (None, 0.0, 0.01, 0.2):
            for span in (100.0, 300.0, 600.0):
                for v in (30.0, 100.0):
                    d = decide_with(hp, change, span, 8, v)
                    got = decide_values(hp, change, span, 8, v)
                    assert got == astuple(d)[:6] and Decision(*got) == d
                    for mc in choices:
                        d = decide_model_with(hp, change, span, mc, 8, v)
                        got = decide_model_values(hp, change, span, mc, 8, v)
                        assert got == astuple(d)[:6]
                        assert (d.model_best_s, d.model_gain_s, d.model_margin_s) == (
                            mc.best_s,
                            mc.gain_s,
                            mc.margin_s,
                        )


def test_model_choice_rejects_a_grid_without_zero() -> None:
    with pytest.raises(ValueError, match="Δ = 0"):
        model_choice((1.0, 2.0), (1.0, 2.0), (True, True), 10.0, 60.0, 0.0)


def _obs(t: int, a: int, b: int, m: int, n: int) -> tuple[str, bytes]:
    o = Obs(run_id="r", section="s1", seq=t, t=t, dt_s=1.0, a=a, b=b, m=m, n=n, l=8,
            v_free_kmh=80.0, L_m=800.0)  # fmt: skip
    return key_of("s1", "obs"), o.encode()


def test_core_publishes_the_model_decision_at_schema_5() -> None:
    rng = np.random.default_rng(3)
    stream, on = [], 0
    for t in range(400):
        a, b = int(rng.poisson(0.9)), 8 * int(rng.random() < 0.05)
        on = max(0, on + a + b - int(rng.poisson(1.2)))
        stream.append(_obs(t, a, b, on, 0))
    core = TwinCore(TwinConfig(close_loop=True, decision="model"))
    out = [x for k, p in stream for x in core.handle(k, p)]
    pol = [decode(p) for k, p in out if k.endswith("/policy")]
    ctl = [decode(p) for k, p in out if k.endswith("/control")]
    assert len(pol) == len(ctl) == 400
    assert all(isinstance(p, Policy) and p.encode().startswith(b'{"v":5,') for p in pol)
    assert [decode(p.encode()) for p in pol] == pol  # v5 round trip
    assert [c.headway_s for c in ctl] == [p.applied_s for p in pol]
    # the model is consulted (and its fields written) exactly when the twin is sure
    consulted = [p for p in pol if p.method == "model"]
    assert all(p.model_best_s in MODEL_GRID_S and p.model_margin_s >= 0 for p in consulted)
    assert all(p.decision in (MODEL_GAIN, MODEL_NO_GAIN) for p in consulted)
    rest = [p for p in pol if p.method == ""]
    assert len(consulted) + len(rest) == 400 and rest
    assert all(p.decision in (UNSURE_WARMUP, UNSURE_MOVING, UNSURE_NO_SPARE) for p in rest)
    assert all(p.model_best_s is None and b'"method"' not in p.encode() for p in rest)
    assert {p.decision for p in pol[:300]} <= {"warm_up", "F_le_b"}
    assert all(p.applied_s == 0.0 for p in pol if p.decision != MODEL_GAIN)
    # the guarded decision of the same stream writes no v5 field (schema 3 as before)
    g = TwinCore(TwinConfig(close_loop=True, decision="guarded"))
    gpol = [decode(p) for k, p in (x for k, q in stream for x in g.handle(k, q)) if "policy" in k]
    assert all(p.method == "" and p.encode().startswith(b'{"v":3,') for p in gpol)


def test_closed_loop_recording_with_the_model_decision_replays_byte_for_byte(
    tmp_path: Path,
) -> None:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    s = run(
        RunOptions(
            scenario="stationary",
            upstream_m=1500,
            duration_s=420,
            seed=5,
            out=tmp_path,
            progress=False,
            rrd=False,
            close_loop=True,
            decision="model",
            bus=bus.BusOptions(listen=(ep,)),
        )
    )
    assert all(s["checks"].values())
    rec = open_recording(tmp_path / "run.mcap")
    pol = [decode(m.data) for m in rec.messages() if m.kind == "policy"]
    ctl = [decode(m.data) for m in rec.messages() if m.kind == "control"]
    assert len(pol) == 420 and all(p.v == 5 for p in pol)
    # the model's fields exactly where it was consulted (the twin sure), none elsewhere
    assert all((p.method == "model") == (p.decision in (MODEL_GAIN, MODEL_NO_GAIN)) for p in pol)
    assert len(ctl) == 420 and {p.decision for p in pol} - {"warm_up", "F_le_b"}  # past warm-up
    r = verify(tmp_path / "run.mcap")
    assert r.identical and r.complete, r.difference and r.difference.describe()
    states = sum(n for k, n in r.recorded.items() if k.endswith("/state"))
    assert r.compared == 3 * 420 + states  # every pred, params, policy (v5) and state
    # replay compares the policy; the control sent is its applied_s
    assert [c.headway_s for c in ctl] == [p.applied_s for p in pol]
