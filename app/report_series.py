"""What ``hqm report`` and ``hqm report --forecast`` read from a recording and pool over seeds.

:func:`extract_series`: the time series of one recording (observed and predicted totals, the
published forecast with its interval, θ, nominal T, Δ*); :func:`mean_sd`: mean ± sd over seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import Obs, Params, Policy, Pred, decode


def extract_series(mcap: Path) -> dict[str, np.ndarray]:
    """Time series of one recording: observed and predicted totals, θ path, nominal T, Δ*."""

    obs_t, obs_tot, nom_T = [], [], []
    pred_t, pred_hat, pred_tot = [], [], []
    fc: dict[str, list[float]] = {}  # fc_<H>, lo_<H>, hi_<H>: the published forecast at t
    par_t, T, F, g, rho = [], [], [], [], []
    pol_t, dstar = [], []
    for m in open_recording(mcap).messages():
        if m.kind not in ("obs", "pred", "params", "policy"):
            continue
        msg = decode(m.data, expected=m.kind)
        if isinstance(msg, Obs):
            obs_t.append(msg.t)
            obs_tot.append(msg.m + msg.n)
            nom_T.append(msg.nominal_T_s)
        elif isinstance(msg, Pred):
            pred_t.append(msg.t)
            pred_hat.append(msg.m_hat + msg.n_hat)
            pred_tot.append(msg.m + msg.n)
            for k, h in enumerate(msg.forecast_h_s):
                fc.setdefault(f"fc_{h}", []).append(msg.forecast_total[k])
                lo = msg.forecast_lo[k] if msg.forecast_lo else math.nan
                hi = msg.forecast_hi[k] if msg.forecast_hi else math.nan
                fc.setdefault(f"lo_{h}", []).append(lo)
                fc.setdefault(f"hi_{h}", []).append(hi)
        elif isinstance(msg, Params):
            par_t.append(msg.t)
            T.append(msg.T_s)
            F.append(msg.F_veh_per_h)
            g.append(msg.gamma)
            rho.append(msg.rho)
        elif isinstance(msg, Policy):
            pol_t.append(msg.t)
            dstar.append(math.nan if msg.delta_star_s is None else msg.delta_star_s)
    f = np.asarray
    return {
        "obs_t": f(obs_t, dtype=np.int64),
        "obs_total": f(obs_tot, dtype=float),
        "nominal_T_s": f(nom_T, dtype=float),
        "pred_t": f(pred_t, dtype=np.int64),
        "pred_total_hat": f(pred_hat, dtype=float),
        "pred_total": f(pred_tot, dtype=float),
        "params_t": f(par_t, dtype=np.int64),
        "T_s": f(T, dtype=float),
        "F_veh_per_h": f(F, dtype=float),
        "gamma": f(g, dtype=float),
        "rho": f(rho, dtype=float),
        "policy_t": f(pol_t, dtype=np.int64),
        "delta_star_s": f(dstar, dtype=float),
        **{k: f(v, dtype=float) for k, v in fc.items() if len(v) == len(pred_t)},
    }


def mean_sd(xs: Sequence[float | None]) -> dict[str, Any]:
    v = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "sd": None, "min": None, "max": None, "n": 0}
    a = np.asarray(v)
    return {
        "mean": float(a.mean()),
        "sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "min": float(a.min()),
        "max": float(a.max()),
        "n": int(a.size),
    }
