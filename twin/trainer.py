"""Online training of the HQM: the paper's Algorithm 1 (J₁) and its discounted variant (J₂).

At every step t the search starts from θ*(t−1) (warm start) and first evaluates the cost of
that current θ. Each iteration (at most ``max_iter``) draws a set of K random perturbations
from a passed-in ``numpy.random.Generator`` (each moves at least one coordinate; clipping at
a bound may give θ back) and moves to the best of them only if its cost is below the current
θ's by at least ``eps_rel`` (relative) and strictly; otherwise, or once the cost is 0, the
search stops. δ = 0 is not a member of the set: the guarantee that a step never makes the
cost J(t; θ) worse comes from comparing every move with the current θ (the printed algorithm
would move to a worse neighbour once before stopping).

Cost evaluation — two modes over the same kernel:

* ``exact``: every candidate re-simulates the whole history from the empty road; J₁ is the
  mean squared error over all steps, J₂ the α-discounted sum. Per-step cost grows with t.
  This is the reference.
* ``fast`` (default): every candidate re-simulates only the last W steps, starting from the
  running model's state at t−W (the nowcast state the twin itself kept at that step, in
  cumulative form, so that a candidate with another T still conserves vehicles). For J₂, W is
  where α^W falls to ``tail`` (0.01 → W = 459 at α = 0.99): the truncated tail weighs at most
  ``tail`` of the sum. For J₁ the window (``window_s``) makes it a sliding-window mean: a
  different, adaptive estimator, reported as such. Per-step cost is O(K·W): flat in t, and
  memory per section is a fixed ring of W + T_max + H_max steps.

With θ fixed, the fast mode's trajectory is the exact one bit for bit (same operations in the
same order), and its J₂ differs from the exact J₂ by exactly the truncated tail (tested).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
from hqm_twin.twin import _kernel, forecast
from hqm_twin.twin.hqm import NOMINAL, RULES, Theta, rule_code, theta_of
from hqm_twin.twin.messages import DT_MIN_S

# Overload shedding (the live twin picks a level per batch, bus/twin_service.py; the level
# applied to each step is recorded in its params, so replay applies the same):
#   0  the full search (up to max_iter moves of K candidates each)
#   1  one move at most (max_iter = 1): K + 1 evaluations instead of up to 20 K + 1
#   2  θ held (only θ*(t-1) evaluated: the nowcast) on the sections whose θ moved least,
#      i.e. θ did not change at their last step, except every SHED_SEARCH_EVERY-th step of a
#      section (so none is held for ever); the other sections at level 1
#   3  θ held on every section
#   4  θ held, and the forecast is persistence (y(t) at every horizon, the last interval's
#      widths: forecast.persist), the forecast state not updated (no EWA, inflow, conformal
#      or ACI learning from that step); the policy decision in twin/core.py is cheaper too
# Nowcast, verified forecasts, b and the policy are computed at every level; the forecast
# at levels 0-3.
SHED_LEVELS = (0, 1, 2, 3, 4)
SHED_SEARCH_EVERY = 4  # at level 2 a section searches (at level 1) at least every 4th step
MAX_RING = 1 << 20  # steps of history a fast-mode section may keep (12 columns of float64)
_NO_TRAJ = np.empty(0)  # run_one stores no trajectory

FORECAST_METHODS = ("hqm_ewa", "hold_mean", "hqm_ewa_up")
EWA_METHODS = ("hqm_ewa", "hqm_ewa_up")  # the ones with twin/forecast.py's state and intervals
_CHOICES = {
    "objective": ("J1", "J2"),
    "mode": ("fast", "exact"),
    "rule": RULES,
    "forecast_method": FORECAST_METHODS,
}
# name: (low, low open?, high, high open?, integer?)
_RANGES: dict[str, tuple[float, bool, float, bool, bool]] = {
    "alpha": (0, True, 1, True, False),
    "tail": (0, True, 1, True, False),
    "window_s": (0, True, 86400, False, False),
    "candidates": (1, False, 1000, False, True),
    "max_iter": (0, False, 1000, False, True),
    "eps_rel": (0, False, 1, False, False),
    "p_perturb": (0, True, 1, False, False),
    "step_T_s": (0, False, 3600, False, False),
    "step_rho": (0, False, 1, False, False),
    "step_F_rel": (0, False, 1, False, False),
    "step_gamma": (0, False, 10, False, False),
    "T_min_s": (1, False, 3600, False, False),
    "T_max_s": (1, False, 3600, False, False),
    "rho_min": (0, False, 1, False, False),
    "rho_max": (0, False, 1, False, False),
    "F_min_veh_per_h": (0, True, 100_000, False, False),
    "F_max_veh_per_h": (0, True, 100_000, False, False),
    "gamma_min": (1, False, 100, False, False),
    "gamma_max": (1, False, 100, False, False),
    "forecast_inflow_s": (0, True, 86400, False, False),
    "b_window_s": (0, True, 86400, False, False),
    "T_free_band": (0, False, 1, True, False),
    "forecast_score_warm": (0, False, 100, False, False),
}


@dataclass(frozen=True)
class TrainerConfig:
    """Every knob of the online trainer. Defaults are the ones ``hqm run`` uses."""

    objective: str = "J2"  # "J1" (stationary, paper Alg. 1) or "J2" (discounted)
    alpha: float = 0.99  # J2 discount per step
    mode: str = "fast"  # "fast" (windowed, flat per-step cost) or "exact" (full history)
    tail: float = 0.01  # fast J2: window W where alpha^W <= tail
    window_s: float = 600.0  # fast J1: sliding window
    rule: str = "work_conserving"  # discharge rule: "paper" or "work_conserving"
    candidates: int = 8  # perturbations per iteration (K)
    max_iter: int = 20  # moves per step at most
    eps_rel: float = 1e-4  # stop when the relative improvement is below this
    p_perturb: float = 0.5  # probability that a coordinate is perturbed
    step_T_s: float = 2.0
    step_rho: float = 0.03
    step_F_rel: float = 0.03
    step_gamma: float = 0.1
    T_min_s: float = 2.0
    T_max_s: float = 200.0
    rho_min: float = 0.05
    rho_max: float = 1.0
    F_min_veh_per_h: float = 720.0
    F_max_veh_per_h: float = 18000.0
    gamma_min: float = 1.0
    gamma_max: float = 6.0
    theta0: tuple[float, float, float, float] = NOMINAL.as_tuple()  # (T_s, rho, F, gamma)
    horizons_s: tuple[int, ...] = (60, 300)  # forecast horizons
    # the published forecast (twin/forecast.py): "hqm_ewa" = the HQM from the nowcast state with
    # EWMA inflows, blended with persistence and the level by EWA, with ACI conformal intervals;
    # "hold_mean" = the model alone holding the mean inflow of the last forecast_inflow_s, no
    # intervals (what recordings made before schema 2 used; their stored config lacks this key);
    # "hqm_ewa_up" = hqm_ewa whose HQM run-forward takes the arrivals the roadside unit on the
    # approach announces (obs.up_eta_*) for the stretch they cover, the EWMA rates beyond (no
    # roadside unit: exactly hqm_ewa)
    forecast_method: str = "hqm_ewa_up"
    forecast_inflow_s: float = 60.0  # hold_mean: the stretch whose mean inflow is held
    b_window_s: float = 600.0  # CAV inflow b for Delta*: mean over this last stretch
    # T from what a roadside unit knows, the free-flow traverse time L/v_free(t) of the obs:
    # T is searched in [T_free_band · L/v, L/v / T_free_band] (inside T_min_s..T_max_s), the
    # band read from each step's obs alone. 0 = off (T_min_s..T_max_s only): what a stored
    # config without this key (recordings made before it) replays as.
    T_free_band: float = 0.85
    # the conformal interval (twin/forecast.py ``score_warm``): a score is kept only for an issue
    # at which the experts had already been scored on forecast_score_warm·H resolved issues, i.e.
    # the section had been non-empty that long and the forecast was a learnt one (not the
    # persistence of a section still filling: on the 9.5-km road those scores, up to z = 142,
    # held the 300-s band at 1,600-2,000 veh over 840-1,320 s). 0 = off (score_from_s only):
    # what a stored config without this key (recordings made before it) replays as.
    forecast_score_warm: float = 1.0

    def __post_init__(self) -> None:
        """One validation for every knob (from code, a TOML file or ``--set``): the type, a
        finite value in its range, and consistency with every step length a twin accepts
        (the history ring must fit at the shortest ``dt_s``). Each problem names its field."""
        errs = []
        for name, allowed in _CHOICES.items():
            if getattr(self, name) not in allowed:
                errs.append(f"{name}: expected one of {list(allowed)}, got {getattr(self, name)!r}")
        for name, (lo, lo_open, hi, hi_open, integer) in _RANGES.items():
            x = getattr(self, name)
            kind = "an integer" if integer else "a number"
            if isinstance(x, bool) or not isinstance(x, int if integer else int | float):
                errs.append(f"{name}: expected {kind}, got {type(x).__name__} {x!r}")
            elif not math.isfinite(x):
                errs.append(f"{name}: expected a finite number, got {x!r}")
            elif (x <= lo if lo_open else x < lo) or (x >= hi if hi_open else x > hi):
                lb, hb = "(" if lo_open else "[", ")" if hi_open else "]"
                errs.append(f"{name}: {x!r} is outside {lb}{lo}, {hi}{hb}")
        if not errs:
            if self.T_min_s > self.T_max_s:
                errs.append("T_min_s: above T_max_s")
            if self.rho_min > self.rho_max:
                errs.append("rho_min: above rho_max")
            if self.F_min_veh_per_h > self.F_max_veh_per_h:
                errs.append("F_min_veh_per_h: above F_max_veh_per_h")
            if self.gamma_min > self.gamma_max:
                errs.append("gamma_min: above gamma_max")
        th = self.theta0
        if not isinstance(th, tuple | list) or len(th) != 4:
            errs.append("theta0: expected (T_s, rho, F_veh_per_h, gamma)")
        elif any(isinstance(x, bool) or not isinstance(x, int | float) for x in th):
            errs.append(f"theta0: expected four numbers, got {list(th)!r}")
        elif not all(math.isfinite(x) and 0 <= x <= 1e6 for x in th):
            errs.append(f"theta0: expected four finite numbers in [0, 1e6], got {list(th)!r}")
        hs = self.horizons_s
        if not isinstance(hs, tuple | list) or len(hs) > 16:
            errs.append("horizons_s: expected at most 16 horizons")
        elif any(isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= 86400 for h in hs):
            errs.append(f"horizons_s: expected whole seconds in [1, 86400], got {list(hs)!r}")
        if not errs:
            need = self.ring_steps(DT_MIN_S)
            if need > MAX_RING:
                errs.append(
                    f"window_s/T_max_s/horizons_s/b_window_s/forecast_inflow_s/alpha/tail: "
                    f"{need} steps of history at dt_s = {DT_MIN_S} s, above {MAX_RING}"
                )
        if errs:
            raise ValueError("invalid trainer config: " + "; ".join(errs))

    def ring_steps(self, dt_s: float) -> int:
        """Steps of history (a power of two) a fast-mode section keeps at step ``dt_s``."""
        H_max = max((max(1, round(h / dt_s)) for h in self.horizons_s), default=0)
        need = (
            self.window_steps(dt_s)
            + max(1, round(self.T_max_s / dt_s))
            + H_max
            + max(1, round(self.b_window_s / dt_s))
            + max(1, round(self.forecast_inflow_s / dt_s))
            + 8
        )
        return 1 << (need - 1).bit_length()

    @staticmethod
    def paper() -> TrainerConfig:
        """The paper's own variant: Algorithm 1 on the full-history J₁ (exact cost) with the
        printed discharge rule read faithfully (rule ``paper``)."""
        return TrainerConfig(objective="J1", rule="paper", mode="exact")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["theta0"] = list(self.theta0)
        d["horizons_s"] = list(self.horizons_s)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TrainerConfig:
        names = {f.name for f in fields(TrainerConfig)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"unknown trainer config keys: {bad}")
        d = dict(d)
        for name in ("theta0", "horizons_s"):
            if name in d and not isinstance(d[name], list | tuple):
                raise ValueError(f"invalid trainer config: {name}: expected a list")
        if "theta0" in d:
            th = d["theta0"]
            ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in th)
            d["theta0"] = tuple(float(x) for x in th) if ok else tuple(th)
        if "horizons_s" in d:
            d["horizons_s"] = tuple(d["horizons_s"])
        return TrainerConfig(**d)

    def with_set(self, assignments: list[str]) -> TrainerConfig:
        """Apply ``key=value`` strings (``hqm replay --set``); values parsed by field type."""
        cur = self.to_dict()
        for a in assignments:
            if "=" not in a:
                raise ValueError(f"--set expects key=value, got {a!r}")
            k, v = a.split("=", 1)
            k = k.strip()
            if k not in cur:
                raise ValueError(f"unknown trainer config key {k!r}")
            old = cur[k]
            try:
                if isinstance(old, list):
                    cur[k] = [type(old[0])(x) for x in v.strip("()[] ").split(",")]
                elif isinstance(old, bool):
                    cur[k] = v.lower() in ("1", "true", "yes")
                elif isinstance(old, int):
                    cur[k] = int(v)
                elif isinstance(old, float):
                    cur[k] = float(v)
                else:
                    cur[k] = v
            except ValueError:
                raise ValueError(f"{k}: cannot parse {v!r} as {type(old).__name__}") from None
        return TrainerConfig.from_dict(cur)

    def window_steps(self, dt_s: float) -> int:
        if self.objective == "J2":
            return max(1, math.ceil(math.log(self.tail) / math.log(self.alpha)))
        return max(1, round(self.window_s / dt_s))


@dataclass
class StepResult:
    theta: Theta
    T_steps: int
    cost: float
    m_hat: float
    n_hat: float
    iterations: int
    evaluations: int
    forecast_total: tuple[float, ...]
    forecast_lo: tuple[float, ...]  # empty for forecast_method "hold_mean"
    forecast_hi: tuple[float, ...]
    verified_total: tuple[float | None, ...]
    b_veh_per_h: float
    shed: int = 0  # the shed level applied to this step (SHED_LEVELS; 0: the full search)


@dataclass(frozen=True)
class HeadwayPrediction:
    """What the learned HQM predicts for candidate platoon headways over the recent window."""

    deltas_s: tuple[float, ...]
    delay_veh_s: tuple[float, ...]  # vehicle-seconds on the section or held before it
    emptied: tuple[bool, ...]  # the section emptied within the drain (the sum is complete)
    vehicles: float  # vehicles that arrived in the window
    window_s: float
    rms_error_veh: float  # the model's RMS error of m̂ + n̂ over the window [veh]


# the ring's columns, in the order of its rows (_kernel.step_search reads them by these rows)
RING_COLS = ("A", "BP", "TOT", "T", "RHO", "F", "P", "D", "DP", "C", "a", "B")


@dataclass
class _Ring:
    """Fixed-size history (grows only in exact mode, which keeps everything): one array of
    ``RING_COLS`` rows, ``cols`` each row by name (a view: a write to either is a write to
    both), so that the compiled step takes the whole ring as one argument."""

    size: int
    cols: dict[str, np.ndarray] = field(default_factory=dict)
    rows: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def __post_init__(self) -> None:
        self._make(np.zeros((len(RING_COLS), self.size)))

    def _make(self, rows: np.ndarray) -> None:
        self.rows = rows
        self.cols = {name: rows[k] for k, name in enumerate(RING_COLS)}

    def __getstate__(self) -> dict[str, Any]:
        return {"size": self.size, "rows": self.rows}

    def __setstate__(self, d: dict[str, Any]) -> None:
        """A copy or a pickle: its columns views of its own rows again (a copied view would
        be an array of its own, which the compiled step never writes)."""
        self.size = d["size"]
        self._make(d["rows"])

    def grow(self, n: int) -> None:
        rows = np.zeros((len(RING_COLS), n))
        rows[:, : self.size] = self.rows
        self._make(rows)
        self.size = n


class Trainer:
    """Online trainer of one section. ``update(a, b, m, n)`` is one step (stateful map)."""

    def __init__(
        self,
        config: TrainerConfig,
        rng: np.random.Generator,
        *,
        l: int,
        dt_s: float = 1.0,
    ) -> None:
        self.cfg = config
        self.rng = rng
        # the generator as the compiled search draws from it (_kernel.rng_handle), made again
        # if ``rng`` is ever replaced
        self._rng_of: np.random.Generator | None = None
        self._rng_h = (0, 0)
        self.l = int(l)
        self.dt_s = float(dt_s)
        self.W = config.window_steps(dt_s)
        self.T_max = max(1, round(config.T_max_s / dt_s))
        self.T_min = max(1, round(config.T_min_s / dt_s))
        self.H = tuple(max(1, round(h / dt_s)) for h in config.horizons_s)
        self.H_max = max(self.H, default=0)
        self.n_fc = max(1, round(config.forecast_inflow_s / dt_s))
        self.n_b = max(1, round(config.b_window_s / dt_s))
        size = config.ring_steps(dt_s)
        if size > MAX_RING:  # e.g. dt_s = 1e-7 s from the wire: never allocate gigabytes
            raise ValueError(
                f"dt_s={dt_s} s needs a history of {size} steps (> {MAX_RING}); "
                "the step is too short for this config"
            )
        self.ring = _Ring(size)
        self.fc_cfg = forecast.ForecastConfig(
            horizons_s=tuple(config.horizons_s),
            dt_s=self.dt_s,
            score_warm=float(config.forecast_score_warm),
        )
        self.fc_state = forecast.new_state(self.fc_cfg)
        n_path = self.fc_cfg.path_steps() if config.forecast_method in EWA_METHODS else self.H_max
        self._fc_out = np.empty(max(1, n_path))
        # the path means (forecast.path_means) in the run-forward's call: each horizon's slice
        # path[H-w-1 : H+w] as (first, count), Python's slice rules; any empty: path_means
        sl = [
            slice(H - w - 1, H + w).indices(len(self._fc_out))
            for H, w in zip(self.fc_cfg.steps(), self.fc_cfg.halfwidths(), strict=True)
        ]
        self._fc_first = np.array([a for a, _, _ in sl], dtype=np.int64)
        self._fc_count = np.array([max(0, b - a) for a, b, _ in sl], dtype=np.int64)
        self._fc_fused = bool(sl) and all(b > a for a, b, _ in sl)
        self._fc_means = np.empty(len(sl))
        self._Hs = np.array(self.H, dtype=np.int64)
        self._ver = np.empty(len(self.H))
        self.t = -1  # internal step index of the last update
        T_s, rho, F, g = config.theta0
        self.T = int(np.clip(round(T_s / dt_s), self.T_min, self.T_max))
        self.rho = float(np.clip(rho, config.rho_min, config.rho_max))
        self.F = float(np.clip(F, config.F_min_veh_per_h, config.F_max_veh_per_h))
        self.gamma = float(np.clip(g, config.gamma_min, config.gamma_max))
        obj = _kernel.OBJ_J1 if config.objective == "J1" else _kernel.OBJ_J2
        rule = rule_code(config.rule)
        self._model: _kernel.Model = (float(self.l), rule, obj, config.alpha)
        self._model_traj: _kernel.Model = (float(self.l), rule, _kernel.OBJ_NONE, 1.0)
        self._out = np.empty((config.candidates + 1, 6))
        c = config
        self._steps = np.array(
            [max(1, round(c.step_T_s / dt_s)), c.step_rho, c.step_F_rel, c.step_gamma], float
        )
        self._lo = np.array([self.T_min, c.rho_min, c.F_min_veh_per_h, c.gamma_min], float)
        self._hi = np.array([self.T_max, c.rho_max, c.F_max_veh_per_h, c.gamma_max], float)
        # the search in one compiled call (_kernel.search): its knobs and buffers
        self._conf = np.array(
            [c.candidates, c.max_iter, c.eps_rel, c.p_perturb, self.dt_s / 3600.0, self.l], float
        )
        # the same knobs at shed levels 1 (one move at most) and 2/3 (θ held: no move)
        self._conf_shed = (self._conf, self._conf.copy(), self._conf.copy())
        self._conf_shed[1][1] = min(1, c.max_iter)
        self._conf_shed[2][1] = 0
        # the J2 weights alpha ** d over the fast window, as a table (_kernel.powers)
        fast_j2 = config.objective == "J2" and config.mode == "fast"
        self._wpow = _powers(config.alpha, self.W) if fast_j2 else _NO_TRAJ
        self._theta_buf = np.empty(4)
        self._hw_key: tuple[float, ...] | None = None  # headway_delays' Δs (a tuple) and buffers
        self._hw: tuple[np.ndarray, np.ndarray, tuple[float, ...]] = (_NO_TRAJ, _NO_TRAJ, ())
        self._best = np.empty(6)
        self._band_of = math.nan  # the nominal_T_s whose band (lo, hi) T's bounds hold now
        self._band = (self.T_min, self.T_max)

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle makes its own handle on its own generator (not the original's)."""
        d = self.__dict__.copy()
        d["_rng_of"] = None
        return d

    # ------------------------------------------------------------------ helpers
    @property
    def theta(self) -> Theta:
        return Theta(self.T * self.dt_s, self.rho, self.F, self.gamma)

    def _i(self, k: int) -> int:
        return k % self.ring.size

    def _state_before(self, s0: int) -> tuple[float, float, float]:
        if s0 <= 0:
            return 0.0, 0.0, 0.0
        c = self.ring.cols
        i = self._i(s0 - 1)
        return float(c["D"][i]), float(c["DP"][i]), float(c["C"][i])

    def _hist(self) -> _kernel.Hist:
        c = self.ring.cols
        return c["A"], c["BP"], c["TOT"]

    def _evaluate(self, Ts, rhos, Fs, gammas, s0: int) -> np.ndarray:
        K = len(Ts)
        out = self._out[:K] if len(self._out) >= K else np.empty((K, 6))
        ths = (
            np.asarray(Ts, dtype=np.int64),
            np.asarray(rhos, dtype=np.float64),
            np.asarray(Fs, dtype=np.float64) * (self.dt_s / 3600.0),
            self.l / np.asarray(gammas, dtype=np.float64),
        )
        _kernel.batch_cost(ths, self._model, self._hist(), s0, self.t, self._state_before(s0), out)
        return out

    def _perturb(self, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """K neighbours of θ from one draw of K×9 uniforms (see :func:`_kernel.perturb`)."""
        u = self.rng.random((K, 9))
        Ts = np.empty(K, dtype=np.int64)
        rhos, Fs, gs = np.empty(K), np.empty(K), np.empty(K)
        theta = np.array([self.T, self.rho, self.F, self.gamma], dtype=np.float64)
        _kernel.perturb(
            u, theta, self._steps, self._lo, self._hi, self.cfg.p_perturb, Ts, rhos, Fs, gs
        )
        return Ts, rhos, Fs, gs

    # ------------------------------------------------------------------ the step
    def _free_band(self, nominal_T_s: float | None) -> None:
        """Bound T's search by the free-flow traverse time L/v_free(t) of the obs
        (``T_free_band``; stateless: the band comes from this step's obs alone)."""
        band = self.cfg.T_free_band
        if band <= 0.0 or nominal_T_s is None or not math.isfinite(nominal_T_s):
            return
        if nominal_T_s <= 0.0:
            return
        if nominal_T_s == self._band_of:  # the section's L/v_free is mostly the same
            lo, hi = self._band
        else:
            nom = nominal_T_s / self.dt_s
            lo = min(max(self.T_min, math.ceil(band * nom)), self.T_max)
            hi = max(min(self.T_max, math.floor(nom / band)), lo)
            self._lo[0], self._hi[0] = lo, hi
            self._band_of, self._band = nominal_T_s, (lo, hi)
        self.T = int(min(max(self.T, lo), hi))

    def update(
        self,
        a: float,
        b: int,
        m: float,
        n: float,
        nominal_T_s: float | None = None,
        up: forecast.Upstream | None = None,
        shed: int = 0,
    ) -> StepResult:
        """Take obs (a(t), b(t), m(t), n(t)); return θ*(t), the nowcast and the forecasts.
        ``nominal_T_s`` = L/v_free(t) of the obs, read only with ``T_free_band`` > 0; ``up`` =
        what the roadside unit on the approach sees at t (if any; only ``hqm_ewa_up`` reads it).
        ``shed``: the overload level asked for (see ``SHED_LEVELS``); the level applied is
        ``StepResult.shed`` (at 2, level 1 on a section that is not quiet). Applying a
        returned level again to the same state gives the same level (replay relies on it)."""
        if shed not in SHED_LEVELS:
            raise ValueError(f"shed={shed!r} is not one of {SHED_LEVELS}")
        cfg = self.cfg
        if b % self.l:
            raise ValueError(f"b={b} is not whole platoons of l={self.l}")
        if nominal_T_s == self._band_of:  # _free_band's common case, written out: the band
            lo, hi = self._band  # of the last L/v_free (only ever set with T_free_band > 0)
            self.T = int(min(max(self.T, lo), hi))
        else:
            self._free_band(nominal_T_s)
        self.t += 1
        t = self.t
        if cfg.mode == "exact" and t >= self.ring.size:
            self.ring.grow(self.ring.size * 2)
        s0 = 0 if cfg.mode == "exact" else max(0, t - self.W + 1)
        if shed == 2 and not self._quiet(t):
            shed = 1
        th = self._theta_buf
        th[0], th[1], th[2], th[3] = self.T, self.rho, self.F, self.gamma
        if self.rng is not self._rng_of:
            self._rng_h, self._rng_of = _kernel.rng_handle(self.rng), self.rng
        # the obs into the ring, the search, θ*(t) and its state into the ring: one call
        moves, evals, b_rate = _kernel.step_search(
            self._rng_h, th, self._conf_shed[min(shed, 2)], self._steps, self._lo, self._hi,
            self._model, self.ring.rows, float(a), b // self.l, float(m + n), s0, t, self._out,
            self._best, self._wpow, self._Hs, self.dt_s, self._ver, self.n_b,
        )  # fmt: skip
        Tf, rho, F, gamma = th.tolist()
        T = int(Tf)
        self.T, self.rho, self.F, self.gamma = T, rho, F, gamma
        cost, _, _, _, mh, nh = self._best.tolist()
        fc, lo, hi = (
            self._forecasts(a, b // self.l, m + n, up) if shed < 4 else self._persist(m + n)
        )
        return StepResult(
            theta_of(T * self.dt_s, rho, F, gamma),
            T,
            cost,
            mh,
            nh,
            moves,
            evals,
            fc,
            lo,
            hi,
            # computed by the search's call (_kernel.cost_and_verified)
            tuple(self._ver.tolist())
            if t >= self.H_max
            else tuple(
                [None if t < H else v for H, v in zip(self.H, self._ver.tolist(), strict=True)]
            ),
            b_rate,  # (_b_rate's, in the same call)
            shed,
        )

    def _quiet(self, t: int) -> bool:
        """Shed level 2 holds θ at step t: θ did not change at the step before (the ring's θ
        at t−1 is the one at t−2; a snapshot keeps both) and t is not a search step."""
        if t < 2 or t % SHED_SEARCH_EVERY == 0:
            return False
        c = self.ring.cols
        i, j = self._i(t - 1), self._i(t - 2)
        return bool(
            c["T"][i] == c["T"][j]
            and c["RHO"][i] == c["RHO"][j]
            and c["F"][i] == c["F"][j]
            and c["P"][i] == c["P"][j]
        )

    # ------------------------------------------------------------------ forecasts
    def _last(self, col: str, n: int) -> tuple[float, int]:
        """What the cumulative column ``col`` gained over the last n steps (fewer at the
        start), and that number of steps: ``gain / steps`` is the mean per step."""
        X, t = self.ring.cols[col], self.t
        n = min(t + 1, n)
        lo = t - n
        return X[self._i(t)] - (X[self._i(lo)] if lo >= 0 else 0.0), n

    def _b_rate(self) -> float:
        platoons, n = self._last("BP", self.n_b)
        return float(platoons * self.l / (n * self.dt_s) * 3600.0)

    def recent_inflow(self) -> float:
        """Mean non-CAV arrivals per step over the last ``forecast_inflow_s`` (0 at the start)."""
        if self.t < 0:
            return 0.0
        arrived, n = self._last("A", self.n_fc)
        return float(arrived / n)

    def _forecasts(
        self, a: float, platoons: int, y: float, up: forecast.Upstream | None = None
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """The published forecast of m+n at t+H per horizon, issued at t (forecast_total) and,
        for ``hqm_ewa``/``hqm_ewa_up``, its 90 % interval (forecast_lo, forecast_hi): see
        twin/forecast.py. Returns (forecast_total, forecast_lo, forecast_hi)."""
        if not self.H:
            return (), (), ()
        if self.cfg.forecast_method == "hold_mean":
            arrived, n = self._last("A", self.n_fc)
            got, _ = self._last("BP", self.n_fc)
            path = self._run_forward(arrived / n, got / n)
            return tuple(float(path[h - 1]) for h in self.H), (), ()
        fs, fcfg = self.fc_state, self.fc_cfg
        forecast.observe_inflow(fs, fcfg, a, platoons)
        rates = forecast.inflow_rates(fs)
        known = None
        if self.cfg.forecast_method == "hqm_ewa_up" and up is not None:
            known = forecast.known_arrivals(up, self.l, self.dt_s, len(self._fc_out))
        if self._fc_fused:  # the run-forward and its path means in one compiled call
            c, t = self.ring.cols, self.t
            i = self._i(t)
            th = (self.T, self.rho, self.F * self.dt_s / 3600.0, self.l / self.gamma)
            state = (float(c["D"][i]), float(c["DP"][i]), float(c["C"][i]))
            ka, kb = known if known is not None else (_NO_TRAJ, _NO_TRAJ)
            _kernel.forecast_means(
                th, self._model_traj, self._hist(), t, (float(rates[0]), float(rates[1])),
                ka, kb, known is not None, state, self._fc_out, self._fc_first,
                self._fc_count, self._fc_means,
            )  # fmt: skip
            means = tuple(self._fc_means.tolist())
        else:
            means = forecast.path_means(fcfg, self._run_forward(*rates, known=known))
        return forecast.step(fs, fcfg, y, means)

    def _persist(self, y: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Shed level 4's forecast: persistence (forecast.persist), nothing learnt. Returns
        (forecast_total, forecast_lo, forecast_hi), as :meth:`_forecasts`."""
        if not self.H:
            return (), (), ()
        if self.cfg.forecast_method == "hold_mean":
            return (float(y),) * len(self.H), (), ()
        return forecast.persist(self.fc_state, self.fc_cfg, y)

    def _run_forward(
        self, a_bar: float, b_bar: float, known: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """m̂+n̂ at t+1 … t+len(out) from the state at t with θ*(t), holding the inflow rates
        (non-CAVs and platoons per step); with ``known`` (cumulative non-CAVs, platoons over
        t+1 … t+E), those arrivals first and the rates beyond."""
        c, t = self.ring.cols, self.t
        out = self._fc_out
        i = self._i(t)
        th = (self.T, self.rho, self.F * self.dt_s / 3600.0, self.l / self.gamma)
        state = (float(c["D"][i]), float(c["DP"][i]), float(c["C"][i]))
        rates = (float(a_bar), float(b_bar))
        if known is None:
            _kernel.forecast(th, self._model_traj, self._hist(), t, rates, state, out)
        else:
            kh = self._hist()
            _kernel.forecast_known(th, self._model_traj, kh, t, rates, *known, state, out)
        return out

    def _verified(self) -> tuple[float | None, ...]:
        """For each horizon H: m̂+n̂ at t as issued at t−H (state and θ of t−H) with the
        inflows that then arrived. None while t < H. Every horizon in one compiled call
        (``_kernel.verified``: ``run_one`` from the ring's state and θ at t−H)."""
        if not self.H:
            return ()
        c, t = self.ring.cols, self.t
        cols = (c["T"], c["RHO"], c["F"], c["P"], c["D"], c["DP"], c["C"])
        _kernel.verified(cols, self._model_traj, self._hist(), t, self._Hs, self.dt_s, self._ver)
        return tuple(None if t < H else v for H, v in zip(self.H, self._ver.tolist(), strict=True))

    def headway_delays(self, deltas_s: np.ndarray, drain_s: float) -> HeadwayPrediction:
        """The learned HQM's predicted delay over the trainer's window under each candidate
        platoon headway (``_kernel.headway_delays``: the window's platoon arrivals re-timed by
        Δ, then a drain of at most ``drain_s``), with θ*(t) from the state before the window."""
        return HeadwayPrediction(*self.headway_values(deltas_s, drain_s))

    def headway_values(
        self, deltas_s: np.ndarray, drain_s: float
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[bool, ...], float, float, float]:
        """:meth:`headway_delays`'s fields in their order, as a tuple (the twin's decision
        hands them to policy.model_choice as they are)."""
        t = self.t
        s0 = max(0, t - self.W + 1)
        dt_s = self.dt_s
        th = (self.T, self.rho, self.F * dt_s / 3600.0, self.l / self.gamma)
        if deltas_s is not self._hw_key:  # the steps, the out buffer: once per tuple of Δs
            self._hw = (
                np.asarray(deltas_s, dtype=np.float64) / dt_s,
                np.empty((len(deltas_s), 2)),
                tuple(float(x) for x in deltas_s),
            )
            self._hw_key = deltas_s if isinstance(deltas_s, tuple) else None
        steps, out, deltas = self._hw
        drain = max(1, round(drain_s / dt_s)) + self.T
        _kernel.headway_delays(
            th, self._model_traj, self._hist(), s0, t, self._state_before(s0), steps, drain, out
        )
        # (the ring's values read as Python floats: the same subtractions as on float64s)
        rows, R = self.ring.rows, self.ring.size
        it = t % R
        if s0 > 0:
            prev = (s0 - 1) % R
            arrived = rows.item(0, it) - rows.item(0, prev)
            platoons = rows.item(1, it) - rows.item(1, prev)
        else:
            arrived, platoons = rows.item(0, it) - 0.0, rows.item(1, it) - 0.0
        vehicles = float(arrived) + self.l * float(platoons)
        # the model's own error on the window: RMS of (m̂ + n̂ − m − n) from the cost
        # (J1: a mean already; J2: the discounted sum over the window's weights)
        cost = float(self._best[0]) if t >= 0 else 0.0
        n = t - s0 + 1
        if self.cfg.objective == "J2":
            a = self.cfg.alpha
            weight = (1.0 - a**n) / (1.0 - a) if a < 1.0 else float(n)
        else:
            weight = 1.0
        rms = math.sqrt(max(0.0, cost) / weight) if weight > 0 else 0.0
        delay, emptied = out.T.tolist()
        return (
            deltas,
            tuple([x * dt_s for x in delay]),
            tuple([x > 0.5 for x in emptied]),
            vehicles,
            n * dt_s,
            rms,
        )

    def exact_cost(self, theta: Theta) -> float:
        """J(t; θ) over the whole history (reference), only valid while nothing wrapped."""
        if self.t >= self.ring.size:
            raise ValueError("history has wrapped; exact cost needs mode='exact'")
        Ts = [theta.T_steps(self.dt_s)]
        return float(self._evaluate(Ts, [theta.rho], [theta.F_veh_per_h], [theta.gamma], 0)[0, 0])


@functools.cache
def _powers(alpha: float, n: int) -> np.ndarray:
    """One table of J2 weights per (alpha, window), shared by the sections (never written)."""
    return _kernel.powers(alpha, n)


def with_theta0(cfg: TrainerConfig, theta: Theta) -> TrainerConfig:
    return replace(cfg, theta0=theta.as_tuple())
