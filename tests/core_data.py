"""Synthetic series for the core tests and benchmark: HQM-generated, with a queue."""

from __future__ import annotations

import numpy as np
from hqm_twin.twin.hqm import NOMINAL, PAPER_LEARNED, Theta, simulate

TRUE = PAPER_LEARNED  # the paper's learned values
START = NOMINAL.as_tuple()  # the paper's nominal values, the trainer's theta0


def hqm_series(
    n: int,
    seed: int,
    *,
    rule: str = "work_conserving",
    theta: Theta = TRUE,
    a_veh_per_h: float = 3000.0,
    b_veh_per_h: float = 1270.0,
    l: int = 10,
    noise_veh: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, m, n) at 1-s steps: Poisson non-CAVs, Bernoulli platoons of l CAVs, counts from
    the HQM with ``theta`` plus rounded Gaussian noise on m (n stays whole platoons)."""
    rng = np.random.default_rng(seed)
    a = rng.poisson(a_veh_per_h / 3600.0, n).astype(np.float64)
    b = (rng.random(n) < b_veh_per_h / l / 3600.0).astype(np.int64) * l
    mh, nh = simulate(theta, a, b, l=l, rule=rule)
    m = np.maximum(0.0, np.round(mh + rng.normal(0.0, noise_veh, n)))
    return a, b, m, nh
