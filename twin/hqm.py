"""Hybrid queuing model (HQM) dynamics — the paper's model, made consistent.

Unit convention (the one place it is written down):

* One model step is one observation step of ``dt_s`` seconds (1 s on the testbed).
* ``T`` is an integer number of steps (``T_s = T * dt_s``); ``F`` is given in veh/h and used
  per step as ``F * dt_s / 3600`` non-CAV equivalents.
* Non-CAVs are a fluid: ``x_k`` in vehicles (non-negative reals).
* CAVs travel as whole platoons of ``l`` vehicles. A platoon takes the room of ``p = l/γ``
  non-CAV equivalents. The model keeps CAV cells as *platoon counts* (integers) — the paper's
  ``y_k`` (equivalents) is ``p`` times that — so a platoon can never be split by rounding.
* ``m̂ = Σ x`` (vehicles) and ``n̂ = l · Σ platoons`` = ``γ · Σ y`` (CAVs counted as vehicles,
  not as non-CAV equivalents).

Cells ``T … 2`` are a pure delay line; cell 1 is the bottleneck, the only queue. In step t the
bottleneck discharges, then the arrivals of the step enter cell T:

* non-CAVs: ``f = min(x₁, ρF)`` (rule ``paper``) or ``f = min(x₁, max(ρF, F − p·P₁))``
  (rule ``work_conserving``: non-CAVs may use capacity that waiting platoons cannot);
* platoons (both rules): the paper's ``⌊min(y₁, F − f)/(l/γ)⌋`` never releases a platoon at 1-s
  steps (one step's capacity, ≈1.1 veh, is below ``l/γ`` ≈ 3.3). The faithful reading used
  here: while platoons wait, the capacity they are left (``F − f`` each step) accumulates in
  a credit ``c``; ``k = min(P₁, ⌊c/p⌋)`` whole platoons leave and ``c −= k·p``; once no
  platoon waits the credit is dropped (capacity cannot be banked by an empty queue). With a
  step long enough that ``F − f ≥ p`` a single waiting platoon leaves at once, as in the
  paper's rule; unlike it, the unused remainder (< p) carries over while more platoons wait,
  so one step may release ``f + k·p`` up to ``F`` plus that carry (tested in tests/test_hqm.py).

Observation alignment: obs ``t`` (a(t), b(t) entered during step t; m(t), n(t) on the
section at its end) is compared with the model state *after* a(t) entered cell T (the paper's
state t+1). A vehicle that arrives in step t can leave at step t+T at the earliest, so it
spends at least T steps on the modelled section.

Initial state: the empty road (all cells zero, no credit), as the testbed starts empty.

The queue is a Lindley recursion on cumulative counts: with ``A(k)`` the cumulative arrivals
through step k and ``D(t)`` the cumulative departures, the bottleneck holds
``A(t−T+1) − D(t)`` and the whole section ``A(t) − D(t)``. The compiled kernel in
:mod:`._kernel` runs on that form (state = ``D``, ``DP`` platoon departures, credit ``c``)
for K candidate parameter sets at once; :func:`simulate_cells` here is the cell-by-cell
reference it is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hqm_twin.twin import _kernel

RULES = ("paper", "work_conserving")


@dataclass(frozen=True)
class Theta:
    """Model parameters θ = (T, ρ, F, γ) in edge units."""

    T_s: float
    rho: float
    F_veh_per_h: float
    gamma: float

    def T_steps(self, dt_s: float) -> int:
        return max(1, round(self.T_s / dt_s))

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.T_s, self.rho, self.F_veh_per_h, self.gamma)


_new = object.__new__
_set = object.__setattr__


def theta_of(T_s: float, rho: float, F_veh_per_h: float, gamma: float) -> Theta:
    """``Theta(T_s, rho, F_veh_per_h, gamma)``, the same instance (the same ``__dict__``, in
    the fields' order) made with one ``object.__setattr__`` instead of the frozen
    dataclass's one per field: the trainer makes one at every step."""
    th = _new(Theta)
    _set(th, "__dict__", {"T_s": T_s, "rho": rho, "F_veh_per_h": F_veh_per_h, "gamma": gamma})
    return th


# The paper's θ values, written down here only: the trainer's default θ₀, the viewer's
# reference lines, the report's table, the tests and benchmarks import them.
NOMINAL = Theta(37.0, 0.5, 3600.0, 2.0)  # the paper's nominal values
PAPER_LEARNED = Theta(31.0, 0.9, 4000.0, 3.0)  # the paper's learned values


@dataclass(frozen=True)
class CellState:
    """The HQM state in the paper's cell form. ``x[0]``/``P[0]`` is cell 1 (the bottleneck)."""

    x: np.ndarray  # non-CAVs per cell [veh], length T
    P: np.ndarray  # platoons per cell, length T
    credit: float  # accumulated capacity for waiting platoons [equivalents]

    @staticmethod
    def empty(T: int) -> CellState:
        return CellState(np.zeros(T), np.zeros(T, dtype=np.int64), 0.0)


def discharge(
    x1: float, P1: int, credit: float, rho: float, F_step: float, p: float, rule: str
) -> tuple[float, int, float]:
    """One step of the bottleneck: (f non-CAVs, k platoons, new credit)."""
    if rule == "paper":
        f = min(x1, rho * F_step)
    elif rule == "work_conserving":
        f = min(x1, max(rho * F_step, F_step - p * P1))
    else:
        raise ValueError(f"unknown discharge rule {rule!r}; expected one of {RULES}")
    k = 0
    if P1 > 0:
        credit += F_step - f
        k = min(P1, int(np.floor(credit / p + 1e-9)))
        credit -= k * p
        if P1 - k <= 0:
            credit = 0.0
    else:
        credit = 0.0
    return f, k, credit


def step_cells(
    s: CellState,
    a: float,
    B: int,
    *,
    rho: float,
    F_step: float,
    p: float,
    rule: str = "paper",
) -> tuple[CellState, float, int]:
    """One HQM step in cell form: discharge at cell 1, shift, arrivals into cell T.

    Returns the new state and the outflows (f non-CAVs, k platoons).
    """
    T = len(s.x)
    f, k, credit = discharge(float(s.x[0]), int(s.P[0]), s.credit, rho, F_step, p, rule)
    x = np.empty(T)
    P = np.empty(T, dtype=np.int64)
    if T == 1:
        x[0] = s.x[0] - f + a
        P[0] = s.P[0] - k + B
    else:
        x[0] = s.x[0] + s.x[1] - f
        P[0] = s.P[0] + s.P[1] - k
        x[1:-1] = s.x[2:]
        P[1:-1] = s.P[2:]
        x[-1] = a
        P[-1] = B
    return CellState(x, P, credit), f, k


def simulate_cells(
    theta: Theta,
    a: np.ndarray,
    b: np.ndarray,
    *,
    l: int,
    dt_s: float = 1.0,
    rule: str = "paper",
    state: CellState | None = None,
) -> tuple[np.ndarray, np.ndarray, CellState]:
    """Reference simulation, cell by cell. ``b`` in vehicles (whole platoons).

    Returns m̂(t), n̂(t) for every obs step t (state after a(t) entered) and the end state.
    """
    T = theta.T_steps(dt_s)
    F_step = theta.F_veh_per_h * dt_s / 3600.0
    p = l / theta.gamma
    s = state if state is not None else CellState.empty(T)
    mh = np.empty(len(a))
    nh = np.empty(len(a))
    for t in range(len(a)):
        if b[t] % l:
            raise ValueError(f"b[{t}]={b[t]} is not whole platoons of l={l}")
        s, _, _ = step_cells(
            s, float(a[t]), int(b[t]) // l, rho=theta.rho, F_step=F_step, p=p, rule=rule
        )
        mh[t] = s.x.sum()
        nh[t] = l * s.P.sum()
    return mh, nh, s


def rule_code(rule: str) -> int:
    if rule not in RULES:
        raise ValueError(f"unknown discharge rule {rule!r}; expected one of {RULES}")
    return RULES.index(rule)


def simulate(
    theta: Theta,
    a: np.ndarray,
    b: np.ndarray,
    *,
    l: int,
    dt_s: float = 1.0,
    rule: str = "paper",
) -> tuple[np.ndarray, np.ndarray]:
    """m̂(t), n̂(t) over a whole series from the empty road, with the compiled kernel."""
    mh, nh = simulate_many([theta], a, b, l=l, dt_s=dt_s, rule=rule)
    return mh[0], nh[0]


def simulate_many(
    thetas: list[Theta],
    a: np.ndarray,
    b: np.ndarray,
    *,
    l: int,
    dt_s: float = 1.0,
    rule: str = "paper",
) -> tuple[np.ndarray, np.ndarray]:
    """K parameter sets in one vectorised kernel call: m̂, n̂ arrays of shape (K, len(a))."""
    a = np.asarray(a, dtype=np.float64)
    B = np.asarray(b, dtype=np.int64)
    if np.any(B % l):
        raise ValueError(f"b is not whole platoons of l={l}")
    A = np.cumsum(a)
    BP = np.cumsum(B // l).astype(np.float64)
    K, n = len(thetas), len(a)
    Ts = np.array([th.T_steps(dt_s) for th in thetas], dtype=np.int64)
    rhos = np.array([th.rho for th in thetas])
    Fs = np.array([th.F_veh_per_h * dt_s / 3600.0 for th in thetas])
    ps = np.array([l / th.gamma for th in thetas])
    mh = np.empty((K, n))
    nh = np.empty((K, n))
    model = (float(l), rule_code(rule), _kernel.OBJ_NONE, 1.0)
    _kernel.batch_trajectories((Ts, rhos, Fs, ps), model, (A, BP, A), mh, nh)
    return mh, nh
