"""Headway policy Δ* = (l/γ)/(F − b)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hqm_twin.twin.policy import (
    THETA_WINDOW_S,
    ThetaWindow,
    decide,
    decide_with,
    delta_star,
    string_passing_s,
    theta_change,
)
from hypothesis import given, settings
from hypothesis import strategies as st


def test_golden_paper_value() -> None:
    # (10/3 equivalents) / (4000 - 1270 veh/h) * 3600 s/h = 3.3333 / 2730 * 3600 = 4.3956 s
    hp = delta_star(10, 3.0, 4000.0, 1270.0)
    assert hp.finite and hp.reason == ""
    assert hp.delta_star_s == pytest.approx(4.395, abs=0.001)
    assert hp.delta_star_s == pytest.approx(10 / 3 / 2730 * 3600, rel=1e-12)


def test_text_gamma_gives_5_3() -> None:
    # the paper's text says gamma = 2.5: that gives 5.3 s, not the 4.4 s of its table
    assert delta_star(10, 2.5, 4000.0, 1270.0).delta_star_s == pytest.approx(5.27, abs=0.01)


@pytest.mark.parametrize("b", [4000.0, 4000.5, 9000.0])
def test_no_finite_headway(b: float) -> None:
    hp = delta_star(10, 3.0, 4000.0, b)
    assert hp.finite is False
    assert hp.delta_star_s is None
    assert "capacity" in hp.reason and "no finite headway" in hp.reason


@pytest.mark.parametrize(
    "args",
    [(0, 3.0, 4000.0, 1270.0), (10, 0.5, 4000.0, 1270.0), (10, 3.0, 0.0, 0.0), (10, 3, 4000, -1)],
)
def test_invalid_inputs_raise(args) -> None:
    with pytest.raises(ValueError, match="need l >= 1"):
        delta_star(*args)


@settings(max_examples=200, deadline=None)
@given(
    l=st.integers(1, 30),
    gamma=st.floats(1.0, 6.0),
    F=st.floats(720.0, 18000.0),
    frac=st.floats(0.0, 0.999),
)
def test_properties(l: int, gamma: float, F: float, frac: float) -> None:
    b = frac * F
    hp = delta_star(l, gamma, F, b)
    assert hp.finite and hp.delta_star_s is not None
    assert hp.delta_star_s > 0 and math.isfinite(hp.delta_star_s)
    # one platoon's equivalents discharged at the spare capacity in exactly delta*
    assert hp.delta_star_s * (F - b) / 3600.0 == pytest.approx(l / gamma, rel=1e-9)
    # more CAV inflow -> longer headway; more capacity -> shorter
    assert delta_star(l, gamma, F, b * 0.5).delta_star_s <= hp.delta_star_s
    assert delta_star(l, gamma, F * 1.1, b).delta_star_s <= hp.delta_star_s


# ------------------------------------------------------------------------------ decision
STEADY = [(4000.0, 3.0)] * 301  # 300 s of a settled θ


def test_decision_keeps_zero_when_unsure_and_says_why() -> None:
    sure = delta_star(10, 3.0, 3000.0, 1270.0)  # 6.9 s
    big = delta_star(10, 1.0, 3000.0, 1270.0)  # 20.8 s, above the string's passing time
    # F <= b: no finite headway
    d = decide(delta_star(10, 3.0, 1000.0, 1270.0), STEADY, 300.0, 10, 100.0)
    assert (d.applied_s, d.closed_form_s, d.code) == (0.0, None, "F_le_b") and d.reason
    # θ seen for less than the window
    d = decide(big, STEADY[:100], 99.0, 10, 100.0)
    assert (d.applied_s, d.code) == (0.0, "warm_up") and d.closed_form_s == big.delta_star_s
    # θ still moving: F 8 % lower 300 s ago
    moving = [(4320.0, 1.0)] + [(4000.0, 1.0)] * 300
    d = decide(big, moving, 300.0, 10, 100.0)
    assert (d.applied_s, d.code) == (0.0, "theta_moving") and d.theta_change > 0.05
    # below the platoon's own passing time: 10 * (7.5 + 0.5 * 27.8) / 27.8 = 7.7 s
    assert string_passing_s(10, 100.0) == pytest.approx(10 * (7.5 + 0.5 * 100 / 3.6) / (100 / 3.6))
    d = decide(sure, STEADY, 300.0, 10, 100.0)
    assert (d.applied_s, d.code) == (0.0, "below_string_passing_time")
    assert d.closed_form_s == pytest.approx(6.93, abs=0.01)
    assert d.closed_form_s < d.string_pass_s
    # sure: the closed form is applied
    d = decide(big, STEADY, 300.0, 10, 100.0)
    assert d.sure and d.applied_s == d.closed_form_s == big.delta_star_s and d.reason == ""


@pytest.mark.parametrize("dt_s", [1.0, 0.5, 7.0])
def test_theta_window_is_the_full_pass_bit_for_bit(dt_s: float) -> None:
    """The sliding extremes give the per-step pass over the window's entries exactly (the
    same span, the same change, the same decision), with ties, plateaus, jumps in t (gaps)
    and a restore of the window half-way."""
    rng = np.random.default_rng(5)
    w = ThetaWindow()
    ref: deque[tuple[int, float, float]] = deque()
    t = 0
    hp = delta_star(10, 3.0, 4000.0, 1270.0)
    for i in range(3000):
        t += 1 if rng.random() < 0.9 else int(rng.integers(2, 90))
        # coarse values: many exact ties; runs up, down and flat
        f = float(3000 + 10 * int(rng.integers(0, 40)) * (1 if i % 500 < 250 else -1) + i)
        g = float(np.round(2.0 + rng.random(), 2))
        ref.append((t, f, g))
        while len(ref) > 1 and (t - ref[1][0]) * dt_s >= THETA_WINDOW_S:
            ref.popleft()
        span_ref = (t - ref[0][0]) * dt_s
        hist = [(a, b) for _, a, b in ref]
        span, change = w.push(t, f, g, dt_s)
        assert span == span_ref
        assert change == theta_change(hist)
        assert decide_with(hp, change, span, 10, 100.0) == decide(hp, hist, span, 10, 100.0)
        assert list(w) == list(ref)
        assert all(type(x) is int for x, _, _ in w)  # t read back as it went in
        # the dropped entries are compacted away: the arrays stay within twice the window
        assert len(w._t) <= max(2 * len(ref), len(ref) + 64)
        if i == 1700:  # a restore: the window rebuilt from its entries
            w = ThetaWindow()
            w.extend(ref)
