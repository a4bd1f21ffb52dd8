"""The published forecast (twin/forecast.py): a function of the stream up to t, calibrated
intervals on a series of known law, a state that round-trips bit for bit, and recordings made
before it (schema 1, forecast ``hold_mean``) still decoding and replaying as they were."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from core_data import hqm_series
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.verb import twin_config_of, verify
from hqm_twin.twin import forecast as fc
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import Obs, Pred, decode

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"


def _obs_stream(a, b, m, n) -> list[Obs]:
    return [
        Obs(
            run_id="r",
            section="s",
            seq=t,
            t=t,
            dt_s=1.0,
            a=int(a[t]),
            b=int(b[t]),
            m=int(m[t]),
            n=int(n[t]),
            l=10,
            v_free_kmh=100.0,
            L_m=1028.0,
        )
        for t in range(len(a))
    ]


def _preds(obs: list[Obs]) -> list[bytes]:
    core = TwinCore(TwinConfig(seed=3))
    out = []
    for o in obs:
        out += [p for k, p in core.handle("hqm/s/obs", o.encode()) if k.endswith("/pred")]
    return out


def test_forecast_is_a_function_of_the_stream_up_to_t() -> None:
    """Change every observation after t0: nothing published at or before t0 changes (through
    TwinCore, the one loop of live and replay), and what is published after it does."""
    a, b, m, n = hqm_series(1000, seed=11)
    obs = _obs_stream(a, b, m, n)
    base = _preds(obs)
    assert len(base) == len(obs)
    p = decode(base[-1], expected="pred")
    assert isinstance(p, Pred) and p.v == 5  # the model decision (default) writes 5: intervals in
    assert len(p.forecast_lo) == len(p.forecast_hi) == len(p.forecast_total) == 2
    for lo, f, hi in zip(p.forecast_lo, p.forecast_total, p.forecast_hi, strict=True):
        assert 0 <= lo <= f <= hi
    rng = np.random.default_rng(0)
    for t0 in (450, 850):
        alt = list(obs)
        for t in range(t0 + 1, len(obs)):
            alt[t] = _changed(obs[t], rng)
        out = _preds(alt)
        assert out[: t0 + 1] == base[: t0 + 1]
        assert out[t0 + 1 :] != base[t0 + 1 :]


def _changed(o: Obs, rng: np.random.Generator) -> Obs:
    d = {k: v for k, v in o.to_dict().items() if k not in ("type",)}
    d.update(a=int(rng.integers(0, 5)), b=10 * int(rng.integers(0, 2)))
    d.update(m=int(rng.integers(0, 300)), n=10 * int(rng.integers(0, 10)))
    return Obs(**d)


def _run(y: np.ndarray, M: list[np.ndarray], cfg: fc.ForecastConfig):
    st = fc.new_state(cfg)
    out = []
    for k in range(len(y)):
        fc.observe_inflow(st, cfg, 1.0, 0)
        out.append(fc.step(st, cfg, float(y[k]), tuple(float(x[k]) for x in M)))
    return [np.array([o[i] for o in out]) for i in range(3)]


def test_coverage_on_a_series_of_known_law() -> None:
    """y(t) ~ Poisson(λ(t)), λ an AR(1) around a drifting mean, the "model" forecast λ plus
    noise: the 90 % intervals cover 85-95 % of the later observations at both horizons, and the
    point forecast beats persistence."""
    rng = np.random.default_rng(7)
    N, cfg = 7200, fc.ForecastConfig()
    lam = np.empty(N)
    x = 0.0
    for k in range(N):
        x = 0.995 * x + rng.normal(0, 1.0)
        lam[k] = max(5.0, 60 + 40 * k / N + 3 * x)
    y = rng.poisson(lam).astype(float)
    M = [lam + rng.normal(0, 4, N)] * 2
    f, lo, hi = _run(y, M, cfg)
    for k, h in enumerate(cfg.horizons_s):
        t = np.arange(400, N - h)
        t = t[y[t + h] > 0]
        obs = y[t + h]
        cov = np.mean((obs >= lo[t, k]) & (obs <= hi[t, k]))
        assert 0.85 <= cov <= 0.95, (h, cov)
        pers = np.mean(np.abs(y[t] - obs) / obs)
        err = np.mean(np.abs(f[t, k] - obs) / obs)
        assert err < pers, (h, err, pers)


def test_state_round_trips_bit_for_bit() -> None:
    rng = np.random.default_rng(2)
    cfg = fc.ForecastConfig(score_window=500)  # small: the score ring wraps within the test
    y = rng.poisson(40, 1500).astype(float)
    M = [y + rng.normal(0, 3, len(y)), y + rng.normal(0, 6, len(y))]
    st = fc.new_state(cfg)
    for k in range(900):
        fc.observe_inflow(st, cfg, float(k % 3), k % 2)
        fc.step(st, cfg, y[k], (M[0][k], M[1][k]))
    d = st.to_dict()
    assert any(not np.isfinite(h.HI).all() for h in st.hs)  # an inf to carry: fallback bands
    back = fc.ForecastState.from_dict(json.loads(json.dumps(d, allow_nan=False)))
    assert back.to_dict() == d
    for h1, h2 in zip(st.hs, back.hs, strict=True):
        for name in ("L", "EX", "PRED", "LO", "HI", "VALID", "Z", "ZS"):
            x1, x2 = getattr(h1, name), getattr(h2, name)
            assert x1.dtype == x2.dtype and x1.tobytes() == x2.tobytes(), name
    for k in range(900, 1500):  # and both go on identically (the score ring wraps)
        o1 = fc.step(st, cfg, y[k], (M[0][k], M[1][k]))
        o2 = fc.step(back, cfg, y[k], (M[0][k], M[1][k]))
        assert o1 == o2


def test_sorted_scores_give_numpy_quantiles() -> None:
    rng = np.random.default_rng(4)
    cfg = fc.ForecastConfig(score_window=300, horizons_s=(5,))
    st = fc.new_state(cfg)
    hs = st.hs[0]
    for _ in range(1000):
        fc._add_score(hs, cfg.score_window, float(rng.normal()))
        n = min(hs.nz, cfg.score_window)
        for q in (0.0, 0.05, 0.5, 0.95, 1.0):
            k = q * (n - 1)  # what np.partition over the ring gives, as the prototype did
            lo, hi = math.floor(k), min(math.floor(k) + 1, n - 1)
            part = np.partition(hs.Z[:n], (lo, hi))
            assert fc._q(hs.ZS, n, q) == part[lo] + (k - lo) * (part[hi] - part[lo])
            assert abs(fc._q(hs.ZS, n, q) - np.quantile(hs.Z[:n], q)) < 1e-12


def test_old_recording_replays_with_the_old_forecast() -> None:
    """The golden run was made before schema 2: its stored config has no forecast_method, so
    the twin replays it with hold_mean and writes v1 payloads without intervals, byte for
    byte (the full comparison is test_replay's)."""
    rec = open_recording(GOLDEN)
    assert "forecast_method" not in json.loads(rec.metadata["hqm.twin"]["config"])["trainer"]
    assert twin_config_of(rec).trainer.forecast_method == "hold_mean"
    preds = [decode(m.data) for m in rec.messages() if m.kind == "pred"]
    assert preds and all(p.v == 1 and p.forecast_lo == () for p in preds)
    assert verify(GOLDEN).identical
    assert TwinConfig().trainer.forecast_method == "hqm_ewa_up"  # what a new twin publishes
