"""The published forecast (twin/forecast.py): a function of the stream up to t, calibrated
intervals on a series of known law, a state that round-trips bit for bit, and recordings made
before it (schema 1, forecast ``hold_mean``) still decoding and replaying as they were."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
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


def _filling(seed: int = 5, empty: int = 335, N: int = 2400):
    """A section empty for the first ``empty`` steps (the 9.5-km road filling), then filled
    over 60 s to ~80 vehicles, Poisson around an AR(1) level; the "model" the current rate
    plus noise (0 while nothing has arrived)."""
    rng = np.random.default_rng(seed)
    lam = np.zeros(N)
    x = 0.0
    for k in range(empty, N):
        x = 0.99 * x + rng.normal(0, 1.0)
        lam[k] = max(1.0, 80 * min(1.0, (k - empty + 1) / 60) + 3 * x)
    y = rng.poisson(lam).astype(float)
    y[:empty] = 0.0
    M = lam + rng.normal(0, 4, N) * (lam > 0)
    return y, [M, M]


# sha256 of the (forecast, lo, hi) float64 bits of ForecastConfig() on _filling(), by the build
# before score_warm (main at 9f28922, where ForecastConfig() kept scores from score_from_s on)
_FILLING_OLD_SHA = "4f0b56719a709f474f84a2c0cf70446bc346d388aa7ffb70db10258afeb7391b"


def test_scores_of_a_filling_section_are_not_kept() -> None:
    """While the section fills, ŷ(s) is persistence of (nearly) nothing and y(s+H) the full
    section: z ≈ y/1. score_warm (default 1: the experts scored on ≥ H resolved issues, i.e.
    the section non-empty for H) keeps none of those scores, and the 300-s band in the
    minutes after it turns conformal stays below 150 veh (~80 inside); score_warm = 0 (a
    stored config without the knob) keeps them and its band is ~10 times wider (median ~880
    veh) — the bytes the build before the knob published."""
    y, M = _filling()
    new, old = fc.ForecastConfig(), fc.ForecastConfig(score_warm=0.0)
    assert new.score_warm == 1.0
    _, lo1, hi1 = _run(y, M, new)
    f0, lo0, hi0 = _run(y, M, old)
    raw = b"".join(np.ascontiguousarray(a).tobytes() for a in (f0, lo0, hi0))
    assert hashlib.sha256(raw).hexdigest() == _FILLING_OLD_SHA  # the old bytes, unchanged
    k = 1  # H = 300
    t = np.arange(1000, 1800)  # the band conformal (≥ 300 scores) in both
    w1, w0 = (hi1 - lo1)[t, k], (hi0 - lo0)[t, k]
    assert w1.max() <= 150, w1.max()  # ~80 vehicles inside: Poisson sd ~9, the AR level ±10
    assert np.median(w0) >= 5 * np.median(w1), (np.median(w0), np.median(w1))  # old: ~880
    # the warm rule's first kept issue: H losses known, i.e. H steps with y > 0 at t ≥ H
    st = fc.new_state(new)
    for j in range(700):
        fc.observe_inflow(st, new, 1.0, 0)
        fc.step(st, new, float(y[j]), (float(M[0][j]), float(M[1][j])))
    hs = st.hs[1]
    assert hs.nz == 0  # issues from 635 on resolve from 935 on
    kept = [s for s in range(400, 700) if hs.VALID[s % 300, 1]]
    n_loss = np.cumsum((np.arange(len(y)) >= 300) & (y > 0))
    assert kept and min(kept) == int(np.argmax(n_loss >= 300)) >= 335 + 299


def test_a_config_stored_before_score_warm_keeps_every_score() -> None:
    """A recording made before ``forecast_score_warm`` stores a trainer config without it: read
    back, it is 0 (scores from score_from_s on, the old bytes); a new twin uses 1; on a stream
    whose section is empty at first the two publish different bands, the stored-without-key
    config those of an explicit 0."""
    d = TwinConfig(seed=3).to_dict()
    assert d["trainer"]["forecast_score_warm"] == 1.0
    del d["trainer"]["forecast_score_warm"]
    back = TwinConfig.from_dict(json.loads(json.dumps(d)))
    assert back.trainer.forecast_score_warm == 0.0
    y, _ = _filling(N=1300)
    n = y.astype(int)
    zeros = np.zeros(len(y), dtype=int)
    a = np.diff(np.concatenate(([0], n))).clip(0)
    obs = _obs_stream(a, zeros, n, zeros)

    def preds(cfg: TwinConfig) -> list[bytes]:
        core = TwinCore(cfg)
        out = []
        for o in obs:
            out += [p for k, p in core.handle("hqm/s/obs", o.encode()) if k.endswith("/pred")]
        return out

    zero = TwinConfig(seed=3, trainer=replace(TwinConfig().trainer, forecast_score_warm=0.0))
    got = preds(back)
    assert got == preds(zero)
    assert got != preds(TwinConfig(seed=3))
