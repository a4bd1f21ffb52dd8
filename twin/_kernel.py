"""The hot loop: HQM simulation and cost of K candidate θ over a window, compiled by numba.

State is in cumulative form (see :mod:`hqm_twin.twin.hqm`): ``D`` cumulative non-CAV departures,
``DP`` cumulative platoon departures, ``c`` the capacity credit of waiting platoons. Inputs
are ring buffers of the section's history, indexed by the absolute step ``k`` at
``k % R`` (``R`` the buffers' length): ``A`` cumulative non-CAV arrivals through k, ``BP``
cumulative platoon arrivals, ``TOT`` observed m+n. Values before step 0 are 0 (the empty road).

Every kernel runs the one transition :func:`step` (in the spirit of a functional
``transition(state, params)``) and takes its inputs packed:

* ``th``: θ of one candidate in kernel units, ``(T, rho, F, p)``: T in steps, F in non-CAV
  equivalents per step, p = l/γ; ``ths``: K candidates as the tuple of arrays
  ``(Ts, rhos, Fs, ps)``;
* ``model``: what stays fixed for a section, ``(l, rule, objective, alpha)`` — platoon size,
  discharge rule code, ``OBJ_*`` and the J₂ discount (the last two unused by trajectories and
  forecasts);
* ``hist``: the ring buffers ``(A, BP, TOT)``;
* ``state``: ``(D, DP, c)`` after the step before the first one simulated.

Without numba (it is a declared dependency, but the core stays importable without it) the
same functions run as plain Python, much slower and with identical results.
"""

from __future__ import annotations

import math

import numpy as np

try:  # pragma: no cover - exercised implicitly
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        if args and callable(args[0]):
            return args[0]
        return lambda f: f


OBJ_NONE = -1
OBJ_J1 = 0  # mean of the squared error over the evaluated steps
OBJ_J2 = 1  # sum of alpha^(t-tau) times the squared error

State = tuple[float, float, float]  # (D, DP, c)
ThetaK = tuple[int, float, float, float]  # (T, rho, F, p) in kernel units
Model = tuple[float, int, int, float]  # (l, rule, objective, alpha)
Hist = tuple[np.ndarray, np.ndarray, np.ndarray]  # (A, BP, TOT)


@njit(cache=True, nogil=True)
def _cum(X: np.ndarray, k: int) -> float:
    if k < 0:
        return 0.0
    return X[k % X.shape[0]]


@njit(cache=True, nogil=True)
def _discharge(
    q: float, P: float, c: float, rho: float, F: float, p: float, rule: int
) -> tuple[float, float, float]:
    """The bottleneck in one step: (f non-CAVs, k platoons, credit) — see twin.hqm."""
    rF = rho * F
    f = min(q, rF) if rule == 0 else min(q, max(rF, F - p * P))
    k = 0.0
    if P > 0.5:
        c += F - f
        k = min(P, math.floor(c / p + 1e-9))
        c -= k * p
        if P - k < 0.5:
            c = 0.0
    else:
        c = 0.0
    return f, k, c


@njit(cache=True, nogil=True, inline="always")
def step(
    state: State,
    arrived: tuple[float, float],
    entered: tuple[float, float],
    th: ThetaK,
    model: Model,
) -> tuple[State, float, float]:
    """One HQM step τ in cumulative form, the one transition every kernel runs.

    ``arrived`` = (A(τ−T), BP(τ−T)): what has reached the bottleneck; ``entered`` =
    (A(τ), BP(τ)): what has entered the section. Returns the state after τ and
    (m̂(τ), n̂(τ)).
    """
    D, DP, c = state
    _, rho, F, p = th
    q = arrived[0] - D
    if q < 0.0:
        D += q
        q = 0.0
    P = arrived[1] - DP
    if P < 0.0:
        DP += P
        P = 0.0
    f, k, c = _discharge(q, P, c, rho, F, p, model[1])
    D += f
    DP += k
    m = entered[0] - D
    nn = model[0] * (entered[1] - DP)
    return (D, DP, c), m, nn


@njit(cache=True, nogil=True)
def run_one(
    th: ThetaK,
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    mh: np.ndarray,
    nh: np.ndarray,
) -> tuple[float, float, float, float, float, float]:
    """Simulate steps s0..t from ``state`` (after step s0-1); return the cost and end state.

    The cost is ``model``'s objective against ``TOT`` (0 for ``OBJ_NONE``). m̂, n̂ of each
    step go to ``mh``/``nh`` (length t-s0+1), unless they have length 0.
    Returns (cost, D, DP, c, m_hat(t), n_hat(t)).
    """
    A, BP, TOT = hist
    T = th[0]
    objective, alpha = model[2], model[3]
    store = mh.shape[0] > 0
    cost = 0.0
    m = 0.0
    nn = 0.0
    nsteps = t - s0 + 1
    for tau in range(s0, t + 1):
        state, m, nn = step(
            state,
            (_cum(A, tau - T), _cum(BP, tau - T)),
            (_cum(A, tau), _cum(BP, tau)),
            th,
            model,
        )
        if store:
            mh[tau - s0] = m
            nh[tau - s0] = nn
        if objective >= 0:
            e = m + nn - TOT[tau % TOT.shape[0]]
            if objective == 0:
                cost += e * e / nsteps
            else:
                cost += alpha ** (t - tau) * e * e
    D, DP, c = state
    return cost, D, DP, c, m, nn


@njit(cache=True, nogil=True)
def batch_cost(
    ths: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    out: np.ndarray,
) -> None:
    """Cost and end state of K candidates. ``out`` has shape (K, 6): cost, D, DP, c, m̂, n̂."""
    Ts, rhos, Fs, ps = ths
    dummy = np.empty(0)
    for j in range(Ts.shape[0]):
        th = (Ts[j], rhos[j], Fs[j], ps[j])
        r = run_one(th, model, hist, s0, t, state, dummy, dummy)
        for i in range(6):
            out[j, i] = r[i]


@njit(cache=True, nogil=True)
def batch_trajectories(
    ths: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    model: Model,
    hist: Hist,
    mh: np.ndarray,
    nh: np.ndarray,
) -> None:
    """Whole-series m̂, n̂ of K candidates from the empty road into (K, n) arrays; the
    buffers in ``hist`` hold the n steps unwrapped."""
    Ts, rhos, Fs, ps = ths
    n = hist[0].shape[0]
    for j in range(Ts.shape[0]):
        th = (Ts[j], rhos[j], Fs[j], ps[j])
        run_one(th, model, hist, 0, n - 1, (0.0, 0.0, 0.0), mh[j], nh[j])


@njit(cache=True, nogil=True)
def _cum_ext(X: np.ndarray, k: int, t: int, rate: float, whole: bool) -> float:
    """Cumulative value at k: recorded up to t, then growing at ``rate`` per step."""
    if k < 0:
        return 0.0
    R = X.shape[0]
    if k <= t:
        return X[k % R]
    v = (k - t) * rate
    if whole:
        v = math.floor(v + 1e-9)
    return X[t % R] + v


@njit(cache=True, nogil=True)
def forecast(
    th: ThetaK,
    model: Model,
    hist: Hist,
    t: int,
    inflow: tuple[float, float],
    state: State,
    out: np.ndarray,
) -> None:
    """m̂+n̂ for t+1..t+H into out[0..H-1] (H = len(out)), from ``state`` after t, holding the
    inflow rates ``(a_bar, b_bar)``: non-CAVs per step, platoons per step (arriving whole)."""
    A, BP, _ = hist
    T = th[0]
    a_bar, b_bar = inflow
    for tau in range(t + 1, t + out.shape[0] + 1):
        state, m, nn = step(
            state,
            (_cum_ext(A, tau - T, t, a_bar, False), _cum_ext(BP, tau - T, t, b_bar, True)),
            (_cum_ext(A, tau, t, a_bar, False), _cum_ext(BP, tau, t, b_bar, True)),
            th,
            model,
        )
        out[tau - t - 1] = m + nn


@njit(cache=True, nogil=True)
def _cum_known(X: np.ndarray, k: int, t: int, known: np.ndarray, rate: float, whole: bool) -> float:
    """Cumulative value at k: recorded up to t, then ``known[j]`` = what is known to arrive over
    t+1 … t+j+1 (j < len(known)), then growing at ``rate`` per step beyond."""
    if k < 0:
        return 0.0
    R = X.shape[0]
    if k <= t:
        return X[k % R]
    E = known.shape[0]
    d = k - t
    if d <= E:
        v = known[d - 1]
    else:
        v = (known[E - 1] if E > 0 else 0.0) + (d - E) * rate
    if whole:
        v = math.floor(v + 1e-9)
    return X[t % R] + v


@njit(cache=True, nogil=True)
def forecast_known(
    th: ThetaK,
    model: Model,
    hist: Hist,
    t: int,
    inflow: tuple[float, float],
    known_a: np.ndarray,
    known_bp: np.ndarray,
    state: State,
    out: np.ndarray,
) -> None:
    """As :func:`forecast`, but the arrivals over t+1 … t+E are the known ones: ``known_a[j]``
    non-CAVs and ``known_bp[j]`` platoons (cumulative, fractional; counted whole once complete)
    over t+1 … t+j+1 (E = len(known_a) = len(known_bp)); the rates ``inflow`` beyond."""
    A, BP, _ = hist
    T = th[0]
    a_bar, b_bar = inflow
    for tau in range(t + 1, t + out.shape[0] + 1):
        state, m, nn = step(
            state,
            (
                _cum_known(A, tau - T, t, known_a, a_bar, False),
                _cum_known(BP, tau - T, t, known_bp, b_bar, True),
            ),
            (
                _cum_known(A, tau, t, known_a, a_bar, False),
                _cum_known(BP, tau, t, known_bp, b_bar, True),
            ),
            th,
            model,
        )
        out[tau - t - 1] = m + nn


@njit(cache=True, nogil=True)
def perturb(
    u: np.ndarray,
    theta: np.ndarray,
    steps: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    p_perturb: float,
    Ts: np.ndarray,
    rhos: np.ndarray,
    Fs: np.ndarray,
    gs: np.ndarray,
) -> None:
    """K candidates around theta = (T, rho, F, gamma) from uniforms u (K x 9).

    Each coordinate is perturbed with probability p_perturb (u[:, 0:4]); a candidate with
    none gets one, chosen by u[:, 4]. T moves by a whole number of steps in 1..step_T with
    sign and size from u[:, 5]; rho and gamma by up to ±step, F by up to ±step_F_rel (relative),
    from u[:, 6:9] mapped to [-1, 1]. Everything is clipped to [lo, hi].
    """
    for j in range(u.shape[0]):
        m0 = u[j, 0] < p_perturb
        m1 = u[j, 1] < p_perturb
        m2 = u[j, 2] < p_perturb
        m3 = u[j, 3] < p_perturb
        if not (m0 or m1 or m2 or m3):
            w = min(3, int(u[j, 4] * 4.0))
            m0 = w == 0
            m1 = w == 1
            m2 = w == 2
            m3 = w == 3
        v = 2.0 * u[j, 5] - 1.0
        T = theta[0]
        if m0:
            mag = min(steps[0], 1.0 + math.floor(abs(v) * steps[0]))
            T += mag if v >= 0.0 else -mag
        Ts[j] = int(min(hi[0], max(lo[0], T)))
        r = theta[1] + ((2.0 * u[j, 6] - 1.0) * steps[1] if m1 else 0.0)
        rhos[j] = min(hi[1], max(lo[1], r))
        F = theta[2] * (1.0 + ((2.0 * u[j, 7] - 1.0) * steps[2] if m2 else 0.0))
        Fs[j] = min(hi[2], max(lo[2], F))
        g = theta[3] + ((2.0 * u[j, 8] - 1.0) * steps[3] if m3 else 0.0)
        gs[j] = min(hi[3], max(lo[3], g))
