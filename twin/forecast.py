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
  s·dt ≥ ``score_from_s`` at which the experts had been scored on ≥ ``score_warm``·H resolved
  issues (wsum ≥ 1 − g^(score_warm·H − ½); losses are counted only where y > 0, so the section
  had been non-empty for that many steps and ŷ(s) was a learnt forecast, not the persistence
  of a section still filling), in a ring of the last ``score_window`` scores (and a sorted copy
  of it, so a quantile is one read: O(log n) search plus one memmove per step, no partition);
  side levels  a_hi, a_lo  start at α/2 and move when the interval issued at s = t−H resolves:
  a_hi ← a_hi + γ (α/2 − 1{y(t) > hi_H(s)}),  a_lo likewise with 1{y(t) < lo_H(s)},
  γ = ``aci_gain`` / H (no clipping of the levels themselves; gain ∝ 1/H keeps the delayed
  loop from oscillating),
  hi_H(t) = ŷ + Q_{1−a_hi}(z) sqrt(ŷ+1),  lo_H(t) = max(0, ŷ + Q_{a_lo}(z) sqrt(ŷ+1)),
  levels clipped to [½, 1] / [0, ½] only when reading the quantile (linear interpolation, as
  ``np.quantile``). With fewer than max(``min_scores``, ``min_scores_per_H``·H) scores: the
  fallback band ŷ (1 ± ``fallback_rel``), not ACI-scored.

``hqm_ewa_up`` (the same module, another M_H): the HQM run-forward takes, for the first E
steps, the arrivals a roadside unit on the approach announces at t (:func:`known_arrivals`:
vehicles upstream by distance / own speed, binned; E = the stretch its bins cover, 320 s on
the testbed's shipped 9.5-km road, 45 s on the 1.5-km one), and the EWMA rates only beyond.
Without such obs it is ``hqm_ewa`` exactly.

Per-step cost: O(K) per horizon for the experts, O(log n) + one shift of the sorted scores;
memory: rings of H issued experts / intervals per horizon and the score rings. Flat in t.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from hqm_twin.twin._kernel import njit
from hqm_twin.twin.b64 import f8_text, u1_text
from hqm_twin.twin.messages import f8_array, u1_array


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
    # and only from issues at which the experts had been scored on >= score_warm·H resolved
    # issues (the section non-empty that long: the forecast a learnt one); 0 = off
    score_warm: float = 1.0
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
    """Arrays as lists; an infinite entry (HI of a fallback band) as None, so that the dict is
    strict JSON (no Infinity literal) and still round-trips."""
    if not isinstance(x, np.ndarray):
        return x
    if x.dtype == np.float64 and x.ndim == 1 and not np.isfinite(x).all():
        return [v if math.isfinite(v) else None for v in x.tolist()]
    return x.tolist()


def _array(name: str, x: list[Any]) -> np.ndarray:
    if name == "VALID":
        return np.array(x, dtype=bool)
    if x and not isinstance(x[0], list) and None in x:
        return np.array([np.inf if v is None else v for v in x], dtype=np.float64)
    return np.array(x, dtype=np.float64)


@dataclass
class ForecastState:
    t: int
    ew_a: float
    ew_b: float  # platoons per step
    ew_w: float
    lev: float
    lev_w: float
    hs: list[HorizonState]

    def to_dict(self, compact: bool = False, b64: bool = False) -> dict[str, Any]:
        """Plain Python (lists, floats, ints, bools, None for inf): strict JSON, and
        :meth:`from_dict` gives back the same arrays bit for bit.

        ``compact`` (a state of schema 4): each score ring ``Z`` holds only its filled part
        (the first min(nz, window) entries; ``window`` gives its length) and the sorted copy
        ``ZS`` is left out: :meth:`from_dict` sorts the ring again (the same multiset of
        doubles in ascending order: the copy bit for bit).

        ``b64`` (a state of schema 7, compact too): each array as base64 text of its entries
        in row-major order, little-endian float64 (``VALID``: one byte 0/1 per flag; +inf
        stays +inf), the layout ``messages._check_forecast64`` checks."""
        d: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "hs"}
        hs = []
        if b64:
            for h in self.hs:
                hs.append(
                    {
                        "H": h.H,
                        "L": f8_text(h.L),
                        "wsum": h.wsum,
                        "EX": f8_text(h.EX),
                        "PRED": f8_text(h.PRED),
                        "LO": f8_text(h.LO),
                        "HI": f8_text(h.HI),
                        "VALID": u1_text(h.VALID),
                        "a_lo": h.a_lo,
                        "a_hi": h.a_hi,
                        "Z": f8_text(h.Z[: min(h.nz, h.Z.shape[0])]),
                        "window": int(h.Z.shape[0]),
                        "nz": h.nz,
                    }
                )
            d["hs"] = hs
            return d
        for h in self.hs:
            if not compact:  # every field in order, as schemas before 4 wrote it
                hs.append({f.name: _plain(getattr(h, f.name)) for f in fields(h)})
                continue
            hd: dict[str, Any] = {}
            for f in fields(h):
                if f.name == "Z":
                    hd["Z"] = h.Z[: min(h.nz, h.Z.shape[0])].tolist()
                    hd["window"] = int(h.Z.shape[0])
                elif f.name != "ZS":
                    hd[f.name] = _plain(getattr(h, f.name))
            hs.append(hd)
        d["hs"] = hs
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ForecastState:
        """From :meth:`to_dict`, either form. Raises KeyError, TypeError or ValueError for a
        dict that is not one."""
        hs = []
        for hd in d["hs"]:
            if isinstance(hd.get("L"), str):  # schema 7: base64
                hs.append(_horizon_b64(hd))
                continue
            kw: dict[str, Any] = {}
            for f in fields(HorizonState):
                if f.name in ("Z", "ZS"):
                    continue
                x = hd[f.name]
                if f.type == "np.ndarray":
                    kw[f.name] = _array(f.name, x)
                elif f.type == "int":
                    kw[f.name] = int(x)
                else:
                    kw[f.name] = float(x)
            if "ZS" in hd:
                kw["Z"], kw["ZS"] = _array("Z", hd["Z"]), _array("ZS", hd["ZS"])
            else:  # compact: the filled part of the ring; the sorted copy is derived
                window, filled = int(hd["window"]), _array("Z", hd["Z"])
                n = min(kw["nz"], window)
                if not 0 < window <= 1 << 22 or filled.shape != (n,):
                    raise ValueError(f"score ring of {filled.shape} for nz={kw['nz']}, {window}")
                if not np.isfinite(filled).all():
                    raise ValueError("score ring holds a value that is not finite")
                kw["Z"], kw["ZS"] = np.zeros(window), np.zeros(window)
                kw["Z"][:n] = filled
                kw["ZS"][:n] = np.sort(filled, kind="stable")
            hs.append(HorizonState(**kw))
        rest = {f.name: d[f.name] for f in fields(ForecastState) if f.name != "hs"}
        return ForecastState(hs=hs, **rest)


def _horizon_b64(hd: dict[str, Any]) -> HorizonState:
    """One horizon of a schema-7 forecast state (base64 arrays), each array a fresh writable
    copy. Raises ValueError (a MessageError) for one that does not hold together."""
    H, nz, window = int(hd["H"]), int(hd["nz"]), int(hd["window"])
    L = f8_array(hd["L"], "L", None, max_n=1 << 12).copy()
    K = L.shape[0]
    n = min(nz, window)
    if not 0 < window <= 1 << 22:
        raise ValueError(f"score ring of {window} entries")
    filled = f8_array(hd["Z"], "Z", None, n=n)
    Z, ZS = np.zeros(window), np.zeros(window)
    Z[:n] = filled
    ZS[:n] = np.sort(filled, kind="stable")
    return HorizonState(
        H=H,
        L=L,
        wsum=float(hd["wsum"]),
        EX=f8_array(hd["EX"], "EX", None, n=H * K).reshape(H, K).copy(),
        PRED=f8_array(hd["PRED"], "PRED", None, n=H).copy(),
        LO=f8_array(hd["LO"], "LO", None, n=H).copy(),
        HI=f8_array(hd["HI"], "HI", None, n=H, allow_inf=True).copy(),
        VALID=u1_array(hd["VALID"], "VALID", None, n=2 * H).reshape(H, 2).copy(),
        a_lo=float(hd["a_lo"]),
        a_hi=float(hd["a_hi"]),
        Z=Z,
        ZS=ZS,
        nz=nz,
    )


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


@dataclass(frozen=True)
class Upstream:
    """What a roadside unit on the approach sees at the end of step t (obs.up_eta_*): the
    non-CAVs ``a`` and CAVs ``b`` (vehicles) whose distance to the section entrance / own speed
    lies in [k·bin_s, (k+1)·bin_s), k = 0 … len(a)−1."""

    bin_s: float
    a: tuple[int, ...]
    b: tuple[int, ...]


def known_arrivals(up: Upstream, l: int, dt_s: float, n_max: int) -> tuple[np.ndarray, np.ndarray]:
    """The arrivals the roadside unit announces, cumulative per step: ``(A, P)`` with A[j] the
    non-CAVs and P[j] the platoons (CAVs / l, fractional) expected over t+1 … t+j+1, for
    j < E = min(n_max, ⌊len·bin_s / dt_s⌋) — the stretch the bins cover. Each bin's count is
    spread evenly over its time (linear cumulative between the bin edges). A function of
    what is seen at t only. Computed by :func:`_known` (numpy's cumsum and interp, the same
    operations: :func:`known_arrivals_np` is the numpy form)."""
    k = len(up.a)
    E = min(int(n_max), math.floor(k * up.bin_s / dt_s + 1e-9))
    if E <= 0:
        return np.zeros(0), np.zeros(0)
    A, P = np.empty(E), np.empty(E)
    a = np.array(up.a, dtype=np.float64)
    b = np.array(up.b, dtype=np.float64)
    if (
        a.shape != (k,)
        or b.shape != (k,)
        or not _known(a, b, float(up.bin_s), float(l), float(dt_s), A, P)
    ):
        return known_arrivals_np(up, l, dt_s, n_max)
    return A, P


def known_arrivals_np(
    up: Upstream, l: int, dt_s: float, n_max: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`known_arrivals` in numpy (the reference its kernel is tested against)."""
    k = len(up.a)
    E = min(int(n_max), math.floor(k * up.bin_s / dt_s + 1e-9))
    if E <= 0:
        return np.zeros(0), np.zeros(0)
    edges = np.arange(k + 1, dtype=np.float64) * up.bin_s
    ca = np.concatenate(([0.0], np.cumsum(np.asarray(up.a, dtype=np.float64))))
    cb = np.concatenate(([0.0], np.cumsum(np.asarray(up.b, dtype=np.float64)))) / float(l)
    ts = np.arange(1, E + 1, dtype=np.float64) * dt_s
    return np.interp(ts, edges, ca), np.interp(ts, edges, cb)


@njit(cache=True, nogil=True)
def _interp_at(x: float, xp: np.ndarray, fp: np.ndarray, j: int) -> float:
    """np.interp's value at x given j, the last index with xp[j] <= x (-1 below xp[0],
    len(xp) above xp[-1]): its branches and its formula, in its order."""
    n = xp.shape[0]
    if j == -1:
        return fp[0]
    if j == n:
        return fp[n - 1]
    if j == n - 1:
        return fp[j]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    r = slope * (x - xp[j]) + fp[j]
    if r != r:
        r = slope * (x - xp[j + 1]) + fp[j + 1]
        if r != r and fp[j] == fp[j + 1]:
            r = fp[j]
    return r


@njit(cache=True, nogil=True)
def _known(
    a: np.ndarray, b: np.ndarray, bin_s: float, l: float, dt_s: float, A: np.ndarray, P: np.ndarray
) -> bool:
    """:func:`known_arrivals_np` into A, P (length E): the bin edges i·bin_s, the cumulative
    counts (a running sum, as np.cumsum; the platoons' divided by l), linear interpolation at
    j·dt_s, j = 1 … E. False (A, P not filled) if the edges are not strictly increasing."""
    k = a.shape[0]
    xp = np.empty(k + 1)
    ca, cb = np.empty(k + 1), np.empty(k + 1)
    for i in range(k + 1):
        xp[i] = float(i) * bin_s
    ca[0], cb[0] = 0.0, 0.0
    sa, sb = 0.0, 0.0
    for i in range(k):
        sa = a[i] if i == 0 else sa + a[i]
        sb = b[i] if i == 0 else sb + b[i]
        ca[i + 1], cb[i + 1] = sa, sb
    for i in range(k + 1):
        cb[i] = cb[i] / l
    for i in range(k):
        if not xp[i] < xp[i + 1]:
            return False
    j = -1
    for e in range(A.shape[0]):
        x = float(e + 1) * dt_s
        if x > xp[k]:
            jj = k + 1
        elif x < xp[0]:
            jj = -1
        else:  # the last edge at or below x (x grows with e)
            while j + 1 <= k and xp[j + 1] <= x:
                j += 1
            jj = j
        A[e] = _interp_at(x, xp, ca, jj)
        P[e] = _interp_at(x, xp, cb, jj)
    return True


def path_means(cfg: ForecastConfig, path: np.ndarray) -> tuple[float, ...]:
    """M_H from the model path (path[k] = m̂+n̂ at t+k+1): the mean over t+H−w … t+H+w."""
    return tuple(
        float(path[H - w - 1 : H + w].mean())
        for H, w in zip(cfg.steps(), cfg.halfwidths(), strict=True)
    )


@njit(cache=True, nogil=True)
def _q(zs: np.ndarray, n: int, level: float) -> float:
    """Quantile ``level`` of the sorted zs[:n], linear interpolation (np.quantile's default)."""
    level = min(max(level, 0.0), 1.0)
    k = level * (n - 1)
    lo = math.floor(k)
    hi = min(lo + 1, n - 1)
    return zs[lo] + (k - lo) * (zs[hi] - zs[lo])


@njit(cache=True, nogil=True)
def _sorted_add(Z: np.ndarray, ZS: np.ndarray, nz: int, z: float) -> int:
    """Put score z into the ring Z (oldest out once full) and into its sorted copy ZS[:n]:
    a binary search and one shift each way. Returns the new count of scores seen."""
    window = Z.shape[0]
    n = min(nz, window)
    if nz >= window:  # the ring is full: the oldest score leaves the sorted copy
        i = np.searchsorted(ZS[:n], Z[nz % window])
        for k in range(i, n - 1):
            ZS[k] = ZS[k + 1]
        n -= 1
    j = np.searchsorted(ZS[:n], z)
    for k in range(n, j, -1):
        ZS[k] = ZS[k - 1]
    ZS[j] = z
    Z[nz % window] = z
    return nz + 1


def _add_score(hs: HorizonState, window: int, z: float) -> None:
    assert hs.Z.shape[0] == window
    hs.nz = _sorted_add(hs.Z, hs.ZS, hs.nz, z)


@njit(cache=True, nogil=True)
def _horizon_step(
    t: int,
    y: float,
    M: float,
    level: float,
    W: np.ndarray,
    par: np.ndarray,
    L: np.ndarray,
    EX: np.ndarray,
    PRED: np.ndarray,
    LO: np.ndarray,
    HI: np.ndarray,
    VALID: np.ndarray,
    Z: np.ndarray,
    ZS: np.ndarray,
    sc: np.ndarray,
) -> tuple[float, float, float, int]:
    """One horizon's step (see the module docstring). ``par``: g_e, beta, alpha, aci_gain,
    score_from_s, dt_s, n_min, fallback_rel, w_warm (the loss normaliser wsum an issue's score
    needs to be kept: 1 − g_e^(score_warm·H − ½), 0 when off); ``sc`` (in/out): wsum, a_lo,
    a_hi, nz. Returns (forecast, lo, hi, nz)."""
    g_e, beta, alpha, aci_gain = par[0], par[1], par[2], par[3]
    score_from_s, dt_s, n_min, fallback_rel = par[4], par[5], int(par[6]), par[7]
    w_warm = par[8]
    wsum, a_lo, a_hi, nz = sc[0], sc[1], sc[2], int(sc[3])
    H = PRED.shape[0]
    K = W.shape[0]
    j = t % H  # slot j holds what was issued at s = t − H
    a2 = alpha / 2
    if t - H >= 0 and VALID[j, 0]:
        if y > 0:  # expert losses (relative; only where y > 0)
            for k in range(K):
                L[k] = g_e * L[k] + (1 - g_e) * abs(EX[j, k] - y) / y
            wsum = g_e * wsum + (1 - g_e)
        if math.isfinite(HI[j]):  # ACI on the interval that was issued
            gam = aci_gain / H
            a_hi += gam * (a2 - (1.0 if y > HI[j] else 0.0))
            a_lo += gam * (a2 - (1.0 if y < LO[j] else 0.0))
        if VALID[j, 1]:
            nz = _sorted_add(Z, ZS, nz, (y - PRED[j]) / math.sqrt(PRED[j] + 1.0))
    for k in range(K):  # issue at t: the experts into slot j
        EX[j, k] = y + W[k, 0] * (M - y) + W[k, 1] * (level - y)
    if wsum > 0:
        mn = L[0]
        for k in range(1, K):
            mn = min(mn, L[k])
        mn = max(mn / wsum, 1e-9)
        num, den = 0.0, 0.0
        for k in range(K):
            w = math.exp(-beta * (L[k] / wsum - mn) / mn)
            num += w * EX[j, k]
            den += w
        pred = num / den
    else:
        pred = y
    pred = max(0.0, pred)
    n = min(nz, Z.shape[0])
    if n >= n_min:
        s = math.sqrt(pred + 1.0)
        hi = pred + _q(ZS, n, max(1.0 - a_hi, 0.5)) * s
        lo = max(0.0, pred + _q(ZS, n, min(a_lo, 0.5)) * s)
    else:
        hi, lo = pred * (1 + fallback_rel), pred * (1 - fallback_rel)
    lo, hi = max(0.0, min(lo, pred)), max(hi, pred)  # the interval holds the point
    PRED[j] = pred
    LO[j] = lo
    HI[j] = hi if n >= n_min else np.inf
    VALID[j, 0] = True
    VALID[j, 1] = t * dt_s >= score_from_s and wsum >= w_warm
    sc[0], sc[1], sc[2], sc[3] = wsum, a_lo, a_hi, nz
    return pred, lo, hi, nz


@njit(cache=True, nogil=True)
def _step_all(
    t: int,
    y: float,
    Ms: np.ndarray,
    level: float,
    W: np.ndarray,
    pars: np.ndarray,
    off: np.ndarray,
    L2: np.ndarray,
    EXf: np.ndarray,
    PREDf: np.ndarray,
    LOf: np.ndarray,
    HIf: np.ndarray,
    VALIDf: np.ndarray,
    Z2: np.ndarray,
    ZS2: np.ndarray,
    scs: np.ndarray,
    res: np.ndarray,
) -> None:
    """:func:`_horizon_step` for every horizon h in one call, on the packed arrays of
    :class:`_Packed` (horizon h: row h of L2, Z2, ZS2; rows off[h]:off[h+1] of the others),
    ``pars[h]`` its ``par``, ``scs[h]`` its ``sc``; res[:, h] = (forecast, lo, hi) (one row
    per output: its ``tolist`` is the three tuples' values)."""
    for h in range(Ms.shape[0]):
        a, b = off[h], off[h + 1]
        pred, lo, hi, _ = _horizon_step(
            t, y, Ms[h], level, W, pars[h], L2[h], EXf[a:b], PREDf[a:b], LOf[a:b], HIf[a:b],
            VALIDf[a:b], Z2[h], ZS2[h], scs[h],
        )  # fmt: skip
        res[0, h], res[1, h], res[2, h] = pred, lo, hi


@njit(cache=True, nogil=True)
def _persist_all(
    t: int,
    y: float,
    fallback_rel: float,
    Hn: np.ndarray,
    off: np.ndarray,
    PREDf: np.ndarray,
    LOf: np.ndarray,
    HIf: np.ndarray,
    VALIDf: np.ndarray,
    res: np.ndarray,
) -> None:
    """:func:`persist`'s loop over the horizons in one call, on the packed rings of
    :class:`_Packed` (horizon h: ``Hn[h]`` steps, rows off[h]:off[h+1]); res[:, h] = (y, lo,
    hi) (one row per output: its ``tolist`` is the three tuples' values).
    Python's ``max``/``min`` written out as they choose (the first argument unless the second
    is strictly beyond it), so every value is persist's, bit for bit."""
    for h in range(Hn.shape[0]):
        H, a = Hn[h], off[h]
        j, i = a + t % H, a + (t - 1) % H
        if math.isfinite(HIf[i]):
            x = y - (PREDf[i] - LOf[i])
            lo = x if x > 0.0 else 0.0
            hi = y + (HIf[i] - PREDf[i])
            HIf[j] = hi
        else:
            lo, hi = y * (1 - fallback_rel), y * (1 + fallback_rel)
            HIf[j] = np.inf
        m = y if y < lo else lo
        lo = m if m > 0.0 else 0.0
        hi = y if y > hi else hi
        PREDf[j], LOf[j] = y, lo
        VALIDf[j, 0] = False
        VALIDf[j, 1] = False
        res[0, h], res[1, h], res[2, h] = y, lo, hi


def _no_pack() -> None:
    return None


class _Packed:
    """What :func:`step` hands :func:`_step_all` for one state, built once per state: every
    horizon's arrays packed into one array per field (rows of L, Z, ZS; the rings EX, PRED,
    LO, HI, VALID one after the other), and the HorizonStates' fields rebound to views of
    them (the same values: their dicts and every read of them unchanged), so the compiled
    call takes a dozen arrays, not tuples of them. Not copied with the state (a deep copy's
    arrays are its own: it packs again)."""

    def __init__(self, st: ForecastState, cfg: ForecastConfig) -> None:
        hs = st.hs
        self.cfg = cfg
        self.W = grid(cfg.grid_step)
        self.g_l = math.exp(-cfg.dt_s / cfg.tau_level_s)
        K = self.W.shape[0]
        Hs = [h.PRED.shape[0] for h in hs]
        win = hs[0].Z.shape[0] if hs else 0
        f8, ok = np.dtype(np.float64), bool(hs)
        for h, H in zip(hs, Hs, strict=True):
            ok = ok and all(x.dtype == f8 for x in (h.L, h.EX, h.PRED, h.LO, h.HI, h.Z, h.ZS))
            ok = ok and h.VALID.dtype == np.bool_ and h.L.shape == (K,)
            ok = ok and h.EX.shape == (H, K) and h.LO.shape == h.HI.shape == (H,)
            ok = ok and h.VALID.shape == (H, 2) and h.Z.shape == h.ZS.shape == (win,)
        self.ok = ok
        self.hs = tuple(hs)
        self.pars = np.array([_params(cfg, h.H) for h in hs])
        self.Hn = np.array([h.H for h in hs], dtype=np.int64)  # (persist's ring steps)
        # persist in one call (_persist_all) when each ring is as long as its horizon
        self.persist_ok = all(h.H == H > 0 for h, H in zip(hs, Hs, strict=True))
        self.Ms = np.empty(len(hs))
        self.scs = np.empty((len(hs), 4))
        self.res = np.empty((3, len(hs)))  # (forecast, lo, hi) of each horizon, by rows
        if not ok:  # a state of other shapes (from a dict): per horizon (step_each)
            return
        nh, n = len(hs), sum(Hs)
        self.off = np.concatenate(([0], np.cumsum(Hs))).astype(np.int64)
        self.bufs = (
            np.empty((nh, K)), np.empty((n, K)), np.empty(n), np.empty(n), np.empty(n),
            np.empty((n, 2), dtype=np.bool_), np.empty((nh, win)), np.empty((nh, win)),
        )  # fmt: skip
        L2, EXf, PREDf, LOf, HIf, VALIDf, Z2, ZS2 = self.bufs
        for i, h in enumerate(hs):
            a, b = int(self.off[i]), int(self.off[i + 1])
            L2[i], EXf[a:b], PREDf[a:b], LOf[a:b], HIf[a:b] = h.L, h.EX, h.PRED, h.LO, h.HI
            VALIDf[a:b], Z2[i], ZS2[i] = h.VALID, h.Z, h.ZS
            h.L, h.EX, h.PRED, h.LO, h.HI = L2[i], EXf[a:b], PREDf[a:b], LOf[a:b], HIf[a:b]
            h.VALID, h.Z, h.ZS = VALIDf[a:b], Z2[i], ZS2[i]
        self.views = tuple((h.L, h.EX, h.Z) for h in hs)
        self.persist_bufs = self.bufs[2:6]  # PREDf, LOf, HIf, VALIDf (_persist_all's)

    def valid(self, st: ForecastState, cfg: ForecastConfig) -> bool:
        hs = st.hs
        if (self.cfg is not cfg and self.cfg != cfg) or len(self.hs) != len(hs):
            return False
        for i, h in enumerate(hs):
            if h is not self.hs[i]:
                return False
            if self.ok:
                v = self.views[i]
                if h.L is not v[0] or h.EX is not v[1] or h.Z is not v[2]:
                    return False
        return True

    def __reduce__(self) -> tuple[Any, tuple[()]]:
        return _no_pack, ()


def _packed(st: ForecastState, cfg: ForecastConfig) -> _Packed:
    pk: _Packed | None = st.__dict__.get("_pk")
    if pk is None or not pk.valid(st, cfg):
        pk = st.__dict__["_pk"] = _Packed(st, cfg)
    return pk


def step(
    st: ForecastState, cfg: ForecastConfig, y: float, hqm: tuple[float, ...]
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """One step at t = st.t + 1: y(t) and the HQM path means M_H(t) (one per horizon).

    Returns (forecast_total, forecast_lo, forecast_hi), aligned with ``cfg.horizons_s``.
    First resolves everything issued at t − H (losses, scores, ACI), then issues at t.
    Every horizon's step (:func:`_horizon_step`) in one compiled call (:func:`_step_all`).
    """
    hs = st.hs
    if len(hqm) != len(hs):
        raise ValueError(f"{len(hqm)} HQM means for {len(hs)} horizons")
    st.t += 1
    t = st.t
    pk = _packed(st, cfg)
    g_l = pk.g_l
    st.lev = g_l * st.lev + (1 - g_l) * y
    st.lev_w = g_l * st.lev_w + (1 - g_l)
    level = st.lev / st.lev_w
    if not hs:
        return (), (), ()
    sc, Ms = pk.scs, pk.Ms
    for i, h in enumerate(hs):
        sc[i, 0], sc[i, 1], sc[i, 2], sc[i, 3] = h.wsum, h.a_lo, h.a_hi, h.nz
        Ms[i] = hqm[i]
    if pk.ok:
        _step_all(t, float(y), Ms, level, pk.W, pk.pars, pk.off, *pk.bufs, sc, pk.res)
    else:
        for i, h in enumerate(hs):
            p, lo, hi, _ = _horizon_step(
                t, float(y), Ms[i], level, pk.W, pk.pars[i], h.L, h.EX, h.PRED, h.LO, h.HI,
                h.VALID, h.Z, h.ZS, sc[i],
            )  # fmt: skip
            pk.res[0, i], pk.res[1, i], pk.res[2, i] = p, lo, hi
    # (the rows read once as Python floats: float(sc[i, k]) each)
    for h, (wsum, a_lo, a_hi, nz) in zip(hs, sc.tolist(), strict=True):
        h.wsum, h.a_lo, h.a_hi = wsum, a_lo, a_hi
        h.nz = int(nz)
    fc, lo, hi = pk.res.tolist()
    return tuple(fc), tuple(lo), tuple(hi)


def persist(st: ForecastState, cfg: ForecastConfig, y: float) -> tuple[tuple[float, ...], ...]:
    """Shed level 4's forecast at t = st.t + 1: persistence ŷ(t+H) = y(t), with the interval
    widths of each horizon's last issued band (its fallback band y (1 ± ``fallback_rel``) if
    that one was a fallback). Nothing is learnt: no loss, score, ACI or level update, and what
    it issues is marked never to be scored (VALID false), so the state the full step learns
    from holds only full steps. Returns (forecast_total, forecast_lo, forecast_hi)."""
    st.t += 1
    t = st.t
    y = max(0.0, float(y))
    pk = _packed(st, cfg) if st.hs else None
    if pk is not None and pk.ok and pk.persist_ok:
        _persist_all(t, y, cfg.fallback_rel, pk.Hn, pk.off, *pk.persist_bufs, pk.res)
        _, lo, hi = pk.res.tolist()
        return (y,) * len(lo), tuple(lo), tuple(hi)
    fc, lo_out, hi_out = [], [], []
    for hs in st.hs:
        j, i = t % hs.H, (t - 1) % hs.H  # i: the last one issued (full or persistence)
        if math.isfinite(hs.HI[i]):
            lo = max(0.0, y - (float(hs.PRED[i]) - float(hs.LO[i])))
            hi = y + (float(hs.HI[i]) - float(hs.PRED[i]))
            hs.HI[j] = hi
        else:
            lo, hi = y * (1 - cfg.fallback_rel), y * (1 + cfg.fallback_rel)
            hs.HI[j] = np.inf
        lo, hi = max(0.0, min(lo, y)), max(hi, y)
        hs.PRED[j], hs.LO[j] = y, lo
        hs.VALID[j, 0] = hs.VALID[j, 1] = False
        fc.append(y)
        lo_out.append(lo)
        hi_out.append(hi)
    return tuple(fc), tuple(lo_out), tuple(hi_out)


@functools.cache
def _params(cfg: ForecastConfig, H: int) -> np.ndarray:
    n_min = max(cfg.min_scores, round(cfg.min_scores_per_H * H))
    g_e = math.exp(-cfg.dt_s / cfg.tau_ewa_s)
    # wsum after n losses is 1 − g_e^n (up to rounding, far below the half step's margin)
    n_warm = cfg.score_warm * H - 0.5
    w_warm = 1.0 - g_e**n_warm if n_warm > 0 else 0.0
    p = np.array(
        [
            g_e, cfg.beta, cfg.alpha, cfg.aci_gain,
            cfg.score_from_s, cfg.dt_s, float(n_min), cfg.fallback_rel, w_warm,
        ]
    )  # fmt: skip
    p.flags.writeable = False
    return p
