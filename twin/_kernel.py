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

import ctypes
import functools
import importlib.util
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

HAVE_NUMBA = importlib.util.find_spec("numba") is not None
_LAZY: list[_Lazy] = []
_REAL = False
_LOCK = threading.Lock()


class _Lazy:
    """A kernel numba compiles, imported and decorated on the first call of any kernel: a
    process that never runs one (the SUMO publisher, which reaches this module through
    publishers.synthetic; the recorder) never imports numba, about 0.2 s of CPU at each start.
    The first call rebinds every kernel's module global to its numba dispatcher (or, without
    numba, to the plain function), so kernels calling kernels, and callers that look them up
    as ``_kernel.name``, reach the compiled ones directly."""

    def __init__(self, f: Callable[..., Any], options: dict[str, Any]) -> None:
        self.f, self.options = f, options
        functools.update_wrapper(self, f)
        _LAZY.append(self)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if not _REAL:
            _realize()
        return self.f.__globals__[self.f.__name__](*args, **kwargs)


def _realize() -> None:
    global _REAL
    with _LOCK:
        if _REAL:
            return
        if HAVE_NUMBA:
            import numba  # not one of our modules: a deferred third-party import

            globals()["next_double"] = _next_double_intrinsic()
            for z in _LAZY:
                z.f.__globals__[z.f.__name__] = numba.njit(**z.options)(z.f)
        else:  # pragma: no cover
            for z in _LAZY:
                z.f.__globals__[z.f.__name__] = z.f
        _REAL = True


def njit(*args: Any, **options: Any) -> Any:
    """``numba.njit``, deferred (see :class:`_Lazy`)."""
    if args and callable(args[0]):
        return _Lazy(args[0], {})
    return lambda f: _Lazy(f, options)


# --------------------------------------------------------------------------- the generator
# A numpy Generator passed to a compiled function costs ~20 µs per call (numba types it in
# Python and unboxes its bit generator through three ctypes casts, every call): more than the
# whole of a held-θ search. The search takes instead what that unboxing yields, two integers
# made once per generator (:func:`rng_handle`), and draws through the same function pointer
# with the same state pointer, so the draws are the generator's own, in its order, and its
# state moves exactly as ``rng.random`` would move it.
_NEXT_DOUBLE = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_void_p)


def rng_handle(rng: np.random.Generator) -> tuple[int, int]:
    """(address of the bit generator's ``next_double``, address of its state): what
    :func:`next_double` reads. Valid while ``rng`` lives (the caller keeps it)."""
    ct = rng.bit_generator.ctypes
    fn = ctypes.cast(ct.next_double, ctypes.c_void_p).value
    assert fn is not None
    return int(fn), int(ct.state_address)


def next_double(fn: int, state: int) -> float:
    """One uniform in [0, 1) from the bit generator behind :func:`rng_handle` (as
    ``Generator.random()``). Plain Python here; compiled code calls the pointer directly
    (:func:`_next_double_intrinsic`, bound in this name when numba is realized)."""
    return float(_NEXT_DOUBLE(fn)(state))


def _next_double_intrinsic() -> Any:
    """``next_double`` as a numba intrinsic: the call numba's own ``Generator.random`` makes
    (numba/np/random/generator_core.py: the ``next_double`` pointer called with the state
    address), from the two integers."""
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    ir = cgutils.ir  # numba's own IR builder (llvmlite.ir), as numba's intrinsics use it

    @intrinsic
    def next_double(typingctx, fn, state):  # type: ignore[no-untyped-def]
        sig = types.float64(types.uintp, types.uintp)

        def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
            f, st = args
            fnty = ir.FunctionType(ir.DoubleType(), (context.get_value_type(types.uintp),))
            return builder.call(builder.inttoptr(f, fnty.as_pointer()), (st,))

        return sig, codegen

    return next_double


OBJ_NONE = -1
OBJ_J1 = 0  # mean of the squared error over the evaluated steps
OBJ_J2 = 1  # sum of alpha^(t-tau) times the squared error

State = tuple[float, float, float]  # (D, DP, c)
ThetaK = tuple[int, float, float, float]  # (T, rho, F, p) in kernel units
Model = tuple[float, int, int, float]  # (l, rule, objective, alpha)
Hist = tuple[np.ndarray, np.ndarray, np.ndarray]  # (A, BP, TOT)


@njit(cache=True, nogil=True, inline="always")
def _at(X: np.ndarray, k: int) -> float:
    """X[k % len(X)] for k >= 0, with a mask instead of a division when len(X) is a power
    of two (the trainer's rings): the same element."""
    R = X.shape[0]
    if R & (R - 1) == 0:
        return X[k & (R - 1)]
    return X[k % R]


@njit(cache=True, nogil=True, inline="always")
def _cum(X: np.ndarray, k: int) -> float:
    if k < 0:
        return 0.0
    return _at(X, k)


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
            e = m + nn - _at(TOT, tau)
            if objective == 0:
                cost += e * e / nsteps
            else:
                cost += alpha ** (t - tau) * e * e
    D, DP, c = state
    return cost, D, DP, c, m, nn


@njit(cache=True, nogil=True)
def powers(alpha: float, n: int) -> np.ndarray:
    """alpha ** d for d = 0 … n−1, each computed as :func:`batch_cost` computes its J₂ weight
    ``alpha ** (t − tau)`` (a float to an int64 power, numba's exponentiation by squaring):
    the same bits, read from a table instead of recomputed at every step of every call."""
    out = np.empty(n)
    for d in range(n):
        out[d] = alpha**d
    return out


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
    """Cost and end state of K candidates. ``out`` has shape (K, 6): cost, D, DP, c, m̂, n̂.
    (:func:`batch_cost_w` without a table of J₂ weights.)"""
    batch_cost_w(ths, model, hist, s0, t, state, out, np.empty(0))


@njit(cache=True, nogil=True)
def batch_cost_w(
    ths: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    out: np.ndarray,
    wpow: np.ndarray,
) -> None:
    """Cost and end state of K candidates. ``out`` has shape (K, 6): cost, D, DP, c, m̂, n̂.

    Each candidate goes through exactly :func:`run_one`'s operations (the same :func:`step`,
    the same sums in the same order), so every row is bit for bit run_one's; the loop is
    turned inside out (steps outside, candidates inside) so that what the candidates share at
    a step is read once (the inflow entered, the observed total, the J₂ weight α^(t−τ)) and
    the K independent recurrences overlap in the CPU. A ring whose length is a power of two
    (the trainer's) is indexed with a mask instead of a division. ``wpow``: α^d for d < its
    length (:func:`powers`), used when it covers the window (t − s0 < its length)."""
    A, BP, TOT = hist
    Ts, rhos, Fs, ps = ths
    K = Ts.shape[0]
    objective, alpha = model[2], model[3]
    nsteps = t - s0 + 1
    D, DP, C = np.empty(K), np.empty(K), np.empty(K)
    M, N, cost = np.zeros(K), np.zeros(K), np.zeros(K)
    for j in range(K):
        D[j], DP[j], C[j] = state
    R = A.shape[0]
    mask = R - 1
    pow2 = (R & mask) == 0 and TOT.shape[0] == R and BP.shape[0] == R
    table = t - s0 < wpow.shape[0]
    for tau in range(s0, t + 1):
        if pow2 and tau >= 0:
            it = tau & mask
            entered = (A[it], BP[it])
            y = TOT[it]
        else:
            entered = (_cum(A, tau), _cum(BP, tau))
            y = TOT[tau % TOT.shape[0]]
        if objective == OBJ_J2:
            w = wpow[t - tau] if table else alpha ** (t - tau)
        else:
            w = 0.0
        for j in range(K):
            T = Ts[j]
            k = tau - T
            if k < 0:
                arrived = (0.0, 0.0)
            else:
                ik = (k & mask) if pow2 else k % R
                arrived = (A[ik], BP[ik])
            (d, dp, c), m, nn = step(
                (D[j], DP[j], C[j]), arrived, entered, (T, rhos[j], Fs[j], ps[j]), model
            )
            D[j], DP[j], C[j], M[j], N[j] = d, dp, c, m, nn
            if objective >= 0:
                e = m + nn - y
                if objective == OBJ_J1:
                    cost[j] += e * e / nsteps
                else:
                    cost[j] += w * e * e
    for j in range(K):
        out[j, 0], out[j, 1], out[j, 2] = cost[j], D[j], DP[j]
        out[j, 3], out[j, 4], out[j, 5] = C[j], M[j], N[j]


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


@njit(cache=True, nogil=True, inline="always")
def _cum_ext(X: np.ndarray, k: int, t: int, rate: float, whole: bool) -> float:
    """Cumulative value at k: recorded up to t, then growing at ``rate`` per step."""
    if k < 0:
        return 0.0
    if k <= t:
        return _at(X, k)
    v = (k - t) * rate
    if whole:
        v = math.floor(v + 1e-9)
    return _at(X, t) + v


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


@njit(cache=True, nogil=True, inline="always")
def _cum_known(X: np.ndarray, k: int, t: int, known: np.ndarray, rate: float, whole: bool) -> float:
    """Cumulative value at k: recorded up to t, then ``known[j]`` = what is known to arrive over
    t+1 … t+j+1 (j < len(known)), then growing at ``rate`` per step beyond."""
    if k < 0:
        return 0.0
    if k <= t:
        return _at(X, k)
    E = known.shape[0]
    d = k - t
    if d <= E:
        v = known[d - 1]
    else:
        v = (known[E - 1] if E > 0 else 0.0) + (d - E) * rate
    if whole:
        v = math.floor(v + 1e-9)
    return _at(X, t) + v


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


@njit(cache=True, nogil=True)
def cost_and_verified(
    th: ThetaK,
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    wpow: np.ndarray,
    best: np.ndarray,
    vcols: tuple[np.ndarray, ...],
    Hs: np.ndarray,
    dt_s: float,
    ver: np.ndarray,
) -> None:
    """:func:`batch_cost_w` of the one candidate ``th`` into ``best`` (its row), and in the
    same loop :func:`verified` into ``ver``: the verified runs (each :func:`run_one` from the
    ring's state and θ at t−H, ``vcols`` = (T, RHO, F, P, D, DP, C)) end at t as the cost's
    run does, and are independent of it, so their serial recurrences overlap in the CPU.
    Each recurrence goes through exactly the operations of the function it stands for: the
    same bits."""
    A, BP, TOT = hist
    objective, alpha = model[2], model[3]
    l = model[0]
    nsteps = t - s0 + 1
    table = t - s0 < wpow.shape[0]
    cT, cR, cF, cP, cD, cDP, cC = vcols
    V = Hs.shape[0]
    vT = np.zeros(V, dtype=np.int64)
    vr, vF, vp = np.zeros(V), np.zeros(V), np.zeros(V)
    vD, vDP, vC, vM, vN = np.zeros(V), np.zeros(V), np.zeros(V), np.zeros(V), np.zeros(V)
    start = np.zeros(V, dtype=np.int64)
    lo = s0
    for h in range(V):
        H = Hs[h]
        if t - H < 0:
            start[h] = t + 1  # no run: ver[h] = NaN
            continue
        j = (t - H) % cT.shape[0]
        vT[h], vr[h], vF[h], vp[h] = int(cT[j]), cR[j], cF[j] * dt_s / 3600.0, l / cP[j]
        vD[h], vDP[h], vC[h] = cD[j], cDP[j], cC[j]
        start[h] = t - H + 1
        lo = min(lo, t - H + 1)
    T, rho, F, p = th
    D, DP, C = state
    M, N, cost = 0.0, 0.0, 0.0
    for tau in range(lo, t + 1):
        entered = (_cum(A, tau), _cum(BP, tau))
        if tau >= s0:
            y = _at(TOT, tau)
            if objective == OBJ_J2:
                w = wpow[t - tau] if table else alpha ** (t - tau)
            else:
                w = 0.0
            k = tau - T
            arrived = (0.0, 0.0) if k < 0 else (_at(A, k), _at(BP, k))
            (D, DP, C), M, N = step((D, DP, C), arrived, entered, (T, rho, F, p), model)
            if objective >= 0:
                e = M + N - y
                if objective == OBJ_J1:
                    cost += e * e / nsteps
                else:
                    cost += w * e * e
        for h in range(V):
            if tau >= start[h]:
                k = tau - vT[h]
                (vD[h], vDP[h], vC[h]), vM[h], vN[h] = step(
                    (vD[h], vDP[h], vC[h]),
                    (_cum(A, k), _cum(BP, k)),
                    entered,
                    (vT[h], vr[h], vF[h], vp[h]),
                    model,
                )
    best[0], best[1], best[2], best[3], best[4], best[5] = cost, D, DP, C, M, N
    for h in range(V):
        ver[h] = vM[h] + vN[h] if start[h] <= t else np.nan


@njit(cache=True, nogil=True)
def search(
    rng: tuple[int, int],
    theta: np.ndarray,
    conf: np.ndarray,
    steps: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    out: np.ndarray,
    best: np.ndarray,
    wpow: np.ndarray,
    vcols: tuple[np.ndarray, ...],
    Hs: np.ndarray,
    dt_s: float,
    ver: np.ndarray,
) -> tuple[int, int]:
    """One step of the online search (trainer.py's Algorithm 1) in one compiled call.

    ``theta`` = (T steps, rho, F veh/h, gamma), updated in place to θ*(t); ``conf`` =
    (candidates K, max_iter, eps_rel, p_perturb, F scale dt_s/3600, l); ``out`` (K, 6) is
    scratch, ``best`` (6,) gets the cost and end state of θ*(t) (as :func:`batch_cost`'s
    rows); ``wpow`` the J₂ weights (:func:`batch_cost_w`); the verified forecasts of the
    horizons ``Hs`` go to ``ver`` (:func:`cost_and_verified`, with θ*(t−1)'s cost). The draws
    are ``rng.random((K, 9))`` per iteration from the section's own generator (``rng``: its
    :func:`rng_handle`; the K × 9 uniforms in C order, as ``Generator.random`` fills them), in
    the order the per-iteration Python loop made them, and every number goes through the same
    operations: the outputs are the same bit for bit. Returns (moves, evaluations)."""
    K, max_iter = int(conf[0]), int(conf[1])
    eps_rel, p_perturb, fscale, l = conf[2], conf[3], conf[4], conf[5]
    T, rho, F, g = int(theta[0]), theta[1], theta[2], theta[3]
    one = (T, rho, F * fscale, l / g)
    cost_and_verified(one, model, hist, s0, t, state, wpow, best, vcols, Hs, dt_s, ver)
    evals, moves = 1, 0
    if max_iter <= 0 or best[0] <= 0.0:  # θ held (shed levels 2-4), or a cost of 0: no move,
        theta[0], theta[1], theta[2], theta[3] = T, rho, F, g  # no draw, no candidate buffers
        return moves, evals
    Ts = np.empty(K, dtype=np.int64)
    rhos, Fs, gs = np.empty(K), np.empty(K), np.empty(K)
    Fk, pk = np.empty(K), np.empty(K)
    cur = np.empty(4)
    u = np.empty((K, 9))
    fn, st = rng
    for _ in range(max_iter):
        if best[0] <= 0.0:
            break
        for j in range(K):
            for c in range(9):
                u[j, c] = next_double(fn, st)
        cur[0], cur[1], cur[2], cur[3] = T, rho, F, g
        perturb(u, cur, steps, lo, hi, p_perturb, Ts, rhos, Fs, gs)
        for j in range(K):
            Fk[j] = Fs[j] * fscale
            pk[j] = l / gs[j]
        batch_cost_w((Ts, rhos, Fk, pk), model, hist, s0, t, state, out, wpow)
        evals += K
        j = 0  # np.argmin: the first minimum, or the first NaN
        for k in range(1, K):
            if out[j, 0] != out[j, 0]:
                break
            if out[k, 0] < out[j, 0] or out[k, 0] != out[k, 0]:
                j = k
        if out[j, 0] <= best[0] * (1.0 - eps_rel) and out[j, 0] < best[0]:
            T, rho, F, g = int(Ts[j]), rhos[j], Fs[j], gs[j]
            for i in range(6):
                best[i] = out[j, i]
            moves += 1
        else:
            break
    theta[0], theta[1], theta[2], theta[3] = T, rho, F, g
    return moves, evals


@njit(cache=True, nogil=True)
def step_search(
    rng: tuple[int, int],
    theta: np.ndarray,
    conf: np.ndarray,
    steps: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    model: Model,
    ring: np.ndarray,
    a: float,
    platoons: int,
    total: float,
    s0: int,
    t: int,
    out: np.ndarray,
    best: np.ndarray,
    wpow: np.ndarray,
    Hs: np.ndarray,
    dt_s: float,
    ver: np.ndarray,
    n_b: int,
) -> tuple[int, int, float]:
    """Trainer.update's step t in one call: the obs into the history ring, :func:`search`,
    then θ*(t) and its end state into the ring. ``ring``: the trainer's rows (trainer.RING_COLS:
    A, BP, TOT, T, RHO, F, P, D, DP, C, a, B), each a ring of the same length; the obs: ``a``
    non-CAVs, ``platoons`` (b / l), ``total`` (m + n). Each value written is the one the
    per-column Python writes made (the same sums, the same float64s). Returns (moves,
    evaluations, the platoon rate of the last ``n_b`` steps [CAV/h]: Trainer._b_rate's
    operations on the same numbers)."""
    R = ring.shape[1]
    i, ip = t % R, (t - 1) % R
    A, BP, TOT = ring[0], ring[1], ring[2]
    prevA = A[ip] if t > 0 else 0.0
    prevBP = BP[ip] if t > 0 else 0.0
    ring[10, i] = a
    ring[11, i] = platoons
    A[i] = prevA + a
    BP[i] = prevBP + platoons
    TOT[i] = total
    if s0 <= 0:
        state = (0.0, 0.0, 0.0)
    else:
        j = (s0 - 1) % R
        state = (ring[7, j], ring[8, j], ring[9, j])
    vcols = (ring[3], ring[4], ring[5], ring[6], ring[7], ring[8], ring[9])
    moves, evals = search(
        rng, theta, conf, steps, lo, hi, model, (A, BP, TOT), s0, t, state, out, best, wpow,
        vcols, Hs, dt_s, ver,
    )  # fmt: skip
    ring[7, i], ring[8, i], ring[9, i] = best[1], best[2], best[3]
    ring[3, i] = float(int(theta[0]))
    ring[4, i], ring[5, i], ring[6, i] = theta[1], theta[2], theta[3]
    n = min(t + 1, n_b)
    got = BP[i] - (BP[(t - n) % R] if t - n >= 0 else 0.0)
    return moves, evals, got * model[0] / (n * dt_s) * 3600.0


@njit(cache=True, nogil=True)
def headway_delays(
    th: ThetaK,
    model: Model,
    hist: Hist,
    s0: int,
    t: int,
    state: State,
    deltas: np.ndarray,
    drain: int,
    out: np.ndarray,
) -> None:
    """Predicted delay of the window s0..t under each candidate platoon headway (the
    model-based headway decision, twin/policy.py).

    For candidate ``deltas[j]`` (in steps) the platoon arrivals of s0..t are re-timed as the
    controller would space them: the k-th platoon enters at ``t'_k = max(t_k, t'_{k-1} + Δ)``
    (rounded up to a whole step; the non-CAV arrivals stay). From ``state`` (after s0-1) the
    HQM runs s0..t and then on with no new arrivals (the held platoons still enter) until the
    section is empty or ``drain`` steps have passed. ``out[j, 0]``: the vehicle-steps spent
    on the section or held before it, each vehicle counted from its own arrival (so holding
    is delay); ``out[j, 1]``: 1.0 if the section emptied within the run, else 0.0. A
    candidate that re-times no platoon (every gap already at least Δ) is the run of Δ = 0
    (``deltas[0]``, when it is 0) and is not simulated again.
    """
    A, BP, _ = hist
    T = th[0]
    l = model[0]
    n = t - s0 + 1 + drain  # steps s0 .. s0+n-1
    # the ring read once, unwrapped: LA[x - lo] = _cum(A, x), LB likewise, for lo <= x <= t
    lo = min(s0 - T, s0 - 1)
    LA, LB = np.empty(t - lo + 1), np.empty(t - lo + 1)
    for x in range(lo, t + 1):
        LA[x - lo] = _cum(A, x)
        LB[x - lo] = _cum(BP, x)
    npl = np.empty(t - s0 + 1, dtype=np.int64)  # platoons arriving at each step of s0..t
    for tau in range(s0, t + 1):
        npl[tau - s0] = int(LB[tau - lo] - LB[tau - 1 - lo] + 0.5)
    base = LB[s0 - 1 - lo]
    A_end = LA[t - lo]
    BP_end = LB[t - lo]
    J = deltas.shape[0]
    CS = np.zeros((J, n))  # per candidate: its shifted cumulative platoon arrivals
    last_ins = np.empty(J, dtype=np.int64)
    cend = np.empty(J)  # per candidate: its cumulative platoon arrivals past its last entry
    sim = np.zeros(J, dtype=np.bool_)  # simulated (else: the run of Δ = 0)
    for j in range(J):
        d = deltas[j]
        cs = CS[j]
        last = -1e18
        last_in = s0 - 1
        moved = False
        for tau in range(s0, t + 1):
            for _ in range(npl[tau - s0]):
                tpi = math.ceil(max(float(tau), last + d) - 1e-9)
                last = float(tpi)
                if tpi - s0 >= n:
                    tpi = s0 + n - 1
                moved = moved or tpi != tau
                cs[tpi - s0] += 1.0
                last_in = max(last_in, tpi)
        last_ins[j] = last_in
        if j > 0 and deltas[0] == 0.0 and not moved:
            continue  # nothing re-timed: the run of Δ = 0
        sim[j] = True
        acc = base
        # the cumulative sum up to the last platoon's entry; past it every entry is the same
        # (acc + 0.0 ..., = acc + 0.0 bit for bit), read from cend (not summed to n)
        for u in range(last_in - s0 + 1):
            acc += cs[u]
            cs[u] = acc
        cend[j] = acc + 0.0
    # the simulated candidates' runs side by side (independent recurrences, one loop), each
    # through exactly its own operations, each stopping where it empties
    D, DP, C = np.empty(J), np.empty(J), np.empty(J)
    total, emptied = np.zeros(J), np.zeros(J)
    active = sim.copy()
    left = 0
    for j in range(J):
        D[j], DP[j], C[j] = state
        left += 1 if active[j] else 0
    for tau in range(s0, s0 + n):
        if left == 0:
            break
        i = tau - T
        a_ent = LA[min(tau, t) - lo]
        a_arr = LA[min(i, t) - lo]
        b_in = LB[min(tau, t) - lo]
        for j in range(J):
            if not active[j]:
                continue
            if i < s0:
                bp_arr = LB[i - lo]
            else:
                bp_arr = CS[j, i - s0] if i <= last_ins[j] else cend[j]
            bp_ent = CS[j, tau - s0] if tau <= last_ins[j] else cend[j]
            (dj, dpj, cj), _m, _nn = step(
                (D[j], DP[j], C[j]), (a_arr, bp_arr), (a_ent, bp_ent), th, model
            )
            D[j], DP[j], C[j] = dj, dpj, cj
            total[j] += (a_ent - dj) + l * (b_in - dpj)
            if tau >= t and i >= last_ins[j] and dj >= A_end - 1e-9 and dpj >= BP_end - 1e-9:
                emptied[j] = 1.0
                active[j] = False
                left -= 1
    for j in range(J):
        if sim[j]:
            out[j, 0] = total[j]
            out[j, 1] = emptied[j]
    for j in range(J):
        if not sim[j]:
            out[j, 0] = out[0, 0]
            out[j, 1] = out[0, 1]


@njit(cache=True, nogil=True)
def pairwise_sum(a: np.ndarray, i0: int, n: int) -> float:
    """The sum of a[i0 : i0+n] in exactly numpy's order (its pairwise summation of a
    contiguous float64 reduction: eight accumulators in blocks of at most 128, halves split
    on multiples of 8 above), so ``pairwise_sum(a, i0, n) / n`` is ``a[i0:i0+n].mean()`` bit
    for bit."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i0 + i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[i0], a[i0 + 1], a[i0 + 2], a[i0 + 3]
        r4, r5, r6, r7 = a[i0 + 4], a[i0 + 5], a[i0 + 6], a[i0 + 7]
        i = 8
        end = n - n % 8
        while i < end:
            k = i0 + i
            r0 += a[k]
            r1 += a[k + 1]
            r2 += a[k + 2]
            r3 += a[k + 3]
            r4 += a[k + 4]
            r5 += a[k + 5]
            r6 += a[k + 6]
            r7 += a[k + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[i0 + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a, i0, n2) + pairwise_sum(a, i0 + n2, n - n2)


@njit(cache=True, nogil=True)
def forecast_means(
    th: ThetaK,
    model: Model,
    hist: Hist,
    t: int,
    inflow: tuple[float, float],
    known_a: np.ndarray,
    known_bp: np.ndarray,
    use_known: bool,
    state: State,
    out: np.ndarray,
    first: np.ndarray,
    count: np.ndarray,
    means: np.ndarray,
) -> None:
    """:func:`forecast` (or, with ``use_known``, :func:`forecast_known`) into ``out``, then the
    path means of twin/forecast.py's ``path_means`` in one call: ``means[h]`` = the mean of
    out[first[h] : first[h] + count[h]], summed in numpy's order (:func:`pairwise_sum`)."""
    if use_known:
        forecast_known(th, model, hist, t, inflow, known_a, known_bp, state, out)
    else:
        forecast(th, model, hist, t, inflow, state, out)
    for h in range(first.shape[0]):
        means[h] = (0.0 + pairwise_sum(out, first[h], count[h])) / count[h]


@njit(cache=True, nogil=True)
def verified(
    cols: tuple[np.ndarray, ...],
    model: Model,
    hist: Hist,
    t: int,
    Hs: np.ndarray,
    dt_s: float,
    out: np.ndarray,
) -> None:
    """For each horizon Hs[h]: m̂+n̂ at t as issued at t−H (the state and θ kept in the ring
    at t−H: ``cols`` = (T, RHO, F, P, D, DP, C)) with the inflows that then arrived, into
    out[h]; NaN while t < H (the trainer's ``_verified``, the same operations)."""
    cT, cR, cF, cP, cD, cDP, cC = cols
    R = cT.shape[0]
    empty = np.empty(0)
    l = model[0]
    for h in range(Hs.shape[0]):
        H = Hs[h]
        if t - H < 0:
            out[h] = np.nan
            continue
        j = (t - H) % R
        th = (int(cT[j]), cR[j], cF[j] * dt_s / 3600.0, l / cP[j])
        r = run_one(th, model, hist, t - H + 1, t, (cD[j], cDP[j], cC[j]), empty, empty)
        out[h] = r[4] + r[5]
