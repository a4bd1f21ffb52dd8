"""The obs fast path of ``decode`` (messages._obs_fast) answers exactly as the general path.

``decode`` first tries an obs as ``Obs.encode`` writes it (every publisher's shape) with one
regular expression over the bytes, and goes the general way (``messages._decode``: json, then
the field checks) for anything it declines. Its answer must be the general path's: the same
Obs (equal, the same value types, int stays int and float stays float, the same instance
``__dict__`` in the same order) for every payload it takes, and, since a bad payload always
goes the general way, the same MessageError (field, reason, kind, code, text) for every bad
one. Checked on synthetic obs, SUMO-like obs with the roadside unit's 64 bins, hypothesis-made
obs of every version and range, and those payloads mutated byte by byte.
"""

from __future__ import annotations

import json

import pytest
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin import messages as M
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import (
    MAX_UP_BINS,
    READ_VERSIONS,
    MessageError,
    Obs,
    decode,
    decode_obs,
    parse_key,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def _outcome(fn, payload, expected):
    try:
        m = fn(payload, expected)
    except MessageError as e:
        return ("error", e.field, e.reason, e.kind, e.code, str(e))
    d = vars(m)
    return ("ok", type(m), list(d), [(type(x), x) for x in d.values()], m)


def _same(payload, expected="obs") -> tuple:
    """decode's answer, asserted equal to the general path's."""
    fast = _outcome(decode, payload, expected)
    general = _outcome(M._decode, payload, expected)
    assert fast == general, (payload, fast, general)
    if expected == "obs":  # the twin's call
        assert _outcome(lambda p, _: decode_obs(p), payload, expected) == general, payload
    return fast


def _taken(payload: bytes) -> Obs:
    """The fast path takes ``payload`` (does not hand it to the general path) and agrees."""
    o = M._obs_fast()(payload)
    assert isinstance(o, Obs), payload
    assert _same(payload)[0] == "ok"
    return o


def _sumo_like(seq: int, bins: list[int], cavs: list[int]) -> Obs:
    return Obs(
        run_id="stationary-s1",
        section="stationary",
        seq=seq,
        t=seq,
        dt_s=1.0,
        a=bins[0] % 3,
        b=10 * (cavs[0] % 2),
        m=sum(bins) % 90,
        n=10 * (sum(cavs) % 5),
        l=10,
        v_free_kmh=100.0,
        L_m=1028.21,
        headway_s=0.0,
        up_eta_bin_s=5.0,
        up_eta_a=tuple(bins),
        up_eta_b=tuple(cavs),
    )


def test_the_publishers_obs_take_the_fast_path_and_agree() -> None:
    corridor = make_corridor(12, 3000, seed=11)
    n = 0
    for t in range(0, 2400, 37):
        for s in corridor:
            o = s.obs(t, "r1")
            got = _taken(o.encode())
            assert got == o
            n += 1
    assert n > 700
    # SUMO's obs carry the roadside unit: 64 bins of counts
    bins = [0] * 30 + [1, 1, 0, 0, 0, 0, 1, 0, 0, 1, 0, 3, 2, 4, 4, 1, 3, 5, 3, 5, 2, 3, 3, 2]
    bins += [5, 3, 4, 2, 2, 2, 5, 5, 15, 10]
    cavs = [0] * 57 + [7, 3, 0, 0, 0, 0, 1]
    assert len(bins) == len(cavs) == MAX_UP_BINS
    o = _sumo_like(150, bins, cavs)
    assert _taken(o.encode()) == o
    assert type(_taken(o.encode()).up_eta_a) is tuple


def test_edge_payloads_agree() -> None:
    base = _sumo_like(3, [0, 2, 1023, 7], [999, 0, 5, 0]).to_dict()
    plain = make_corridor(1, 3000, seed=1)[0].obs(600, "r1").to_dict()

    def enc(d: dict) -> bytes:
        return json.dumps(d, separators=(",", ":")).encode()

    cases: list[bytes] = []
    for d0 in (base, plain):
        p = enc(d0)
        cases += [p, p + b" ", b" " + p, p + b"\n", p.replace(b",", b", "), p + p, p[:-1]]
        cases += [b"\xef\xbb\xbf" + p, p.replace(b'"r1"', b'"r\\u0031"'), p.replace(b":", b": ")]
        for k, vals in {
            "v": [0, 1, 3, 4, 7, 8, 10, True, 5.0, "5"],
            "type": ["pred", "OBS", 1],
            "run_id": ["", "x" * 256, "x" * 257, "é", "a\\b", 'a"b', "\x7f", "\x01"],
            "section": ["", "s" * 64, "s" * 65, "a b", "a\n", "ä", "a.b"],
            "seq": [-1, 0, 2**53, 2**53 + 1, 10**20, 1.0, None],
            "t": [0, 2**53, 9_999_999_999_999_999],
            "dt_s": [0.1, 0.09999, 60.0, 60.000001, 1, 1e-999, 1e999, -1.0, 1e-05],
            "a": [10_000, 10_001, -0, 1.5],
            "b": [0, 5, 10, 20, 10_000],
            "l": [0, 1, 3, 100, 101],
            "v_free_kmh": [0.0, 1e-300, 300.0, 300.1, 100, 5e-324, float("nan")],
            "L_m": [1e5, 100000.00000001, 1.5e-07, 1e16, 1.5e16],
            "headway_s": [0.0, -0.0, 600.0, 600.5, 0, 1e-999, 4.4],
            "up_eta_bin_s": [0.0, 5e-324, 60.0, 61.0, 5, None],
            "up_eta_a": [[], [0] * 64, [0] * 65, [1, -1, 0, 0], [True, 0, 0, 0], [1.0, 0, 0, 0]],
            "up_eta_b": [[], [0, 0, 0], [0, 0, 0, 0, 0], [10_001, 0, 0, 0], [1023, 1024, 0, 5]],
        }.items():
            for x in vals:
                d = dict(d0, **{k: x})
                cases.append(enc(d))
        for k in d0:  # one field missing, or an unknown one
            cases.append(enc({kk: vv for kk, vv in d0.items() if kk != k}))
        cases.append(enc(dict(d0, extra=1)))
        for k in (0, 1, MAX_UP_BINS - 1, MAX_UP_BINS, MAX_UP_BINS + 1):  # both lists
            cases.append(enc(dict(base, v=d0["v"], up_eta_a=[1] * k, up_eta_b=[0] * k)))
        cases.append(p.replace(b'"a":', b'"a":1,"a":'))  # a duplicate key: json keeps the last
        for lit in (b"01", b"1E5", b"1e5", b"1.", b".5", b"1.0e5", b"0e+0", b"-0", b"1_0"):
            cases.append(p.replace(b'"l":10', b'"l":' + lit))
            cases.append(p.replace(b'"L_m":', b'"L_m":' + lit + b"0"))
    cases.append(enc(base).replace(b"[0,2,", b"[00,2,"))
    cases.append(enc(base).replace(b"[0,2,", b"[0,,2,"))
    cases.append(enc(base).replace(b"[0,2,", b"[,0,2,"))
    cases.append(enc(base).replace(b",5,0]", b",5,0,]"))
    for c in cases:
        for expected in ("obs", None, "pred"):
            _same(c, expected)
    assert isinstance(M._obs_fast()(enc(base)), Obs)  # 1023: the table's last entry
    at_bounds = {"dt_s": (0.1, 60.0), "a": (0, 10_000), "l": (1, 100), "seq": (0, 2**53)}
    at_bounds |= {"v_free_kmh": (300.0,), "L_m": (1e5,), "headway_s": (0.0, 600.0)}
    at_bounds |= {"up_eta_bin_s": (60.0,)}
    for k, xs in at_bounds.items():  # a value at its field's bound: still the fast path's
        for x in xs:
            d = dict(base, **{k: x}, b=0)
            assert isinstance(M._obs_fast()(enc(d)), Obs), (k, x)
            assert _same(enc(d))[4] == M._decode(enc(d))
    for big in ([1024, 0, 0, 0], [0, 0, 10_000, 0]):  # beyond the table: the general path's
        assert M._obs_fast()(enc(dict(base, up_eta_b=big))) is None
        assert _same(enc(dict(base, up_eta_b=big)))[0] == "ok"


def test_non_bytes_payloads_and_other_kinds_agree() -> None:
    o = make_corridor(1, 3000, seed=1)[0].obs(5, "r1")
    p = o.encode()
    for x in (p.decode(), bytearray(p), memoryview(p)):
        assert _same(x)[4] == o
    pred = b'{"v":5,"type":"pred","run_id":"r1"}'
    assert _same(pred, None)[0] == "error"


# ----------------------------------------------------------------------- generated


# edge values per field (bounds, just past them, other types): one field of a generated obs
# may take one
EDGES = {
    "v": [1, 3, 4, 7, 8, 0],
    "run_id": ["", "x" * 256, "x" * 257, "é", 'a"b', "a\\b", "\x7f", "\n"],
    "section": ["s" * 64, "s" * 65, "", "a b", "a\n", "ä"],
    "seq": [0, 2**53, 2**53 + 1, -1, 1.0, True],
    "t": [0, 2**53, 2**53 + 1, -1],
    "dt_s": [0.1, 60.0, 0.09999999, 60.000001, 1e16, 1, 60],
    "a": [1023, 1024, 9_999, 10_000, 10_001, -1, 2**64],
    "m": [10_000, 10_001, 0.0],
    "n": [10_000, 10_001, None],
    "l": [1, 100, 101, 0],
    "v_free_kmh": [300.0, 300.1, 5e-324, 0.0, 1e-05, 100],
    "L_m": [1e5, 1e5 + 0.01, 1.5e-07, 0.0, 1e16, 1.5e16],
    "headway_s": [0.0, -0.0, 600.0, 600.5, 1e-300, 0],
    "up_eta_bin_s": [60.0, 60.5, 5e-324, 0.0, 5],
}
BIN_EDGES = [1023, 1024, 10_000, 10_001, -1, True, 1.0]


@st.composite
def obs_dicts(draw) -> dict:
    """An obs as a dict within every bound (the publishers' shape), then perhaps one field at
    an edge (a bound, just past it, another type; a float field written as an int), one bin
    at an edge, or bins of unequal length."""
    unit = draw(st.booleans())
    v = draw(st.sampled_from((4, 5, 6, 7) if unit else READ_VERSIONS))
    l = draw(st.sampled_from([1, 2, 5, 10, 100]))
    count = st.one_of(st.integers(0, 60), st.integers(0, 10_000))
    d = {
        "v": v,
        "type": "obs",
        "run_id": draw(
            st.one_of(
                st.just("r1"),
                st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=8),
            )
        ),
        "section": draw(st.from_regex(r"[A-Za-z0-9_\-]{1,8}", fullmatch=True)),
        "seq": draw(st.integers(0, 10**9)),
        "t": draw(st.integers(0, 10**9)),
        "dt_s": draw(st.one_of(st.just(1.0), st.floats(0.1, 60.0))),
        "a": draw(count),
        "b": l * draw(st.integers(0, 10_000 // l)),
        "m": draw(count),
        "n": draw(count),
        "l": l,
        "v_free_kmh": draw(st.one_of(st.just(100.0), st.floats(0.0, 300.0, exclude_min=True))),
        "L_m": draw(st.one_of(st.just(750.0), st.floats(0.0, 1e5, exclude_min=True))),
        "headway_s": draw(st.one_of(st.just(0.0), st.floats(0.0, 600.0))),
    }
    if unit:
        k = draw(st.integers(0, MAX_UP_BINS))
        bins = st.lists(st.integers(0, 20), min_size=k, max_size=k)
        d["up_eta_bin_s"] = draw(st.one_of(st.just(5.0), st.floats(0.0, 60.0, exclude_min=True)))
        d["up_eta_a"] = draw(bins)
        d["up_eta_b"] = draw(bins)
    what = draw(st.integers(0, 5))
    if what == 1:  # one field at an edge
        name = draw(st.sampled_from(sorted(n for n in EDGES if n in d)))
        d[name] = draw(st.sampled_from(EDGES[name]))
    elif what == 2:  # a float field written as an int (json: int)
        name = draw(st.sampled_from(["dt_s", "v_free_kmh", "L_m", "headway_s"]))
        d[name] = int(d[name])
    elif what == 3:  # b not whole platoons
        d["b"] += 1
    elif what == 4 and unit:  # a bin at an edge, or one bin too many
        name = draw(st.sampled_from(["up_eta_a", "up_eta_b"]))
        if d[name] and draw(st.booleans()):
            d[name][draw(st.integers(0, len(d[name]) - 1))] = draw(st.sampled_from(BIN_EDGES))
        else:  # one list, or both, one bin longer
            d[name] = [*d[name], 0]
            if draw(st.booleans()):
                other = "up_eta_b" if name == "up_eta_a" else "up_eta_a"
                d[other] = [*d[other], 1]
    return d


def _encode(d: dict) -> bytes:
    return json.dumps(d, separators=(",", ":"), ensure_ascii=False).encode()


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obs_dicts())
def test_generated_obs_agree(d: dict) -> None:
    p = _encode(d)
    out = _same(p)
    if out[0] == "ok":
        assert _same(out[4].encode())[4] == out[4]  # what Obs.encode writes decodes the same


NOISE = b'0123456789-+.eE,:"\\ []{}x\x00\x7f\xc3\xa9\xff'


@st.composite
def mutated(draw) -> bytes:
    """A generated obs, then a few byte edits: a byte replaced, inserted, deleted, or a span
    repeated."""
    b = bytearray(_encode(draw(obs_dicts())))
    for _ in range(draw(st.integers(1, 3))):
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        op = draw(st.integers(0, 3))
        c = draw(st.sampled_from(b"0123456789" if draw(st.booleans()) else NOISE))
        if op == 0:
            b[i] = c
        elif op == 1:
            b.insert(i, c)
        elif op == 2:
            del b[i : i + draw(st.integers(1, 4))]
        else:
            j = draw(st.integers(i, min(len(b), i + 12)))
            b[i:i] = b[i:j]
    return bytes(b)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated(), st.sampled_from(["obs", "obs", None, "state"]))
def test_mutated_payloads_agree(p: bytes, expected: str | None) -> None:
    _same(p, expected)


@pytest.mark.parametrize("v", READ_VERSIONS)
def test_every_version_agrees(v: int) -> None:
    o = make_corridor(1, 3000, seed=2)[0].obs(9, "r1")
    d = dict(o.to_dict(), v=v)
    _same(_encode(d))
    d.update(up_eta_bin_s=5.0, up_eta_a=[1, 2], up_eta_b=[0, 0])
    _same(_encode(d))


class _Key(str):
    """A key that is a str but not exactly one (not remembered, parsed each time)."""


def test_the_twins_remembered_obs_keys_change_nothing() -> None:
    """TwinCore remembers parse_key's answer per obs key: the same outputs, rejections and
    counters as a twin that parses every key afresh, and at most 2 x max_sections keys."""
    corridor = make_corridor(3, 3000, seed=4)
    stream: list[tuple[str, bytes]] = []
    for t in range(40):
        for s in corridor:
            p = s.obs(t, "r1").encode()
            stream.append((f"hqm/{s.name}/obs", p))
            if t % 7 == 0:
                stream += [
                    (f"hqm/{s.name}/pred", p),  # another kind: bad_key
                    (f"other/{s.name}/obs", p),  # another prefix: bad_key
                    (f"hqm/{s.name}x/obs", p),  # key_mismatch
                    (f"hqm/junk{t}/obs", p),  # key_mismatch, a new key each time
                    (_Key(f"hqm/{s.name}/obs"), p),  # duplicate
                    (f"hqm/{s.name}/obs", p[:-1]),  # not JSON
                ]
    cfg = TwinConfig(max_sections=4, snapshot_s=0)
    remembered, afresh = TwinCore(cfg), TwinCore(cfg)
    for key, p in stream:
        a = remembered.handle(key, p)
        afresh._obs_keys.clear()
        b = afresh.handle(key, p)
        assert a == b, key
        assert len(remembered._obs_keys) <= 2 * cfg.max_sections
        for k, section in remembered._obs_keys.items():
            assert (section, "obs") == parse_key(k, cfg.prefix)
    assert remembered.rejected == afresh.rejected
    assert {"bad_key", "key_mismatch", "duplicate", "not_json"} <= set(remembered.rejected)
    assert remembered.accepted == afresh.accepted == 120
    assert remembered.events == afresh.events
