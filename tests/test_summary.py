"""summary.json scores what the twin published: the forecast issued at t for t+H against
the observation at t+H, beside persistence on the same pairs; the inflow-known figure is a
hindcast, never called a forecast."""

from __future__ import annotations

from hqm_twin.replay.summary import summarize
from hqm_twin.run import summary_rows
from hqm_twin.twin.messages import Obs, Pred

DT = 1.0


def _obs(t: int, total: int) -> Obs:
    return Obs(
        run_id="r", section="s", seq=t, t=t, dt_s=DT, a=0, b=0, m=total, n=0, l=10,
        L_m=1000.0, v_free_kmh=100.0,
    )  # fmt: skip


def _pred(t: int, now: int, fc: tuple[float, float], hind: tuple) -> Pred:
    return Pred(
        run_id="r", section="s", seq=t, t=t, dt_s=DT, obs_seq=t, m_hat=float(now), n_hat=0.0, m=now,
        n=0, error=0.0, cost=0.0, forecast_h_s=(60, 300), forecast_total=fc, verified_total=hind,
    )  # fmt: skip


def _stream(totals: list[int], forecast) -> list[tuple[str, bytes]]:
    out = []
    for t, tot in enumerate(totals):
        out.append(("obs", _obs(t, tot).encode()))
        out.append(("pred", _pred(t, tot, forecast(t), (float(tot), None)).encode()))
    return out


def test_forecast_scored_against_the_observation_h_later() -> None:
    totals = [50 + (t % 120) for t in range(1200)]  # a ramp that repeats every 2 minutes
    oracle = lambda t: (  # noqa: E731  the true future, where it exists
        float(totals[min(t + 60, 1199)]),
        float(totals[min(t + 300, 1199)]),
    )
    s = summarize(_stream(totals, oracle), warmup_s=400.0)
    e = s["error"]
    assert e["forecast_60s"] == 0.0 and e["forecast_300s"] == 0.0
    # persistence on the same pairs: |tot(t) − tot(t+60)| / tot(t+60), issue times ≥ 400
    pairs = [(totals[t], totals[t + 60]) for t in range(400, 1200 - 60)]
    want = sum(abs(a - b) / b for a, b in pairs) / len(pairs)
    assert abs(e["persistence_60s"] - want) < 1e-12
    assert e["hindcast_60s"] == 0.0  # verified_total = the observation here
    assert e["hindcast_300s"] is None


def test_a_forecast_that_is_persistence_scores_as_persistence() -> None:
    totals = [40 + (t * 7) % 90 for t in range(1000)]
    persist = lambda t: (float(totals[t]), float(totals[t]))  # noqa: E731
    e = summarize(_stream(totals, persist), warmup_s=400.0)["error"]
    for h in (60, 300):
        assert e[f"forecast_{h}s"] == e[f"persistence_{h}s"] > 0


def test_recent_mean_baseline_is_the_mean_of_the_last_300_s_up_to_t() -> None:
    """recent_mean_Hs: |mean(m+n over (t−300 s, t]) − (m+n)(t+H)| / (m+n)(t+H), on the pairs
    forecast and persistence are scored on — computed here the slow way, by hand."""
    totals = [30 + (t * 13) % 71 + (t // 500) * 40 for t in range(1300)]  # steps up every 500 s
    persist = lambda t: (float(totals[t]), float(totals[t]))  # noqa: E731
    e = summarize(_stream(totals, persist), warmup_s=400.0)["error"]
    for h in (60, 300):
        errs = []
        for t in range(400, 1300 - h):
            window = totals[t - 299 : t + 1]
            errs.append(abs(sum(window) / len(window) - totals[t + h]) / totals[t + h])
        want = sum(errs) / len(errs)
        assert abs(e[f"recent_mean_{h}s"] - want) < 1e-12
        assert e[f"recent_mean_{h}s"] != e[f"persistence_{h}s"]
    # a constant series: the recent mean is exact, as persistence is
    flat = summarize(_stream([57] * 900, lambda t: (57.0, 57.0)), warmup_s=400.0)["error"]
    assert flat["recent_mean_60s"] == flat["persistence_60s"] == 0.0


def test_recent_mean_uses_only_the_steps_observed_before_t() -> None:
    """A gap in the recorded obs (the preds of it are there): the window takes m+n from the
    preds there, nothing after t, and the baseline is scored on every pair persistence is."""
    totals = [20 + t % 50 for t in range(1000)]
    stream = [
        x for t, tot in enumerate(totals) for x in (("obs", _obs(t, tot).encode()),
        ("pred", _pred(t, tot, (float(tot), float(tot)), (None, None)).encode()))
        if not (500 <= t < 600 and x[0] == "obs")
    ]  # fmt: skip
    e = summarize(stream, warmup_s=400.0)["error"]
    errs = []
    for t in range(400, 1000 - 60):
        if 500 <= t + 60 < 600:
            continue  # no obs at t+60: no target
        window = totals[t - 299 : t + 1]
        errs.append(abs(sum(window) / len(window) - totals[t + 60]) / totals[t + 60])
    assert abs(e["recent_mean_60s"] - sum(errs) / len(errs)) < 1e-12
    pers = [abs(totals[t] - totals[t + 60]) / totals[t + 60] for t in range(400, 940)
            if not 500 <= t + 60 < 600]  # fmt: skip
    assert abs(e["persistence_60s"] - sum(pers) / len(pers)) < 1e-12  # the same pairs


def test_run_table_prints_the_recent_mean_beside_persistence() -> None:
    totals = [30 + (t * 13) % 71 for t in range(1000)]
    s = summarize(_stream(totals, lambda t: (float(totals[t]), float(totals[t]))), warmup_s=400.0)
    extra = {"theta": {"T_s": None}, "delta_star_s": None, "checks": {}, "wall_s": 1.0}
    rows = dict(summary_rows(s | extra))
    for h in (60, 300):
        txt = rows[f"{h}-s forecast (published) / persistence"]
        assert f"recent mean {100 * s['error'][f'recent_mean_{h}s']:.2f} %" in txt
