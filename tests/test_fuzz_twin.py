"""No input stops the twin (issue 16): >= 10,000 generated payloads over real zenoh.

A live :class:`TwinService` on loopback gets hypothesis-generated garbage on other sections'
keys (random bytes, JSON of every shape, obs with absurd but finite values: integer literals
too large for a float, dt_s = 1e-9 and 5e-324, t = 10**4000, m = 2**64, L_m = 1e308 ...),
interleaved with a valid stream on ``s1``. The twin must count every sample, never die, and
answer the valid stream byte for byte as a clean core does.
"""

from __future__ import annotations

import json
from dataclasses import replace

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import Obs, decode
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from zenoh_util import Collector, loopback_pair, wait_matching

PER_EXAMPLE = 50
EXAMPLES = 220  # 11,000 fuzz payloads at least
SEED = 5

NASTY_NUMBERS = [
    10**400,  # an integer literal too large for a float (OverflowError in float())
    2**64,
    2**53 + 1,
    -(2**63),
    1e308,
    -1e308,
    5e-324,
    1e-9,
    -0.0,
    0,
    1,
    0.1,
    60.0,
    60.000001,
    10_000,
    10_001,
]
NASTY_LITERALS = [b"1" + b"0" * 4000, b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e999"]
FIELDS = ["v", "type", "run_id", "section", "seq", "t", "dt_s", "a", "b", "m", "n", "l"]
FIELDS += ["v_free_kmh", "L_m", "headway_s"]

json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from(NASTY_NUMBERS),
    st.text(max_size=30),
)
json_any = st.recursive(
    json_leaf,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _base(section: str, seq: int) -> dict:
    return {
        "v": 1,
        "type": "obs",
        "run_id": f"fz-{section}",
        "section": section,
        "seq": seq,
        "t": seq,
        "dt_s": 1.0,
        "a": 2,
        "b": 0,
        "m": 10,
        "n": 0,
        "l": 10,
        "v_free_kmh": 100.0,
        "L_m": 1000.0,
        "headway_s": 0.0,
    }


@st.composite
def mutated_obs(draw) -> tuple[str, bytes]:
    section = draw(st.sampled_from(["fz0", "fz1", "fz2", "fz3"]))
    d = _base(section, draw(st.integers(0, 40)))
    for name in draw(st.lists(st.sampled_from(FIELDS), max_size=3)):
        if draw(st.booleans()):
            d[name] = draw(st.sampled_from(NASTY_NUMBERS) | json_leaf)
        else:
            d.pop(name, None)
    if draw(st.integers(0, 9)) == 0:
        d[draw(st.text(max_size=6))] = draw(json_any)
    text = json.dumps(d).encode()
    lit = draw(st.sampled_from([None, *NASTY_LITERALS]))
    if lit is not None:  # a raw literal json.dumps cannot write, in a numeric field
        name = draw(st.sampled_from(["a", "m", "n", "l", "t", "seq", "dt_s", "L_m"]))
        if name in d:
            d[name] = "@@"
            text = json.dumps(d).encode().replace(b'"@@"', lit)
    return f"hqm/{section}/obs", text


payloads = st.one_of(
    mutated_obs(),
    st.tuples(st.sampled_from(["hqm/fz0/obs", "hqm/fz9/obs"]), st.binary(max_size=200)),
    st.tuples(st.just("hqm/fz1/obs"), json_any.map(lambda x: json.dumps(x).encode())),
)


def _valid_stream(n: int) -> list[Obs]:
    s = make_corridor(1, n, seed=7)[0]
    return [replace(s.obs(t, "run-a"), section="s1") for t in range(n)]


def test_fuzz_over_zenoh_never_stops_the_twin() -> None:
    valid = _valid_stream(EXAMPLES + 50)
    listen, connect = loopback_pair()
    sent = {"fuzz": 0, "valid": 0}
    with (
        zenoh.open(bus.make_config(listen)) as s_twin,
        zenoh.open(bus.make_config(connect)) as s_io,
    ):
        col = Collector(s_io, "hqm/s1/*")
        status = Collector(s_io, "hqm/_twin/status")
        svc = TwinService(s_twin, TwinConfig(seed=SEED), status_interval_s=0.2).start()
        assert status.wait(lambda s: len(s) >= 1, timeout=30)
        pubs: dict[str, zenoh.Publisher] = {}

        def put(key: str, payload: bytes) -> None:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = s_io.declare_publisher(
                    key,
                    reliability=zenoh.Reliability.RELIABLE,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                wait_matching(pub)
            pub.put(payload)

        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        )
        @given(batch=st.lists(payloads, min_size=PER_EXAMPLE, max_size=PER_EXAMPLE))
        def one_batch(batch: list[tuple[str, bytes]]) -> None:
            for key, payload in batch:
                put(key, payload)
            sent["fuzz"] += len(batch)
            if sent["valid"] < len(valid):
                put("hqm/s1/obs", valid[sent["valid"]].encode())
                sent["valid"] += 1

        one_batch()
        # the literals the issue names, exactly
        for lit in (b"1" + b"0" * 400, b"1e-9", b"5e-324"):
            for name in ("a", "m", "n", "l", "dt_s"):
                d = _base("fz5", 0)
                d[name] = "@@"
                put("hqm/fz5/obs", json.dumps(d).encode().replace(b'"@@"', lit))
                sent["fuzz"] += 1
        n_valid = sent["valid"]
        assert sent["fuzz"] >= 10_000
        assert col.wait(lambda s: sum(k.endswith("/policy") for k, _ in s) >= n_valid, 120), (
            "the twin stopped answering the valid stream"
        )
        total = sent["fuzz"] + sent["valid"]

        def counted(samples: list[tuple[str, bytes]]) -> bool:
            return any(decode(p).received == total for _, p in samples)

        assert status.wait(counted, timeout=60), "not every sample was counted"
        summary = svc.stop()
        live = {k: col.of(f"/s1/{k}") for k in ("pred", "params", "policy", "state")}
        col.close()
        status.close()

    assert summary["dropped"] == 0 and summary["failed"] is None
    assert "internal" not in summary["rejected"], summary["rejected"]
    assert summary["received"] == total
    n_rej = sum(summary["rejected"].values())
    assert summary["accepted"] + n_rej == total
    # the valid section answered byte for byte as a clean core answers it
    clean = TwinCore(TwinConfig(seed=SEED))
    # (and its snapshots: state every 60 simulated seconds)
    ref: dict[str, list[bytes]] = {"pred": [], "params": [], "policy": [], "state": []}
    for o in valid[:n_valid]:
        for k, p in clean.handle(o.key(), o.encode()):
            ref[k.rsplit("/", 1)[1]].append(p)
    assert live == ref
