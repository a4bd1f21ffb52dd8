"""The published forecast of the total count m+n at fixed horizons, with a central interval.

Pure numpy, no clock, no RNG: the output at t is a function of the inputs up to t only. The
whole state is one :class:`ForecastState` of arrays and numbers (``to_dict``/``from_dict``
round-trip it bit for bit, so a state snapshot can carry it).

Per horizon H (steps), at every step t the module is given

* ``y(t) = m(t) + n(t)``, the observed total (vehicles);
* ``M_H(t)``, the HQM's own forecast: the twin's model run forward from its nowcast state at t
  with θ*(t), holding the inflow rates this module supplies (:func:`inflow_rates`: EWMAs of
  a(t) and of platoon arrivals b(t)/l with time constant ``tau_inflow_s``), averaged over the
  model path at t+H−w … t+H+w, w = max(30 s, H/5) (the HQM oscillates more than SUMO; the
  path mean damps it). The trainer computes it with ``_kernel.forecast`` out to H_max + w_max.

and returns the point forecast ŷ_H(t) and a central (1−α) interval [lo_H(t), hi_H(t)].

Point forecast — exponentially weighted aggregation (EWA) of a fixed grid of blends:
  three base forecasts  P = y(t) (persistence), M = M_H(t) (HQM), L = EWMA_τL(y)(t) (level),
  experts  e_k = y + u_k (M − y) + v_k (L − y)  for (u_k, v_k) on the simplex grid of step
  ``grid_step`` (u, v ≥ 0, u + v ≤ 1; k = 0 is persistence; 21 experts at 0.2);
  loss  ℓ_k(s) = |e_k(s) − y(s+H)| / y(s+H), known at t = s+H (only then; y > 0 only),
  discounted mean loss  L̄_k(t) = Σ g^{t−s−H} ℓ_k(s) / Σ g^{…},  g = exp(−dt/τ_ewa),
  weights  w_k ∝ exp(−β (L̄_k − min L̄) / min L̄)   (scale-free: relative excess loss),
  ŷ_H(t) = max(0, Σ_k w_k e_k(t)).   Before any loss is known: persistence.

Interval — split-conformal quantiles of past normalised errors with adaptive conformal
inference (ACI, Gibbs & Candès 2021) on each side, made safe for the H-step feedback delay:
  score  z(s) = (y(s+H) − ŷ_H(s)) / sqrt(ŷ_H(s) + 1)  (known at s+H), kept for issues
  s·dt ≥ ``score_from_s`` in a ring of the last ``score_window`` scores (and a sorted copy of
  it, so a quantile is one read: O(log n) search plus one memmove per step, no partition);
  side levels  a_hi, a_lo  start at α/2 and move when the interval issued at s = t−H resolves:
  a_hi ← a_hi + γ (α/2 − 1{y(t) > hi_H(s)}),  a_lo likewise with 1{y(t) < lo_H(s)},
  γ = ``aci_gain`` / H (no clipping of the levels themselves; gain ∝ 1/H keeps the delayed
  loop from oscillating),
  hi_H(t) = ŷ + Q_{1−a_hi}(z) sqrt(ŷ+1),  lo_H(t) = max(0, ŷ + Q_{a_lo}(z) sqrt(ŷ+1)),
  levels clipped to [½, 1] / [0, ½] only when reading the quantile (linear interpolation, as
  ``np.quantile``). With fewer than max(``min_scores``, ``min_scores_per_H``·H) scores: the
  fallback band ŷ (1 ± ``fallback_rel``), not ACI-scored.

Per-step cost: O(K) per horizon for the experts, O(log n) + one shift of the sorted scores;
memory: rings of H issued experts / intervals per horizon and the score rings. Flat in t.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ForecastConfig:
    horizons_s: tuple[int, ...] = (60, 300)
    dt_s: float = 1.0
    tau_inflow_s: float = 900.0  # EWMA of a(t) and platoon arrivals, for the HQM run-forward
    tau_level_s: float = 900.0  # EWMA level of y
    grid_step: float = 0.2  # simplex grid of blend weights (21 experts)
    tau_ewa_s: float = 3600.0  # memory of the experts' losses
    beta: float = 30.0  # sharpness of the expert weights (on relative excess loss)
    alpha: float = 0.1  # 1 − nominal coverage
    aci_gain: float = 0.2  # γ = aci_gain / H
    score_window: int = 7200  # scores kept for the conformal quantiles
    score_from_s: float = 200.0  # scores from issues before this are not kept (road filling)
    min_scores: int = 30
    min_scores_per_H: float = 1.0  # and at least this many horizons' worth of scores
    fallback_rel: float = 0.5

    def steps(self) -> tuple[int, ...]:
        return tuple(max(1, round(h / self.dt_s)) for h in self.horizons_s)

    def halfwidths(self) -> tuple[int, ...]:
        """w per horizon in steps: the HQM path is averaged over t+H−w … t+H+w."""
        return tuple(round(max(30.0, h / 5.0) / self.dt_s) for h in self.horizons_s)

    def path_steps(self) -> int:
        """How far the HQM must be run forward: max over horizons of H + w."""
        return max((H + w for H, w in zip(self.steps(), self.halfwidths(), strict=True)), default=1)


@functools.cache
def grid(step: float) -> np.ndarray:
    """The (u, v) blend weights, row 0 = (0, 0): persistence (read-only)."""
    n = round(1.0 / step)
    g = [(i * step, j * step) for i in range(n + 1) for j in range(n + 1 - i)]
    a = np.array(g, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass
class HorizonState:
    """One horizon's state. Rings of length H are indexed by issue step s % H."""

    H: int
    L: np.ndarray  # (K,) discounted loss sums of the experts
    wsum: float  # the discount's normaliser
    EX: np.ndarray  # (H, K) experts issued at s
    PRED: np.ndarray  # (H,) point issued at s
    LO: np.ndarray  # (H,)
    HI: np.ndarray  # (H,) inf: a fallback band (not ACI-scored)
    VALID: np.ndarray  # (H, 2) bool: issued at all / its score is kept
    a_lo: float
    a_hi: float
    Z: np.ndarray  # (score_window,) ring of scores, in arrival order
    ZS: np.ndarray  # (score_window,) the first min(nz, window) of it, sorted
    nz: int  # scores seen


def _plain(x: Any) -> Any:
    return x.tolist() if isinstance(x, np.ndarray) else x


@dataclass
class ForecastState:
    t: int
    ew_a: float
    ew_b: float  # platoons per step
    ew_w: float
    lev: float
    lev_w: float
    hs: list[HorizonState]

    def to_dict(self) -> dict[str, Any]:
        """Plain Python (lists, floats, ints, bools; inf as a float): JSON-able except inf, and
        :meth:`from_dict` gives back the same arrays bit for bit."""
        d: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "hs"}
        d["hs"] = [{f.name: _plain(getattr(h, f.name)) for f in fields(h)} for h in self.hs]
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ForecastState:
        hs = []
        for hd in d["hs"]:
            kw: dict[str, Any] = {}
            for f in fields(HorizonState):
                x = hd[f.name]
                if f.type == "np.ndarray":
                    kw[f.name] = np.array(x, dtype=bool if f.name == "VALID" else np.float64)
                elif f.type == "int":
                    kw[f.name] = int(x)
                else:
                    kw[f.name] = float(x)
            hs.append(HorizonState(**kw))
        rest = {f.name: d[f.name] for f in fields(ForecastState) if f.name != "hs"}
        return ForecastState(hs=hs, **rest)


def new_state(cfg: ForecastConfig) -> ForecastState:
    K = len(grid(cfg.grid_step))
    hs = []
    for H in cfg.steps():
        hs.append(
            HorizonState(
                H=H,
                L=np.zeros(K),
                wsum=0.0,
                EX=np.zeros((H, K)),
                PRED=np.zeros(H),
                LO=np.zeros(H),
                HI=np.full(H, np.inf),
                VALID=np.zeros((H, 2), dtype=bool),
                a_lo=cfg.alpha / 2,
                a_hi=cfg.alpha / 2,
                Z=np.zeros(cfg.score_window),
                ZS=np.zeros(cfg.score_window),
                nz=0,
            )
        )
    return ForecastState(t=-1, ew_a=0.0, ew_b=0.0, ew_w=0.0, lev=0.0, lev_w=0.0, hs=hs)


def inflow_rates(st: ForecastState) -> tuple[float, float]:
    """(non-CAVs per step, platoons per step) for the HQM run-forward at t."""
    if st.ew_w <= 0:
        return 0.0, 0.0
    return st.ew_a / st.ew_w, st.ew_b / st.ew_w


def observe_inflow(st: ForecastState, cfg: ForecastConfig, a: float, platoons: int) -> None:
    """Fold a(t), b(t)/l into the inflow EWMAs. Call before the model is run forward at t."""
    g = math.exp(-cfg.dt_s / cfg.tau_inflow_s)
    st.ew_a = g * st.ew_a + (1 - g) * a
    st.ew_b = g * st.ew_b + (1 - g) * platoons
    st.ew_w = g * st.ew_w + (1 - g)


def path_means(cfg: ForecastConfig, path: np.ndarray) -> tuple[float, ...]:
    """M_H from the model path (path[k] = m̂+n̂ at t+k+1): the mean over t+H−w … t+H+w."""
    return tuple(
        float(path[H - w - 1 : H + w].mean())
        for H, w in zip(cfg.steps(), cfg.halfwidths(), strict=True)
    )


def _q(zs: np.ndarray, n: int, level: float) -> float:
    """Quantile ``level`` of the sorted zs[:n], linear interpolation (np.quantile's default)."""
    level = min(max(level, 0.0), 1.0)
    k = level * (n - 1)
    lo = math.floor(k)
    hi = min(lo + 1, n - 1)
    return float(zs[lo] + (k - lo) * (zs[hi] - zs[lo]))


def _add_score(hs: HorizonState, window: int, z: float) -> None:
    n = min(hs.nz, window)
    S = hs.ZS
    if hs.nz >= window:  # the ring is full: the oldest score leaves the sorted copy
        old = hs.Z[hs.nz % window]
        i = int(np.searchsorted(S[:n], old))
        S[i : n - 1] = S[i + 1 : n].copy()
        n -= 1
    j = int(np.searchsorted(S[:n], z))
    S[j + 1 : n + 1] = S[j:n].copy()
    S[j] = z
    hs.Z[hs.nz % window] = z
    hs.nz += 1


def step(
    st: ForecastState, cfg: ForecastConfig, y: float, hqm: tuple[float, ...]
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """One step at t = st.t + 1: y(t) and the HQM path means M_H(t) (one per horizon).

    Returns (forecast_total, forecast_lo, forecast_hi), aligned with ``cfg.horizons_s``.
    First resolves everything issued at t − H (losses, scores, ACI), then issues at t.
    """
    st.t += 1
    t = st.t
    g_l = math.exp(-cfg.dt_s / cfg.tau_level_s)
    st.lev = g_l * st.lev + (1 - g_l) * y
    st.lev_w = g_l * st.lev_w + (1 - g_l)
    level = st.lev / st.lev_w
    g_e = math.exp(-cfg.dt_s / cfg.tau_ewa_s)
    W = grid(cfg.grid_step)
    a2 = cfg.alpha / 2
    fc, lo_out, hi_out = [], [], []
    for hs, M in zip(st.hs, hqm, strict=True):
        H, j = hs.H, t % hs.H  # slot j holds what was issued at s = t − H
        if t - H >= 0 and hs.VALID[j, 0]:
            if y > 0:  # expert losses (relative; only where y > 0)
                hs.L = g_e * hs.L + (1 - g_e) * np.abs(hs.EX[j] - y) / y
                hs.wsum = g_e * hs.wsum + (1 - g_e)
            if np.isfinite(hs.HI[j]):  # ACI on the interval that was issued
                gam = cfg.aci_gain / H
                hs.a_hi += gam * (a2 - float(y > hs.HI[j]))
                hs.a_lo += gam * (a2 - float(y < hs.LO[j]))
            if hs.VALID[j, 1]:
                _add_score(hs, cfg.score_window, (y - hs.PRED[j]) / math.sqrt(hs.PRED[j] + 1.0))
        ex = y + W @ np.array([M - y, level - y])
        if hs.wsum > 0:
            Lb = hs.L / hs.wsum
            mn = max(float(Lb.min()), 1e-9)
            w = np.exp(-cfg.beta * (Lb - mn) / mn)
            pred = float(w @ ex / w.sum())
        else:
            pred = y
        pred = max(0.0, pred)
        n = min(hs.nz, cfg.score_window)
        n_min = max(cfg.min_scores, round(cfg.min_scores_per_H * H))
        if n >= n_min:
            sc = math.sqrt(pred + 1.0)
            hi = pred + _q(hs.ZS, n, max(1.0 - hs.a_hi, 0.5)) * sc
            lo = max(0.0, pred + _q(hs.ZS, n, min(hs.a_lo, 0.5)) * sc)
        else:
            hi, lo = pred * (1 + cfg.fallback_rel), pred * (1 - cfg.fallback_rel)
        lo, hi = max(0.0, min(lo, pred)), max(hi, pred)  # the interval holds the point
        hs.EX[j] = ex
        hs.PRED[j] = pred
        hs.LO[j] = lo
        hs.HI[j] = hi if n >= n_min else np.inf
        hs.VALID[j, 0] = True
        hs.VALID[j, 1] = t * cfg.dt_s >= cfg.score_from_s
        fc.append(pred)
        lo_out.append(lo)
        hi_out.append(hi)
    return tuple(fc), tuple(lo_out), tuple(hi_out)
