"""HQM dynamics: hand-computed tiny cases, properties, and kernel == cell reference."""

from __future__ import annotations

import pickle
from dataclasses import FrozenInstanceError, astuple, replace

import numpy as np
import pytest
from hqm_twin.twin.hqm import (
    RULES,
    CellState,
    Theta,
    discharge,
    simulate,
    simulate_cells,
    simulate_many,
    step_cells,
    theta_of,
)
from hypothesis import given, settings
from hypothesis import strategies as st

# ----------------------------------------------------------------------------- hand-computed
# Tiny HQM: T = 3 cells, dt = 1 s, F = 3600 veh/h -> F = 1 equivalent per step, rho = 0.5
# (rho*F = 0.5), platoons of l = 4 CAVs with gamma = 2 -> p = l/gamma = 2 equivalents. All
# numbers are exact binary fractions, so the kernel must reproduce them exactly.
# Inflows: a = 2 non-CAVs in step 0, one platoon (b = 4) in step 1, nothing after.
#
# State after step t is (cells x1 x2 x3 | platoons P1 P2 P3 | credit c); in step t the
# bottleneck (cell 1) discharges f, k first, then cells shift and a(t), b(t) enter cell 3.
#
# rule "paper": f = min(x1, rho*F) = min(x1, 0.5)
#  t=0: x1=0 -> f=0.                 x=(0,0,2) P=(0,0,0) c=0     m=2   n=0
#  t=1: f=0.                         x=(0,2,0) P=(0,0,1) c=0     m=2   n=4
#  t=2: f=0. x1 <- 0+2               x=(2,0,0) P=(0,1,0) c=0     m=2   n=4
#  t=3: x1=2, P1=0: f=0.5, k=0 (no platoon waits: c stays 0); P1 <- 0+1
#                                    x=(1.5,0,0) P=(1,0,0) c=0   m=1.5 n=4
#  t=4: f=0.5; platoon waits: c = 0 + (1-0.5) = 0.5, k = floor(0.5/2) = 0
#                                    x=(1,0,0) P=(1,0,0) c=0.5   m=1   n=4
#  t=5: f=0.5; c = 1.0, k = 0        x1=0.5                       m=0.5 n=4
#  t=6: f=0.5; c = 1.5, k = 0        x1=0                         m=0   n=4
#  t=7: x1=0 -> f=0; c = 2.5 -> k = floor(2.5/2) = 1: the platoon leaves whole, c = 0.5,
#       and since no platoon waits any more the credit is dropped: c = 0.   m=0 n=0
#
# rule "work_conserving": f = min(x1, max(rho*F, F - p*P1))
#  t=0..2 as above.
#  t=3: P1=0 -> f = min(2, max(0.5, 1)) = 1; P1 <- 1     x1=1    m=1   n=4
#  t=4: P1=1 -> f = min(1, max(0.5, 1-2)) = 0.5; c = 0.5, k=0      x1=0.5  m=0.5 n=4
#  t=5: f=0.5; c=1.0, k=0                                  x1=0    m=0   n=4
#  t=6: f=0; c=2.0 -> k=1, the platoon leaves whole, c -> 0        m=0   n=0
#  t=7: empty                                                      m=0   n=0
#
# (The printed rule floor(min(y1, F-f)/p) would give floor(<=1/2) = 0 at every step: the
# platoon would never leave.)
TINY = Theta(T_s=3.0, rho=0.5, F_veh_per_h=3600.0, gamma=2.0)
TINY_A = np.array([2.0, 0, 0, 0, 0, 0, 0, 0])
TINY_B = np.array([0, 4, 0, 0, 0, 0, 0, 0])
TINY_EXPECTED = {
    "paper": (
        [2, 2, 2, 1.5, 1, 0.5, 0, 0],
        [0, 4, 4, 4, 4, 4, 4, 0],
    ),
    "work_conserving": (
        [2, 2, 2, 1, 0.5, 0, 0, 0],
        [0, 4, 4, 4, 4, 4, 0, 0],
    ),
}


@pytest.mark.parametrize("rule", RULES)
def test_tiny_hand_computed(rule: str) -> None:
    m_exp, n_exp = (np.array(v, dtype=float) for v in TINY_EXPECTED[rule])
    mh, nh, end = simulate_cells(TINY, TINY_A, TINY_B, l=4, rule=rule)
    np.testing.assert_array_equal(mh, m_exp)
    np.testing.assert_array_equal(nh, n_exp)
    assert end.credit == 0.0
    mk, nk = simulate(TINY, TINY_A, TINY_B, l=4, rule=rule)
    np.testing.assert_array_equal(mk, m_exp)
    np.testing.assert_array_equal(nk, n_exp)


def test_tiny_credit_states_paper() -> None:
    # The intermediate credits of the paper-rule hand computation above (t = 3..7).
    s = CellState.empty(3)
    credits = []
    ks = []
    for t in range(8):
        s, _f, k = step_cells(s, TINY_A[t], TINY_B[t] // 4, rho=0.5, F_step=1.0, p=2.0)
        credits.append(s.credit)
        ks.append(k)
    assert credits == [0, 0, 0, 0, 0.5, 1.0, 1.5, 0.0]
    assert ks == [0, 0, 0, 0, 0, 0, 0, 1]


def test_tiny_two_platoons_credit_carries() -> None:
    # Two platoons of l = 3 arrive together (b = 6) in step 1; gamma = 2 -> p = 1.5, F = 1 per
    # step, no non-CAVs (f = 0 always), T = 3, rule paper.
    #  t=1: P=(0,0,2); t=2: P=(0,2,0); t=3: P1 was 0 -> nothing leaves, P=(2,0,0)  n=6
    #  t=4: c = 1   -> k = floor(1/1.5)   = 0                       P1=2 n=6
    #  t=5: c = 2   -> k = floor(2/1.5)   = 1, c = 0.5 (one still waits, credit kept) n=3
    #  t=6: c = 1.5 -> k = 1, P1 = 0 -> c dropped to 0                              n=0
    # At t=6 one step released p = 1.5 > F = 1 equivalents: the 0.5 carried from t=5.
    th = Theta(3.0, 0.5, 3600.0, 2.0)
    a = np.zeros(8)
    b = np.array([0, 6, 0, 0, 0, 0, 0, 0])
    s = CellState.empty(3)
    got = []
    for t in range(8):
        s, f, k = step_cells(s, a[t], b[t] // 3, rho=th.rho, F_step=1.0, p=1.5)
        got.append((f, k, s.credit, 3 * int(s.P.sum())))
    assert got == [
        (0, 0, 0, 0),
        (0, 0, 0, 6),
        (0, 0, 0, 6),
        (0, 0, 0, 6),
        (0, 0, 1.0, 6),
        (0, 1, 0.5, 3),
        (0, 1, 0.0, 0),
        (0, 0, 0.0, 0),
    ]
    _, nh = simulate(th, a, b, l=3)
    np.testing.assert_array_equal(nh, [0, 6, 6, 6, 6, 3, 0, 0])


def test_T1_is_a_point_queue() -> None:
    # T = 1: arrivals of step t enter the bottleneck cell and can leave from step t+1 on.
    th = Theta(1.0, 1.0, 3600.0, 2.0)  # F = 1 per step
    a = np.array([3.0, 0, 0, 0, 0])
    mh, _, _ = simulate_cells(th, a, np.zeros(5, dtype=int), l=2)
    np.testing.assert_array_equal(mh, [3, 2, 1, 0, 0])
    mk, _ = simulate(th, a, np.zeros(5, dtype=int), l=2)
    np.testing.assert_array_equal(mk, [3, 2, 1, 0, 0])


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="rule"):
        discharge(1.0, 0, 0.0, 0.5, 1.0, 2.0, "fifo")
    with pytest.raises(ValueError, match="rule"):
        simulate(TINY, TINY_A, TINY_B, l=4, rule="fifo")
    with pytest.raises(ValueError, match="whole platoons"):
        simulate(TINY, TINY_A, np.array([0, 3, 0, 0, 0, 0, 0, 0]), l=4)
    with pytest.raises(ValueError, match="whole platoons"):
        simulate_many([TINY], TINY_A, np.array([0, 3, 0, 0, 0, 0, 0, 0]), l=4)
    with pytest.raises(ValueError, match="whole platoons"):
        simulate_cells(TINY, TINY_A, np.array([0, 3, 0, 0, 0, 0, 0, 0]), l=4)


def test_theta_steps() -> None:
    assert Theta(31.0, 0.9, 4000.0, 3.0).T_steps(1.0) == 31
    assert Theta(31.0, 0.9, 4000.0, 3.0).T_steps(0.5) == 62
    assert Theta(0.2, 0.9, 4000.0, 3.0).T_steps(1.0) == 1  # never below one cell


def test_theta_of_is_the_dataclass() -> None:
    """theta_of makes the instance Theta(...) makes: equal, the same hash, repr and fields
    in the same order, still frozen, pickled and replaced alike."""
    for x in [(31.0, 0.9, 4000.0, 3.0), (2.0, 0.05, 720.0, 1.0), (7.0, -0.0, 1e5, 6)]:
        a, b = theta_of(*x), Theta(*x)
        assert type(a) is Theta and a == b and hash(a) == hash(b) and repr(a) == repr(b)
        assert list(vars(a).items()) == list(vars(b).items()) and a.as_tuple() == x
        assert astuple(a) == astuple(b) and pickle.loads(pickle.dumps(a)) == b
        assert replace(a, rho=0.5) == replace(b, rho=0.5)
        with pytest.raises(FrozenInstanceError):
            a.rho = 1.0  # type: ignore[misc]


# ----------------------------------------------------------------------------- properties
thetas = st.builds(
    Theta,
    T_s=st.integers(1, 7).map(float),
    rho=st.floats(0.05, 1.0),
    F_veh_per_h=st.floats(720.0, 12000.0),
    gamma=st.floats(1.0, 6.0),
)


@st.composite
def scenarios(draw):
    n = draw(st.integers(1, 80))
    l = draw(st.integers(1, 12))
    a = draw(st.lists(st.floats(0.0, 4.0, allow_subnormal=False), min_size=n, max_size=n))
    P = draw(st.lists(st.integers(0, 2), min_size=n, max_size=n))
    return np.array(a), np.array(P, dtype=np.int64) * l, l


PROP = settings(max_examples=120, deadline=None)
TOL = 1e-9


@PROP
@given(theta=thetas, sc=scenarios(), rule=st.sampled_from(RULES))
def test_step_invariants(theta: Theta, sc, rule: str) -> None:
    """Conservation, capacity, whole platoons, non-negative state, for step_cells."""
    a, b, l = sc
    T = theta.T_steps(1.0)
    F = theta.F_veh_per_h / 3600.0
    p = l / theta.gamma
    s = CellState.empty(T)
    cum_in = cum_out = 0.0
    cum_P_in = cum_P_out = 0
    cum_used = 0.0  # f + k*p, equivalents that left
    for t in range(len(a)):
        c_before = s.credit
        x1, P1 = float(s.x[0]), int(s.P[0])
        s, f, k = step_cells(s, a[t], int(b[t]) // l, rho=theta.rho, F_step=F, p=p, rule=rule)
        cum_in += a[t]
        cum_out += f
        cum_P_in += int(b[t]) // l
        cum_P_out += k
        cum_used += f + k * p
        # vehicles conserved: inflow - outflow = stored (non-CAVs fluid, platoons exact)
        assert abs((cum_in - cum_out) - s.x.sum()) <= TOL * max(1.0, cum_in)
        assert cum_P_in - cum_P_out == int(s.P.sum())
        # platoons discharge whole: k is a whole number of the platoons that were waiting
        assert isinstance(k, int) and 0 <= k <= P1
        assert s.P.dtype.kind == "i"
        # no state goes negative (the credit may carry the 1e-9 rounding slack of floor)
        assert f >= 0.0 and f <= x1
        assert np.all(s.x >= 0.0) and np.all(s.P >= 0)
        assert s.credit >= -TOL
        assert s.credit < p + TOL  # never a whole platoon's worth left unused
        if P1 - k == 0:
            assert s.credit == 0.0  # no platoon left waiting: the credit is dropped
        # capacity: non-CAVs alone never exceed F (and rho*F under the paper's rule) ...
        assert f <= F + TOL
        if rule == "paper":
            assert f <= theta.rho * F + TOL
        # ... and f + g (g = k*l/gamma equivalents) never exceeds F plus the credit banked in
        # earlier steps while the platoon waited; summed from the start, never above t*F.
        assert f + k * p <= F + c_before + TOL * max(1.0, p)
        assert cum_used <= (t + 1) * F + TOL * (t + 1) * max(1.0, p)


@PROP
@given(theta=thetas, sc=scenarios(), rule=st.sampled_from(RULES))
def test_kernel_equals_cell_reference(theta: Theta, sc, rule: str) -> None:
    a, b, l = sc
    mc, nc, _ = simulate_cells(theta, a, b, l=l, rule=rule)
    mk, nk = simulate(theta, a, b, l=l, rule=rule)
    np.testing.assert_allclose(mk, mc, rtol=0, atol=TOL)
    np.testing.assert_array_equal(nk, nc)  # platoon counts are exact
    assert np.all(mk >= -TOL) and np.all(nk >= 0)
    assert np.all(nk % l == 0)


@PROP
@given(
    ths=st.lists(thetas, min_size=1, max_size=6),
    sc=scenarios(),
    rule=st.sampled_from(RULES),
)
def test_simulate_many_equals_separate_runs(ths: list[Theta], sc, rule: str) -> None:
    a, b, l = sc
    M, N = simulate_many(ths, a, b, l=l, rule=rule)
    assert M.shape == N.shape == (len(ths), len(a))
    for j, th in enumerate(ths):
        mk, nk = simulate(th, a, b, l=l, rule=rule)
        mc, nc, _ = simulate_cells(th, a, b, l=l, rule=rule)
        np.testing.assert_array_equal(M[j], mk)  # same kernel, same operations
        np.testing.assert_array_equal(N[j], nk)
        np.testing.assert_allclose(M[j], mc, rtol=0, atol=TOL)
        np.testing.assert_array_equal(N[j], nc)


@settings(max_examples=40, deadline=None)
@given(theta=thetas, sc=scenarios(), rule=st.sampled_from(RULES), dt=st.sampled_from([0.5, 2.0]))
def test_other_step_lengths(theta: Theta, sc, rule: str, dt: float) -> None:
    a, b, l = sc
    mc, nc, _ = simulate_cells(theta, a, b, l=l, rule=rule, dt_s=dt)
    mk, nk = simulate(theta, a, b, l=l, rule=rule, dt_s=dt)
    np.testing.assert_allclose(mk, mc, rtol=0, atol=TOL)
    np.testing.assert_array_equal(nk, nc)


def test_long_series_kernel_equals_cells() -> None:
    # An hour of congested traffic (cumulative counts in the thousands): the cumulative form
    # and the cell form still agree to 1e-9.
    rng = np.random.default_rng(3)
    n = 3600
    a = rng.poisson(3600 / 3600, n).astype(float)
    b = (rng.random(n) < 1270 / 10 / 3600).astype(np.int64) * 10
    th = Theta(31.0, 0.9, 4000.0, 3.0)
    for rule in RULES:
        mc, nc, _ = simulate_cells(th, a, b, l=10, rule=rule)
        mk, nk = simulate(th, a, b, l=10, rule=rule)
        assert mc.max() > 60  # a real queue builds
        np.testing.assert_allclose(mk, mc, rtol=0, atol=TOL)
        np.testing.assert_array_equal(nk, nc)
