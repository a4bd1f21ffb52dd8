"""The platoon headway policy Δ* implied by the learned HQM.

Δ* = (l/γ) / (F − b): the time the bottleneck needs, beyond serving the measured CAV inflow
b, to discharge one platoon's worth of equivalents. With F and b in veh/h the result is
converted to seconds. When F ≤ b no finite headway clears the bottleneck: the policy says so
(``finite = False`` and a reason) instead of dividing by zero or returning a negative time.
"""

from __future__ import annotations

from array import array
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class HeadwayPolicy:
    delta_star_s: float | None
    finite: bool
    reason: str


def delta_star(l: int, gamma: float, F_veh_per_h: float, b_veh_per_h: float) -> HeadwayPolicy:
    """Δ* in seconds for platoon size l, scaling γ, capacity F and CAV inflow b."""
    if l < 1 or gamma < 1 or F_veh_per_h <= 0 or b_veh_per_h < 0:
        raise ValueError(
            f"need l >= 1, gamma >= 1, F > 0, b >= 0; got l={l}, gamma={gamma}, "
            f"F={F_veh_per_h}, b={b_veh_per_h}"
        )
    spare = F_veh_per_h - b_veh_per_h
    if spare <= 0:
        return HeadwayPolicy(
            None,
            False,
            f"CAV inflow b={b_veh_per_h:.0f} veh/h is at or above capacity "
            f"F={F_veh_per_h:.0f} veh/h: no finite headway",
        )
    return HeadwayPolicy((l / gamma) / spare * 3600.0, True, "")


# ------------------------------------------------------------------------------ decision
# A twin that is unsure keeps Δ = 0. The rules are physical, the same for every scenario:
#
# - F <= b: the closed form has no finite value (see delta_star).
# - θ still moving: over the last THETA_WINDOW_S of simulated time, F or γ moved by more
#   than THETA_MAX_REL_CHANGE relative to its current value (or less than that window
#   has been seen). 300 s holds about ten platoon arrivals at the paper's demand: a model
#   that has not settled over ten arrivals does not know the bottleneck it would act on.
# - Δ* shorter than the string's own passing time l·(spacing + τ·v)/v: consecutive
#   platoons are then head-to-head at least that far apart anyway (a string cannot be
#   passed by the next one in its lane), so a head-to-head headway below it separates
#   nothing and only slows platoon leaders. spacing = vehicle length + standstill gap of
#   the deployed CACC (5 m + 2 m, + 0.5 m insertion slack), τ its time gap (0.5 s): the
#   operator knows its own platoons' controller.
THETA_WINDOW_S = 300.0
THETA_MAX_REL_CHANGE = 0.05
PLATOON_SPACING_M = 7.5
PLATOON_TIME_GAP_S = 0.5

SURE = "sure"
UNSURE_WARMUP = "warm_up"
UNSURE_MOVING = "theta_moving"
UNSURE_NO_SPARE = "F_le_b"
BELOW_STRING = "below_string_passing_time"
MODEL_GAIN = "model_gain"
MODEL_NO_GAIN = "model_no_gain"
REASONS = (
    SURE,
    UNSURE_WARMUP,
    UNSURE_MOVING,
    UNSURE_NO_SPARE,
    BELOW_STRING,
    MODEL_GAIN,
    MODEL_NO_GAIN,
)


@dataclass(frozen=True)
class Decision:
    """The headway the twin applies, beside the closed form, and why."""

    applied_s: float
    closed_form_s: float | None
    code: str  # one of REASONS; SURE = applied is the closed form
    reason: str  # one readable sentence ("" when sure)
    theta_change: float | None  # max relative change of F, γ over the window (None: warm-up)
    string_pass_s: float
    # the model-based decision (decide_model) only: None for the guarded one
    model_best_s: float | None = None  # the candidate with the least predicted delay
    model_gain_s: float | None = None  # its predicted saving against Δ = 0 [s per vehicle]
    model_margin_s: float | None = None  # the saving it must exceed to be applied

    @property
    def sure(self) -> bool:
        return self.code in (SURE, MODEL_GAIN, MODEL_NO_GAIN)


def string_passing_s(l: int, v_free_kmh: float) -> float:
    """Time a string of l platoon members takes to pass a point at the free-flow speed [s]."""
    v = max(v_free_kmh, 1.0) / 3.6
    return l * (PLATOON_SPACING_M + PLATOON_TIME_GAP_S * v) / v


def theta_change(history: list[tuple[float, float]]) -> float:
    """Max relative change of F and γ over ``history`` [(F, γ), oldest first] vs the last."""
    f_now, g_now = history[-1]
    # = max over the history of max(|f − f_now| / f_now, |g − g_now| / g_now), bit for bit
    # (rounding is monotone and symmetric, and f_now, g_now > 0 lie within the history's
    # range), from the extremes alone: a few C loops instead of one Python step per entry
    fs, gs = zip(*history, strict=True)
    df = max(max(fs) - f_now, f_now - min(fs)) / f_now
    dg = max(max(gs) - g_now, g_now - min(gs)) / g_now
    return max(df, dg)


class ThetaWindow:
    """(t, F, γ) of a section's last :data:`THETA_WINDOW_S` (what its decisions read), with
    the window's extremes of F and γ kept as it slides (four monotone deques), so that
    :meth:`push` gives :func:`theta_change` of the window bit for bit (the same max and min
    values) in O(1) amortised instead of a pass over the ~600 entries per step.

    The entries are kept in three typed arrays (int64 t, float64 F and γ: the same values,
    as ints and floats again when read) from ``_h`` on, the entries before it dropped and
    compacted away when they are half of the arrays: ~24 bytes an entry (~7 kB for a full
    window at 1 s) where a deque of (int, float, float) tuples took ~150 (~45 kB)."""

    __slots__ = ("_f", "_fmax", "_fmin", "_g", "_gmax", "_gmin", "_h", "_t")

    def __init__(self) -> None:
        self._t = array("q")
        self._f = array("d")
        self._g = array("d")
        self._h = 0  # the oldest entry kept
        self._fmax: deque[tuple[int, float]] = deque()
        self._fmin: deque[tuple[int, float]] = deque()
        self._gmax: deque[tuple[int, float]] = deque()
        self._gmin: deque[tuple[int, float]] = deque()

    def __len__(self) -> int:
        return len(self._t) - self._h

    def __iter__(self) -> Iterator[tuple[int, float, float]]:
        h = self._h
        return zip(self._t[h:], self._f[h:], self._g[h:], strict=True)

    def _add(self, t: int, f: float, g: float) -> None:
        self._t.append(t)
        self._f.append(f)
        self._g.append(g)
        q = self._fmax
        while q and q[-1][1] <= f:
            q.pop()
        q.append((t, f))
        q = self._fmin
        while q and q[-1][1] >= f:
            q.pop()
        q.append((t, f))
        q = self._gmax
        while q and q[-1][1] <= g:
            q.pop()
        q.append((t, g))
        q = self._gmin
        while q and q[-1][1] >= g:
            q.pop()
        q.append((t, g))

    def extend(self, entries: Iterable[tuple[int, float, float]]) -> None:
        """Append entries as they are (a restored snapshot's window, oldest first)."""
        for t, f, g in entries:
            self._add(t, f, g)

    def push(self, t: int, f: float, g: float, dt_s: float) -> tuple[float, float]:
        """Add the step at t, drop what fell out of the window (the oldest kept is the last
        one at least a window old); returns (the span it covers [s], theta_change)."""
        ts = self._t
        ts.append(t)  # _add, written out (one entry a step: its call and loads are a share)
        self._f.append(f)
        self._g.append(g)
        fmax, fmin, gmax, gmin = self._fmax, self._fmin, self._gmax, self._gmin
        tf, tg = (t, f), (t, g)
        while fmax and fmax[-1][1] <= f:
            fmax.pop()
        fmax.append(tf)
        while fmin and fmin[-1][1] >= f:
            fmin.pop()
        fmin.append(tf)
        while gmax and gmax[-1][1] <= g:
            gmax.pop()
        gmax.append(tg)
        while gmin and gmin[-1][1] >= g:
            gmin.pop()
        gmin.append(tg)
        i = self._h
        last = len(ts) - 1
        while i < last and (t - ts[i + 1]) * dt_s >= THETA_WINDOW_S:
            i += 1
        if i >= 64 and 2 * i >= len(ts):  # the dropped entries are half: compact
            del ts[:i], self._f[:i], self._g[:i]
            i = 0
        self._h = i
        t0 = ts[i]
        while fmax[0][0] < t0:
            fmax.popleft()
        while fmin[0][0] < t0:
            fmin.popleft()
        while gmax[0][0] < t0:
            gmax.popleft()
        while gmin[0][0] < t0:
            gmin.popleft()
        df = max(fmax[0][1] - f, f - fmin[0][1]) / f
        dg = max(gmax[0][1] - g, g - gmin[0][1]) / g
        return (t - t0) * dt_s, max(df, dg)


def decide(
    hp: HeadwayPolicy,
    history: list[tuple[float, float]],
    history_s: float,
    l: int,
    v_free_kmh: float,
) -> Decision:
    """Apply the closed form only when the twin is sure (see the rules above).

    ``history``: (F, γ) of the steps in the last :data:`THETA_WINDOW_S` (oldest first, the
    current one last); ``history_s``: the simulated time it covers."""
    return decide_with(hp, theta_change(history) if history else None, history_s, l, v_free_kmh)


def unsure(hp: HeadwayPolicy, change: float | None, history_s: float) -> bool:
    """The twin is unsure (F ≤ b, θ seen for less than :data:`THETA_WINDOW_S`, or θ moved
    more than :data:`THETA_MAX_REL_CHANGE` in it): every decision keeps Δ = 0 then, and the
    model decision does not consult its model (:func:`decide_with` says why)."""
    return (
        not hp.finite
        or history_s < THETA_WINDOW_S
        or change is None
        or change > THETA_MAX_REL_CHANGE
    )


def decide_with(
    hp: HeadwayPolicy,
    change: float | None,
    history_s: float,
    l: int,
    v_free_kmh: float,
) -> Decision:
    """:func:`decide` from the window's :func:`theta_change` (None: no history), as
    :meth:`ThetaWindow.push` gives it."""
    return Decision(*decide_values(hp, change, history_s, l, v_free_kmh))


DecisionValues = tuple[float, float | None, str, str, float | None, float]


def decide_values(
    hp: HeadwayPolicy,
    change: float | None,
    history_s: float,
    l: int,
    v_free_kmh: float,
) -> DecisionValues:
    """:func:`decide_with`'s :class:`Decision` as the tuple of its first six fields
    (applied_s, closed_form_s, code, reason, theta_change, string_pass_s): what the twin
    writes, without the frozen dataclass made at every step (twin/core.py)."""
    passing = string_passing_s(l, v_free_kmh)
    if not hp.finite:
        return 0.0, None, UNSURE_NO_SPARE, hp.reason, change, passing
    assert hp.delta_star_s is not None
    ds = hp.delta_star_s
    if history_s < THETA_WINDOW_S or change is None:
        why = f"theta seen for {history_s:.0f} s < {THETA_WINDOW_S:.0f} s: keeping 0"
        return 0.0, ds, UNSURE_WARMUP, why, change, passing
    if change > THETA_MAX_REL_CHANGE:
        why = (
            f"F or gamma moved {change:.1%} in {THETA_WINDOW_S:.0f} s "
            f"(> {THETA_MAX_REL_CHANGE:.0%}): keeping 0"
        )
        return 0.0, ds, UNSURE_MOVING, why, change, passing
    if ds < passing:
        why = (
            f"Delta* {ds:.1f} s is below the platoon's own passing time {passing:.1f} s: "
            "it would separate nothing; keeping 0"
        )
        return 0.0, ds, BELOW_STRING, why, change, passing
    return ds, ds, SURE, "", change, passing


# ------------------------------------------------------------------------------ by the model
# "Let the twin decide by its own model" (decision = "model"): at each step the learned HQM
# is run over the trainer's window once per candidate headway on a fixed grid, with the
# window's platoon arrivals re-timed as the controller would space them (Trainer.
# headway_delays), and the predicted delays are compared, holding counted as delay. The
# candidate with the least predicted delay is applied only when its saving against Δ = 0 is
# clear, i.e. larger than what the model's own error could make of it: a count error of the
# model's RMS nowcast error on the window (rms_error_veh), held over the whole window, spread
# over the window's vehicles:  margin = rms_error_veh · window_s / vehicles  [s per vehicle].
# Otherwise, and whenever the twin is unsure (the same rules as the guarded decision: warm-up,
# θ moving, F <= b), Δ = 0. One grid and one margin rule for every scenario.
MODEL_GRID_S = tuple(float(x) for x in range(0, 13))  # 0, 1, ..., 12 s
MODEL_DRAIN_S = 1800.0  # the predicted run goes on this long at most after the window


@dataclass(frozen=True)
class ModelChoice:
    """The model's verdict on the candidates (see :func:`model_choice`)."""

    best_s: float
    gain_s: float  # predicted saving of best_s against Δ = 0 [s per vehicle]
    margin_s: float
    complete: bool  # the predicted runs of Δ = 0 and of best_s both emptied the section


def model_choice(
    deltas_s: tuple[float, ...],
    delay_veh_s: tuple[float, ...],
    emptied: tuple[bool, ...],
    vehicles: float,
    window_s: float,
    rms_error_veh: float,
) -> ModelChoice:
    """The candidate with the least predicted delay (the smallest Δ among equals), its
    predicted saving against Δ = 0 and the margin it must clear. ``deltas_s[0]`` must be 0."""
    if not deltas_s or deltas_s[0] != 0.0 or len(delay_veh_s) != len(deltas_s):
        raise ValueError("model_choice needs the candidates from Δ = 0 with one delay each")
    # the first least delay: min(range(J), key=lambda i: (delay_veh_s[i], i)) moves on to i
    # only when delay_veh_s[i] < the best so far (equal delays: the smaller i; a NaN: never),
    # as the builtin min does, and the first item equal to (or, a NaN, the same object as)
    # the one it keeps is that one
    j = delay_veh_s.index(min(delay_veh_s))
    n = max(vehicles, 1.0)
    gain = (delay_veh_s[0] - delay_veh_s[j]) / n
    margin = rms_error_veh * window_s / n
    return ModelChoice(deltas_s[j], gain, margin, bool(emptied[0] and emptied[j]))


def decide_model(
    hp: HeadwayPolicy,
    history: list[tuple[float, float]],
    history_s: float,
    choice: ModelChoice,
    l: int,
    v_free_kmh: float,
) -> Decision:
    """Apply the model's best candidate when the twin is sure and its gain is clear."""
    change = theta_change(history) if history else None
    return decide_model_with(hp, change, history_s, choice, l, v_free_kmh)


def decide_model_with(
    hp: HeadwayPolicy,
    change: float | None,
    history_s: float,
    choice: ModelChoice,
    l: int,
    v_free_kmh: float,
) -> Decision:
    """:func:`decide_model` from the window's :func:`theta_change` (None: no history), as
    :func:`decide_with` is to :func:`decide`."""
    return Decision(
        *decide_model_values(hp, change, history_s, choice, l, v_free_kmh),
        choice.best_s,
        choice.gain_s,
        choice.margin_s,
    )


def decide_model_values(
    hp: HeadwayPolicy,
    change: float | None,
    history_s: float,
    choice: ModelChoice,
    l: int,
    v_free_kmh: float,
) -> DecisionValues:
    """:func:`decide_model_with`'s :class:`Decision` as the tuple of its first six fields
    (its model fields are ``choice``'s best_s, gain_s, margin_s), as :func:`decide_values`."""
    passing = string_passing_s(l, v_free_kmh)
    ds = hp.delta_star_s
    if not hp.finite:
        return 0.0, None, UNSURE_NO_SPARE, hp.reason, change, passing
    if history_s < THETA_WINDOW_S or change is None:
        why = f"theta seen for {history_s:.0f} s < {THETA_WINDOW_S:.0f} s: keeping 0"
        return 0.0, ds, UNSURE_WARMUP, why, change, passing
    if change > THETA_MAX_REL_CHANGE:
        why = (
            f"F or gamma moved {change:.1%} in {THETA_WINDOW_S:.0f} s "
            f"(> {THETA_MAX_REL_CHANGE:.0%}): keeping 0"
        )
        return 0.0, ds, UNSURE_MOVING, why, change, passing
    best, gain, margin = choice.best_s, choice.gain_s, choice.margin_s
    if best > 0 and choice.complete and gain > margin:
        why = (
            f"the model predicts {gain:.2f} s/veh less delay at {best:g} s "
            f"than at 0 (margin {margin:.2f} s/veh)"
        )
        return best, ds, MODEL_GAIN, why, change, passing
    if best > 0:
        what = "its predicted run did not empty" if not choice.complete else "below the margin"
        why = f"best {best:g} s saves {gain:.3f} s/veh, {what} ({margin:.2f} s/veh): keeping 0"
    else:
        why = "the model predicts no saving from any headway > 0: keeping 0"
    return 0.0, ds, MODEL_NO_GAIN, why, change, passing
