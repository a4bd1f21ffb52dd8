"""Snapshots of a trainer: what goes into a ``state`` message and how it comes back.

Everything a section's future outputs depend on is in a snapshot: θ*(t), the trainer's
start θ (it changes on a re-anchor), its internal step, the section generator's PCG64 state,
the part of the history ring that any later step can still read, and the published
forecast's state (``hqm_ewa``: its inflow and level EWMAs, per horizon the experts' losses,
the rings of issued forecasts and intervals, the ACI levels and the score ring; schema 4 keeps
only the ring's filled part and sorts it again on restore instead of carrying the sorted copy;
:meth:`ForecastState.to_dict`, bit for bit). Nothing else of the trainer is state: every
other attribute is derived from the config, ``l`` and ``dt_s``.

The history window per column is the farthest any future read reaches back (fast mode):

* ``A``, ``BP`` (cumulative arrivals): the cost window (W) or a verified forecast (H_max),
  shifted by the largest traverse time T_max, and the b / forecast inflow means;
* ``TOT`` (observed totals): the cost window W;
* ``D``, ``DP``, ``C`` (the model state): the state before the window (t−W) and at t−H;
* ``T``, ``RHO``, ``F``, ``P`` (θ per step): at t−H for the verified forecasts.

Columns no step ever reads back (``a``, ``B``) are not stored. Exact mode re-simulates all
history, so there the whole history is stored. A restored ring holds zeros outside the window;
no step reads them (the resume tests run across every window edge, byte for byte).

Up to schema 6 all floats cross JSON as Python's repr, which round-trips every double
exactly. Schema 7 (``b64``, what a twin writes) carries each history column, each
``decision_hist`` column and each array of the forecast state as base64 text of its
little-endian float64 bytes (``messages.f8_text``): the same doubles, no text conversion
either way (about a tenth of the encode time, 0.6 of the size of a full state).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
from hqm_twin.twin import forecast
from hqm_twin.twin.b64 import f8_text
from hqm_twin.twin.errors import HqmError
from hqm_twin.twin.messages import f8_array
from hqm_twin.twin.trainer import EWA_METHODS, Trainer, TrainerConfig

STORED = ("A", "BP", "TOT", "D", "DP", "C", "T", "RHO", "F", "P")
MARGIN = 2  # steps kept beyond the farthest read


class SnapshotError(HqmError):
    """A snapshot that cannot be restored here (another config, version or shape)."""


def config_digest(config: dict[str, Any]) -> str:
    """sha256 of a config's canonical JSON (sorted keys, compact)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def windows(tr: Trainer) -> dict[str, int]:
    """How many of the last steps of each stored column a future step can read."""
    reach_state = max(tr.W, tr.H_max) + MARGIN
    reach_cum = max(max(tr.W, tr.H_max) + tr.T_max, tr.n_b, tr.n_fc) + MARGIN
    w = {"A": reach_cum, "BP": reach_cum, "TOT": tr.W + MARGIN}
    w.update({k: reach_state for k in ("D", "DP", "C")})
    w.update({k: tr.H_max + MARGIN for k in ("T", "RHO", "F", "P")})
    return w


def _rng_text(rng: np.random.Generator) -> str:
    st = rng.bit_generator.state
    if st.get("bit_generator") != "PCG64":
        raise SnapshotError(f"cannot snapshot a {st.get('bit_generator')} generator (PCG64 only)")
    s = st["state"]
    return f"{s['state']:x}:{s['inc']:x}:{int(st['has_uint32']):x}:{int(st['uinteger']):x}"


def _rng_from(text: str) -> np.random.Generator:
    try:
        state, inc, has, uint = (int(x, 16) for x in text.split(":"))
    except ValueError:
        raise SnapshotError(
            f"snapshot rng {text[:40]!r}: not state:inc:has_uint32:uinteger"
        ) from None
    bg = np.random.PCG64()
    bg.state = {
        "bit_generator": "PCG64",
        "state": {"state": state, "inc": inc},
        "has_uint32": has,
        "uinteger": uint,
    }
    return np.random.Generator(bg)


def column(x: Any) -> np.ndarray:
    """A history column as a state holds it (a list of floats, or base64 text at schema 7)
    as an array of doubles (read-only for base64 text). Raises MessageError (a ValueError)."""
    if isinstance(x, str):
        return f8_array(x, "column", None)
    return np.asarray(x, dtype=np.float64)


def columns(d: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every column of a state's ``ring`` or ``decision_hist`` (:func:`column`)."""
    return {k: column(v) for k, v in d.items()}


def _window(col: np.ndarray, size: int, t: int, n: int) -> np.ndarray:
    """The last ``n`` steps of a ring column of ``size`` ending at step ``t``, oldest first."""
    lo = (t - n + 1) % size
    if lo + n <= size:
        return col[lo : lo + n]
    return np.concatenate((col[lo:], col[: lo + n - size]))


def trainer_fields(tr: Trainer, *, compact: bool = True, b64: bool = False) -> dict[str, Any]:
    """The trainer's part of a ``state`` message (field name -> value); ``compact``: the
    forecast state as schema 4 writes it (:meth:`ForecastState.to_dict`); ``b64``: every
    array as base64 text, as schema 7 writes it."""
    t = tr.t
    ring: dict[str, Any] = {}
    ewa = tr.cfg.forecast_method in EWA_METHODS
    if t >= 0:
        win = windows(tr)
        for name in STORED:
            col = tr.ring.cols[name]
            n = t + 1 if tr.cfg.mode == "exact" else min(t + 1, win[name], tr.ring.size)
            w = _window(col, tr.ring.size, t, n)
            ring[name] = f8_text(w) if b64 else w.tolist()
    return {
        "theta0": tuple(float(x) for x in tr.cfg.theta0),
        "trainer_t": t,
        "T_steps": int(tr.T),
        "rho": float(tr.rho),
        "F_veh_per_h": float(tr.F),
        "gamma": float(tr.gamma),
        "ring_size": tr.ring.size,
        "ring": ring,
        "rng": _rng_text(tr.rng),
        "forecast": tr.fc_state.to_dict(compact or b64, b64) if ewa else {},
    }


def _forecast_from(tr: Trainer, d: dict[str, Any]) -> forecast.ForecastState:
    """The forecast state a snapshot holds, checked against the shape this trainer's config
    gives it (horizons, experts, score window). Raises :class:`SnapshotError`."""
    fresh = tr.fc_state
    try:
        st = forecast.ForecastState.from_dict(d)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise SnapshotError(f"snapshot forecast state is not one: {e!r}") from None
    if len(st.hs) != len(fresh.hs):
        raise SnapshotError(
            f"snapshot forecast has {len(st.hs)} horizons, this config {len(fresh.hs)}"
        )
    for h, f in zip(st.hs, fresh.hs, strict=True):
        if h.H != f.H:
            raise SnapshotError(f"snapshot forecast horizon of {h.H} steps, this config {f.H}")
        for name in ("L", "EX", "PRED", "LO", "HI", "VALID", "Z", "ZS"):
            got, want = getattr(h, name), getattr(f, name)
            if got.shape != want.shape:
                raise SnapshotError(
                    f"snapshot forecast {name} of shape {got.shape}, this config {want.shape}"
                )
    return st


def restore_trainer(
    cfg: TrainerConfig, s: Any, *, l: int, dt_s: float, check_windows: bool = False
) -> Trainer:
    """A trainer in exactly the state ``s`` (a decoded ``State``) describes. With
    ``check_windows`` (a snapshot of another config), refuse one that holds less history
    than this config reads, and clip θ into this config's bounds."""
    if len(s.theta0) != 4:
        raise SnapshotError("snapshot theta0 must have 4 entries")
    tcfg = TrainerConfig.from_dict({**cfg.to_dict(), "theta0": list(s.theta0)})
    tr = Trainer(tcfg, _rng_from(s.rng), l=l, dt_s=dt_s)
    if check_windows:
        while tcfg.mode == "exact" and tr.ring.size <= s.trainer_t:
            tr.ring.grow(tr.ring.size * 2)
    elif s.ring_size != tr.ring.size:
        if tcfg.mode != "exact" or s.ring_size < tr.ring.size:
            raise SnapshotError(
                f"snapshot ring of {s.ring_size} steps, this trainer keeps {tr.ring.size}"
            )
        tr.ring.grow(s.ring_size)
    t = s.trainer_t
    ring = columns(s.ring)
    tr.t = t
    tr.T, tr.rho, tr.F, tr.gamma = int(s.T_steps), float(s.rho), float(s.F_veh_per_h), s.gamma
    tr.gamma = float(tr.gamma)
    if check_windows:
        tr.T = int(min(max(tr.T, tr.T_min), tr.T_max))
        tr.rho = float(min(max(tr.rho, tcfg.rho_min), tcfg.rho_max))
        tr.F = float(min(max(tr.F, tcfg.F_min_veh_per_h), tcfg.F_max_veh_per_h))
        tr.gamma = float(min(max(tr.gamma, tcfg.gamma_min), tcfg.gamma_max))
        if t >= 0:
            win = windows(tr)
            for name in STORED:
                need = t + 1 if tcfg.mode == "exact" else min(t + 1, win[name])
                have = len(ring.get(name, ()))
                if have < need:
                    raise SnapshotError(
                        f"the snapshot holds {have} steps of {name}; this config reads {need} "
                        "(another mode or a longer window): it cannot start from it"
                    )
    if tcfg.forecast_method in EWA_METHODS and t >= 0:
        fd = getattr(s, "forecast", None) or {}
        if fd:
            try:
                tr.fc_state = _forecast_from(tr, fd)
            except SnapshotError:
                if not check_windows:
                    raise
                # a what-if with other horizons or windows: its forecast starts afresh
        elif not check_windows:
            raise SnapshotError(
                "the snapshot holds no forecast state (made with forecast_method hold_mean "
                "or before snapshots carried it): this config's forecast cannot resume from it"
            )
    if t >= 0:
        missing = [k for k in STORED if k not in ring]
        if missing:
            raise SnapshotError(f"snapshot ring lacks columns {missing}")
        for name in STORED:
            vals = ring[name]
            n = len(vals)
            if n > t + 1 or n > tr.ring.size:
                raise SnapshotError(f"snapshot ring column {name}: {n} steps for t={t}")
            idx = np.arange(t - n + 1, t + 1) % tr.ring.size
            tr.ring.cols[name][idx] = vals
    return tr
