"""The roadside unit on the approach (obs.up_eta_*, schema 4) and the forecast that reads it
(``hqm_ewa_up``): the field's decoding, ranges and version; the SUMO testbed producing it
(what it announces does arrive); the forecast causal, deterministic, using the field, and
``hqm_ewa`` exactly when the field is absent."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import libsumo
import numpy as np
import pytest
from core_data import hqm_series
from hqm_twin.publishers.scenario import load_scenario
from hqm_twin.publishers.testbed import UP_BIN_S, UP_MIN_SPEED_MS, Testbed
from hqm_twin.twin import forecast as fc
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import (
    MAX_UP_BINS,
    MessageError,
    Obs,
    Pred,
    decode,
    json_schema,
)
from hqm_twin.twin.trainer import TrainerConfig
from jsonschema import Draft202012Validator


def _obs(**kw) -> Obs:
    d = dict(run_id="r", section="s", seq=0, t=0, dt_s=1.0, a=1, b=0, m=5, n=0, l=10)
    d.update(v_free_kmh=100.0, L_m=1028.0)
    d.update(kw)
    return Obs(**d)


def _payload(**over) -> dict:
    d = _obs(up_eta_bin_s=5.0, up_eta_a=(1, 0, 2), up_eta_b=(0, 10, 0)).to_dict()
    d.update(over)
    return d


# --------------------------------------------------------------------------- the field


def test_up_eta_round_trips_and_is_left_out_when_absent() -> None:
    o = _obs(up_eta_bin_s=5.0, up_eta_a=(1, 0, 2), up_eta_b=(0, 10, 0))
    back = decode(o.encode(), expected="obs")
    assert back == o and back.v == 5
    assert b'"up_eta_a":[1,0,2]' in o.encode()
    plain = _obs()
    assert b"up_eta" not in plain.encode()  # no roadside unit: the payload has no such keys
    assert decode(plain.encode()).up_eta_bin_s is None
    # an older version writes the obs as it always did (and refuses to carry the field)
    assert b"up_eta" not in _obs(v=3).encode()
    with pytest.raises(ValueError, match="not in schema version 3"):
        _obs(v=3, up_eta_bin_s=5.0, up_eta_a=(1,), up_eta_b=(0,)).to_dict()


@pytest.mark.parametrize(
    ("over", "field", "code"),
    [
        ({"v": 3}, "up_eta_bin_s", "unknown_field"),  # new in version 4
        ({"up_eta_a": [1, -1, 2]}, "up_eta_a[1]", "negative"),
        ({"up_eta_b": [0, 10_001, 0]}, "up_eta_b[1]", "range"),
        ({"up_eta_a": [1.5, 0, 2]}, "up_eta_a[0]", "wrong_type"),
        ({"up_eta_a": [0] * (MAX_UP_BINS + 1)}, "up_eta_a", "range"),
        ({"up_eta_b": [0, 1]}, "up_eta_b", "invalid"),  # one per bin of up_eta_a
        ({"up_eta_bin_s": 0.0}, "up_eta_bin_s", "negative"),
        ({"up_eta_bin_s": float("nan")}, "up_eta_bin_s", "nan"),
    ],
)
def test_up_eta_bad_values_are_rejected_naming_the_field(over, field, code) -> None:
    with pytest.raises(MessageError) as e:
        decode(_payload_json(_payload(**over)))
    assert e.value.field == field and e.value.code == code


def test_up_eta_comes_whole_and_the_schema_says_so() -> None:
    d = _payload()
    del d["up_eta_b"]
    with pytest.raises(MessageError, match="come whole") as e:
        decode(_payload_json(d))
    assert e.value.field == "up_eta_b"
    val = Draft202012Validator(json_schema("obs"))
    assert not list(val.iter_errors(_payload()))
    assert list(val.iter_errors(d))  # dependentRequired
    assert list(val.iter_errors(_payload(up_eta_a=[1, -1, 2])))  # items: minimum 0
    assert list(val.iter_errors(_payload(v=3)))  # not in version 3


def _payload_json(d: dict) -> bytes:
    return json.dumps(d).encode()


# --------------------------------------------------------------------------- the testbed


def test_testbed_announces_the_arrivals_that_then_come() -> None:
    """Every obs carries the roadside unit's bins (as many as 1300 m at 100 km/h reach), and
    the vehicles it places within 20 s of the entrance at t are those that enter in the next
    20 s (within 10 % over the run, and step by step correlated)."""
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=200)
    with Testbed(sc) as tb:
        obs = list(tb)
    k = int(1300 / (100 / 3.6) / UP_BIN_S)
    assert all(o.up_eta_bin_s == UP_BIN_S and len(o.up_eta_a) == len(o.up_eta_b) == k for o in obs)
    A = np.array([o.a for o in obs])
    said, came = [], []
    for o in obs[100:175]:
        said.append(sum(o.up_eta_a[:4]))
        came.append(A[o.t + 1 : o.t + 21].sum())
    said_a, came_a = np.array(said), np.array(came)
    assert came_a.sum() > 500  # traffic did come
    assert abs(said_a.sum() - came_a.sum()) <= 0.1 * came_a.sum()
    assert np.corrcoef(said_a, came_a)[0, 1] > 0.8
    assert any(sum(o.up_eta_b) > 0 for o in obs)  # platoons are seen on the approach too
    assert decode(obs[150].encode()) == obs[150]


def _up_eta_reference(tb: Testbed, v_free_ms: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The roadside unit as first written (one lookup per call, ``max``): the reference the
    bound-call version in the testbed must match bin for bin."""
    k = min(MAX_UP_BINS, math.floor(tb._up_reach_m / max(v_free_ms, 1e-9) / UP_BIN_S))
    ca, cb = [0] * k, [0] * k
    for e in tb._up_edges:
        for vid in libsumo.edge.getLastStepVehicleIDs(e):
            d = libsumo.vehicle.getDrivingDistance(vid, "sec", 0.0)
            if not (d >= 0.0 and math.isfinite(d)):
                continue
            j = math.floor(d / max(libsumo.vehicle.getSpeed(vid), UP_MIN_SPEED_MS) / UP_BIN_S)
            if j < k:
                (cb if vid[0] == "p" else ca)[j] += 1
    return tuple(ca), tuple(cb)


def test_testbed_up_eta_is_the_reference_bin_for_bin() -> None:
    """Every step of a hard-platoon run: the obs' up_eta_* equal the plain per-vehicle
    computation on the same SUMO state (SUMO's ``getDrivingDistance`` for every vehicle), and
    some bins are full (it is not all zeros). And the testbed's arithmetic distance (its lane
    position and the route's lengths, :func:`~hqm_twin.publishers.testbed._route_terms`) is
    SUMO's double, bit for bit, for every vehicle on every normal edge of the approach."""
    sc = load_scenario("stationary").with_overrides(upstream_m=1500, duration_s=300)
    seen = 0
    checked: dict[str, int] = {}
    with Testbed(sc) as tb:
        terms = dict(tb._up_plan)
        assert set(terms) == set(tb._up_edges)
        assert {e for e, t in terms.items() if t is not None} == {"cav_src", "hum_src", "approach"}
        for _ in range(sc.steps):
            o = tb.step()
            ref = _up_eta_reference(tb, sc.speed_kmh(o.t * sc.dt_s) / 3.6)
            assert (o.up_eta_a, o.up_eta_b) == ref, o.t
            seen += sum(ref[0]) + sum(ref[1])
            for e, t in terms.items():
                for vid in libsumo.edge.getLastStepVehicleIDs(e):
                    if t is None:
                        checked[e] = checked.get(e, 0) + 1
                        continue
                    d = -libsumo.vehicle.getLanePosition(vid)
                    for x in t:
                        d += x
                    sumo = libsumo.vehicle.getDrivingDistance(vid, "sec", 0.0)
                    assert d.hex() == sumo.hex(), (o.t, vid, e, d, sumo)
                    checked[e] = checked.get(e, 0) + 1
    assert seen > 1000
    assert min(checked.get(e, 0) for e in ("cav_src", "hum_src", "approach")) > 100, checked


# --------------------------------------------------------------------------- the forecast


def test_known_arrivals_spreads_each_bin_over_its_time() -> None:
    up = fc.Upstream(5.0, (5, 0, 10), (10, 0, 0))
    A, P = fc.known_arrivals(up, l=10, dt_s=1.0, n_max=100)
    assert len(A) == len(P) == 15
    assert A.tolist()[:6] == [1.0, 2.0, 3.0, 4.0, 5.0, 5.0]
    assert A[9] == 5.0 and A[14] == 15.0 and P[4] == 1.0 and P[14] == 1.0
    A2, _ = fc.known_arrivals(up, l=10, dt_s=1.0, n_max=7)  # no further than the path
    assert A2.tolist() == A.tolist()[:7]
    assert len(fc.known_arrivals(fc.Upstream(5.0, (), ()), 10, 1.0, 50)[0]) == 0


def _stream(n: int, seed: int, with_up: bool) -> list[Obs]:
    """An HQM series; its roadside unit (when there is one) sees the arrivals of the next
    45 s exactly (a test stream may be built from its own future; the twin only reads obs)."""
    a, b, m, nn = hqm_series(n, seed=seed)
    out = []
    for t in range(n):
        kw = {}
        if with_up:
            bins = [(t + 1 + 5 * k, t + 6 + 5 * k) for k in range(9)]
            kw = dict(
                up_eta_bin_s=5.0,
                up_eta_a=tuple(int(a[i:j].sum()) for i, j in bins),
                up_eta_b=tuple(int(b[i:j].sum()) for i, j in bins),
            )
        out.append(_obs(seq=t, t=t, a=int(a[t]), b=int(b[t]), m=int(m[t]), n=int(nn[t]), **kw))
    return out


def _preds(obs: list[Obs], method: str) -> list[bytes]:
    core = TwinCore(TwinConfig(seed=3, trainer=TrainerConfig(forecast_method=method)))
    out = []
    for o in obs:
        out += [p for k, p in core.handle("hqm/s/obs", o.encode()) if k.endswith("/pred")]
    return out


def _err60(obs: list[Obs], preds: list[bytes]) -> float:
    y = np.array([o.m + o.n for o in obs], float)
    f = np.array([decode(p, expected="pred").forecast_total[0] for p in preds])
    s = np.arange(400, len(obs) - 60)
    ok = y[s + 60] > 0
    return float(np.mean(np.abs(f[s] - y[s + 60])[ok] / y[s + 60][ok]))


def test_hqm_ewa_up_is_causal_deterministic_and_reads_the_approach() -> None:
    obs = _stream(1100, seed=11, with_up=True)
    base = _preds(obs, "hqm_ewa_up")
    assert base == _preds(obs, "hqm_ewa_up")  # deterministic, byte for byte
    p = decode(base[-1], expected="pred")
    assert isinstance(p, Pred) and len(p.forecast_lo) == 2
    rng = np.random.default_rng(0)
    t0 = 700
    alt = list(obs)
    for t in range(t0 + 1, len(obs)):  # every later obs, its approach counts too
        k = len(obs[t].up_eta_a)
        alt[t] = replace(
            obs[t],
            m=int(rng.integers(0, 300)),
            up_eta_a=tuple(int(x) for x in rng.integers(0, 9, k)),
            up_eta_b=tuple(10 * int(x) for x in rng.integers(0, 2, k)),
        )
    out = _preds(alt, "hqm_ewa_up")
    assert out[: t0 + 1] == base[: t0 + 1] and out[t0 + 1 :] != base[t0 + 1 :]
    # the approach's counts alone move the forecast (from t0 on, nothing else changed)
    alt = obs[:t0] + [replace(o, up_eta_a=(0,) * 9, up_eta_b=(0,) * 9) for o in obs[t0:]]
    out = _preds(alt, "hqm_ewa_up")
    assert out[:t0] == base[:t0] and out[t0] != base[t0]
    ewa = _preds(obs, "hqm_ewa")
    # knowing the next 45 s of arrivals helps at 60 s on a series whose arrivals are Poisson
    assert _err60(obs, base) < 0.95 * _err60(obs, ewa)


def test_hqm_ewa_up_without_a_roadside_unit_is_hqm_ewa() -> None:
    obs = _stream(500, seed=5, with_up=False)
    assert _preds(obs, "hqm_ewa_up") == _preds(obs, "hqm_ewa")
