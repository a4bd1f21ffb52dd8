"""Headway policy Δ* = (l/γ)/(F − b)."""

from __future__ import annotations

import math

import pytest
from hqm_twin.twin.policy import delta_star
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
