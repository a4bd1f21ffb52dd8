"""Message schema: round trips, malformed payloads (field + code), JSON Schema parity."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from hqm_twin.twin.messages import (
    _NEW_IN,
    _NEW_TYPES,
    KINDS,
    POLICY_V5,
    READ_VERSIONS,
    SCHEMA_VERSION,
    SHED_VERSION,
    TYPES,
    Announce,
    Control,
    MessageError,
    Obs,
    Params,
    Policy,
    Pred,
    State,
    Status,
    decode,
    from_dict,
    json_schema,
    key_of,
    parse_key,
    schema_name,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

COMMON = {"run_id": "r1", "section": "s-1_A", "seq": 7, "t": 12, "dt_s": 1.0}

EXAMPLES = {
    "obs": Obs(
        **COMMON,
        a=2,
        b=20,
        m=31,
        n=40,
        l=10,
        v_free_kmh=100.0,
        L_m=860.0,
        headway_s=4.4,
        up_eta_bin_s=5.0,
        up_eta_a=(3, 0, 4),
        up_eta_b=(0, 10, 0),
    ),
    "pred": Pred(
        **COMMON,
        obs_seq=7,
        m_hat=30.5,
        n_hat=40.0,
        m=31,
        n=40,
        error=0.0070921985815602835,
        cost=0.25,
        forecast_h_s=(60, 300),
        forecast_total=(70.1, 65.0),
        verified_total=(None, 71.25),
    ),
    "params": Params(
        **COMMON,
        obs_seq=7,
        T_s=31.0,
        T_steps=31,
        rho=0.9,
        F_veh_per_h=4000.0,
        gamma=3.0,
        cost=0.25,
        iterations=2,
        evaluations=17,
        objective="J2",
        mode="fast",
        rule="work_conserving",
    ),
    "policy": Policy(
        **COMMON,
        obs_seq=7,
        delta_star_s=4.395604395604396,
        finite=True,
        reason="",
        b_veh_per_h=1270.0,
        F_veh_per_h=4000.0,
        gamma=3.0,
        l=10,
        applied_s=0.0,
        decision="below_string_passing_time",
        decision_reason="Delta* 4.4 s is below the platoon's own passing time 7.7 s",
        theta_change=0.01,
        string_pass_s=7.7,
    ),
    "control": Control(**COMMON, headway_s=4.4, source="twin"),
    "status": Status(
        **COMMON,
        role="twin",
        sections=1,
        received=10,
        accepted=8,
        rejected={"duplicate": 1, "nan": 1},
        events={"start": 1},
    ),
    "announce": Announce(
        **COMMON,
        role="twin",
        hqm_version="0.1.0",
        key_expr="hqm/*/obs",
        seed=1,
        config='{"seed": 1}',
    ),
    "state": State(
        **COMMON,
        obs_seq=7,
        out_seq=8,
        l=10,
        last_total=31,
        accepted=8,
        config_sha256="ab" * 32,
        theta0=(37.0, 0.9, 4000.0, 3.0),
        trainer_t=7,
        T_steps=37,
        rho=0.9000000000000001,
        F_veh_per_h=4012.345678901234,
        gamma=2.9999999999999996,
        ring_size=2048,
        ring={"A": [1.0, 3.0], "D": [0.1 + 0.2, 1e-300]},
        rng="1f:2b:0:0",
        forecast={"t": 7, "ew_a": 0.1 + 0.2, "hs": [{"H": 60, "HI": [None, 1.5]}]},
    ),
}


def test_examples_cover_every_kind() -> None:
    assert set(EXAMPLES) == set(KINDS) == set(TYPES)


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(kind: str) -> None:
    msg = EXAMPLES[kind]
    payload = msg.encode()
    back = decode(payload)
    assert back == msg
    assert type(back) is TYPES[kind]
    assert back.encode() == payload  # byte-stable
    assert decode(payload, expected=kind) == msg
    assert decode(payload.decode()) == msg  # str payloads too
    assert decode(memoryview(payload)) == msg
    assert msg.key() == f"hqm/{msg.section}/{kind}" == key_of(msg.section, kind)
    assert parse_key(msg.key()) == (msg.section, kind)
    assert parse_key(msg.key("run2"), "run2") == (msg.section, kind)
    assert parse_key(msg.key(), "run2") is None
    assert schema_name(kind) == f"hqm.{kind}"


def test_encoding_is_compact_and_ordered() -> None:
    p = EXAMPLES["control"].encode()
    assert p == (
        b'{"v":5,"type":"control","run_id":"r1","section":"s-1_A","seq":7,"t":12,'
        b'"dt_s":1.0,"headway_s":4.4,"source":"twin"}'
    )


def test_optional_fields_default() -> None:
    d = EXAMPLES["obs"].to_dict()
    del d["headway_s"]
    assert from_dict(d) == Obs(**{**EXAMPLES["obs"].__dict__, "headway_s": 0.0})
    d = EXAMPLES["pred"].to_dict()
    for k in ("forecast_h_s", "forecast_total", "verified_total"):
        del d[k]
    assert decode(json.dumps(d)).forecast_h_s == ()


def test_encode_never_writes_nan() -> None:
    bad = Obs(**{**EXAMPLES["obs"].__dict__, "v_free_kmh": float("nan")})
    with pytest.raises(ValueError):
        bad.encode()


@pytest.mark.parametrize("kind", KINDS)
def test_encoded_validates_against_own_schema(kind: str) -> None:
    schema = json_schema(kind)
    Draft202012Validator.check_schema(schema)
    v = Draft202012Validator(schema)
    v.validate(json.loads(EXAMPLES[kind].encode()))
    assert schema["$id"] == f"hqm.{kind}.v{SCHEMA_VERSION}"
    # the schema knows exactly the fields the decoder knows (a v4 sharded status: its
    # shard field too, which a status at SCHEMA_VERSION leaves out)
    top = EXAMPLES[kind]
    if kind == "status":
        top = replace(top, v=max(READ_VERSIONS), shard={"members": ["a"], "owned": 1})
        v.validate(json.loads(top.encode()))
    if kind == "policy":  # the model-based decision's v5 fields, which the guarded leaves out
        top = replace(top, method="model", model_best_s=3.0, model_gain_s=0.0)
        top = replace(top, model_margin_s=0.5)
    if kind == "params":  # a v5 params of an obs the twin shed work on
        top = replace(top, v=SHED_VERSION, shed=2)
        v.validate(json.loads(top.encode()))
    assert set(schema["properties"]) == set(top.to_dict())


# ----------------------------------------------------------------------------- malformed


def _obs(**changes) -> bytes:
    d = EXAMPLES["obs"].to_dict()
    for k, v in changes.items():
        if v is _DEL:
            del d[k]
        else:
            d[k] = v
    return json.dumps(d).encode()


_DEL = object()

# (id, payload, expected field, expected code)
MALFORMED = [
    ("missing a", _obs(a=_DEL), "a", "missing"),
    ("missing run_id", _obs(run_id=_DEL), "run_id", "missing"),
    ("missing v", _obs(v=_DEL), "v", "missing"),
    ("missing type", _obs(type=_DEL), "type", "missing"),
    ("a is a string", _obs(a="3"), "a", "wrong_type"),
    ("a is a float", _obs(a=3.0), "a", "wrong_type"),
    ("a is a bool", _obs(a=True), "a", "wrong_type"),
    ("seq is null", _obs(seq=None), "seq", "wrong_type"),
    ("dt_s is a string", _obs(dt_s="1"), "dt_s", "wrong_type"),
    ("run_id is a number", _obs(run_id=5), "run_id", "wrong_type"),
    ("v is a string", _obs(v="1"), "v", "wrong_type"),
    (
        "NaN literal",
        _obs().replace(b'"v_free_kmh": 100.0', b'"v_free_kmh": NaN'),
        "v_free_kmh",
        "nan",
    ),
    ("Infinity literal", _obs().replace(b'"L_m": 860.0', b'"L_m": Infinity'), "L_m", "nan"),
    ("-Infinity literal", _obs().replace(b'"L_m": 860.0', b'"L_m": -Infinity'), "L_m", "nan"),
    ("NaN literal in an int", _obs().replace(b'"a": 2', b'"a": NaN'), "a", "nan"),
    ("inf by overflow", _obs().replace(b'"L_m": 860.0', b'"L_m": 1e999'), "L_m", "nan"),
    ("int inf by overflow", _obs().replace(b'"m": 31', b'"m": 1e999'), "m", "nan"),
    ("negative a", _obs(a=-1), "a", "negative"),
    ("negative m", _obs(m=-3), "m", "negative"),
    ("negative seq", _obs(seq=-1), "seq", "negative"),
    ("zero dt_s", _obs(dt_s=0.0), "dt_s", "range"),
    ("b not whole platoons", _obs(b=25), "b", "platoon"),
    ("l zero", _obs(l=0), "l", "range"),
    ("a too large for a float", _obs(a=10**400), "a", "range"),
    ("m = 2**64", _obs(m=2**64), "m", "range"),
    ("t = 10**4000", _obs(t=10**4000), "t", "range"),
    ("L_m = 1e308", _obs(L_m=1e308), "L_m", "range"),
    ("dt_s = 1e-9", _obs(dt_s=1e-9), "dt_s", "range"),
    ("dt_s = 5e-324", _obs(dt_s=5e-324), "dt_s", "range"),
    ("dt_s = 61", _obs(dt_s=61.0), "dt_s", "range"),
    ("v_free 1000 km/h", _obs(v_free_kmh=1000.0), "v_free_kmh", "range"),
    ("long run_id", _obs(run_id="r" * 1000), "run_id", "range"),
    ("unknown version", _obs(v=max(READ_VERSIONS) + 1), "v", "version"),
    ("version zero", _obs(v=0), "v", "version"),
    ("unknown type", _obs(type="weather"), "type", "type"),
    ("type not a string", _obs(type=["obs"]), "type", "type"),
    ("type is an object", _obs(type={"k": 1}), "type", "type"),
    ("unknown field", _obs(speed=3), "speed", "unknown_field"),
    ("not JSON", b"{not json", "<payload>", "not_json"),
    ("empty payload", b"", "<payload>", "not_json"),
    ("bad utf-8", b"\xff\xfe\x00garbage", "<payload>", "not_json"),
    ("truncated", _obs()[:-5], "<payload>", "not_json"),
    ("deeply nested", b"[" * 100_000 + b"]" * 100_000, "<payload>", "not_json"),
    ("JSON array", b"[1, 2]", "<payload>", "wrong_type"),
    ("JSON number", b"3", "<payload>", "wrong_type"),
    ("bad section name (slash)", _obs(section="a/b"), "section", "invalid"),
    ("bad section name (empty)", _obs(section=""), "section", "invalid"),
    ("bad section name (long)", _obs(section="x" * 65), "section", "invalid"),
    ("bad section name (space)", _obs(section="s 1"), "section", "invalid"),
]


@pytest.mark.parametrize(
    ("payload", "fld", "code"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed(payload: bytes, fld: str, code: str) -> None:
    with pytest.raises(MessageError) as ei:
        decode(payload)
    e = ei.value
    assert e.code == code, str(e)
    assert e.field == fld, str(e)
    assert e.reason and str(e)  # a readable message


def test_malformed_other_kinds() -> None:
    cases = [
        ("params", {"rho": 1.5}, "rho", "range"),
        ("params", {"objective": "J3"}, "objective", "invalid"),
        ("params", {"mode": 3}, "mode", "wrong_type"),
        ("policy", {"finite": 1}, "finite", "wrong_type"),
        ("policy", {"delta_star_s": None}, None, None),  # null allowed
        ("policy", {"delta_star_s": -1.0}, "delta_star_s", "negative"),
        ("pred", {"forecast_total": [1.0]}, "forecast_total", "invalid"),
        ("pred", {"forecast_total": [1.0, "x"]}, "forecast_total[1]", "wrong_type"),
        ("pred", {"verified_total": [None, 2.0]}, None, None),
        ("pred", {"forecast_h_s": [60, 300.5]}, "forecast_h_s[1]", "wrong_type"),
        ("pred", {"error": None}, None, None),
        ("status", {"rejected": {"nan": -1}}, "rejected.nan", "negative"),
        ("status", {"events": []}, "events", "wrong_type"),
        ("control", {"headway_s": -0.5}, "headway_s", "negative"),
    ]
    for kind, change, fld, code in cases:
        d = {**EXAMPLES[kind].to_dict(), **change}
        payload = json.dumps(d)
        if code is None:
            assert decode(payload).to_dict() == d
            continue
        with pytest.raises(MessageError) as ei:
            decode(payload)
        assert (ei.value.field, ei.value.code) == (fld, code), (kind, change, str(ei.value))


def test_expected_type_mismatch() -> None:
    with pytest.raises(MessageError) as ei:
        decode(EXAMPLES["pred"].encode(), expected="obs")
    assert (ei.value.field, ei.value.code) == ("type", "type")


def test_schema_rejects_what_decoder_rejects() -> None:
    # Every JSON-parseable malformed obs is rejected by the published schema too, except
    # "b not whole platoons" (a cross-field rule JSON Schema cannot express) and "a is a float"
    # (JSON Schema's "integer" admits 3.0; our decoder is stricter).
    v = Draft202012Validator(json_schema("obs"))
    for name, payload, _, code in MALFORMED:
        try:
            d = json.loads(payload, parse_constant=lambda c: float(c.replace("-", "")))
        except (ValueError, RecursionError):
            continue
        if code in ("platoon", "nan") or name == "a is a float":
            continue  # NaN/inf are not JSON at all; the schema sees only numbers
        assert not v.is_valid(d), name


# ----------------------------------------------------------------------------- properties

finite = st.floats(0.0, 1e6, allow_nan=False, allow_infinity=False)
sections = st.from_regex(r"\A[A-Za-z0-9_\-]{1,64}\Z")


@st.composite
def obs_msgs(draw):
    l = draw(st.integers(1, 20))
    return Obs(
        run_id=draw(st.text(max_size=20)),
        section=draw(sections),
        seq=draw(st.integers(0, 2**53)),
        t=draw(st.integers(0, 2**53)),
        dt_s=draw(st.floats(0.1, 60.0)),
        a=draw(st.integers(0, 10**4)),
        b=l * draw(st.integers(0, 10**4 // l)),
        m=draw(st.integers(0, 10**4)),
        n=draw(st.integers(0, 10**4)),
        l=l,
        v_free_kmh=draw(st.floats(1e-3, 300.0)),
        L_m=draw(st.floats(1e-3, 1e5)),
        headway_s=draw(st.floats(0.0, 60.0)),
    )


@settings(max_examples=100, deadline=None)
@given(obs_msgs())
def test_obs_round_trip_property(msg: Obs) -> None:
    p = msg.encode()
    assert decode(p, expected="obs") == msg
    assert decode(p).encode() == p
    Draft202012Validator(json_schema("obs")).validate(json.loads(p))


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_crash(payload: bytes) -> None:
    try:
        decode(payload)
    except MessageError as e:
        assert e.code in {
            "not_json",
            "missing",
            "wrong_type",
            "nan",
            "negative",
            "platoon",
            "version",
            "type",
            "unknown_field",
            "invalid",
        }


@settings(max_examples=100, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda ch: st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=5), ch, max_size=3),
        max_leaves=10,
    ),
    st.sampled_from(KINDS),
)
def test_arbitrary_values_in_fields_never_crash(value, kind: str) -> None:
    base = EXAMPLES[kind].to_dict()
    for name in base:
        d = {**base, name: value}
        try:
            from_dict(d)
        except MessageError:
            pass


def _state(**changes):
    d = json.loads(EXAMPLES["state"].encode())
    d.update(changes)
    return json.dumps(d).encode()


@pytest.mark.parametrize(
    "changes, field, code",
    [
        ({"v": 1}, "v", "version"),  # state is new in schema version 2
        ({"ring": {"A": [0.0] * ((1 << 20) + 1)}}, "ring.A", "range"),
        ({"ring": {f"c{i}": [] for i in range(17)}}, "ring", "range"),
        ({"config_sha256": "a" * 65}, "config_sha256", "range"),
        ({"rng": "f" * 300}, "rng", "range"),
        ({"l": 101}, "l", "range"),
        ({"forecast": {"hs": [[[[[[[1.0]]]]]]]}}, "forecast.hs[0][0][0][0][0][0]", "range"),
        ({"forecast": {"t": float("nan")}}, "forecast.t", "nan"),
        ({"forecast": [1.0]}, "forecast", "wrong_type"),
    ],
)
def test_state_fields_have_bounds(changes, field, code) -> None:
    with pytest.raises(MessageError) as e:
        decode(_state(**changes))
    assert (e.value.field, e.value.code) == (field, code)


def test_policy_before_v3_still_decodes_and_the_decision_needs_v3() -> None:
    for v in (1, 2):
        old = replace(EXAMPLES["policy"], applied_s=None, decision="", decision_reason="")
        old = replace(old, theta_change=None, string_pass_s=None, v=v)
        b = old.encode()
        assert b.startswith(b'{"v":%d,' % v) and b"applied_s" not in b
        assert decode(b) == old
        d = json.loads(EXAMPLES["policy"].encode())
        d["v"] = v  # an older version carrying the decision's fields
        with pytest.raises(MessageError) as e:
            decode(json.dumps(d))
        assert e.value.field == "applied_s" and "unknown field" in str(e.value)
    new = EXAMPLES["policy"]
    assert new.encode().startswith(b'{"v":5,') and decode(new.encode()) == new
    assert b'"method"' not in new.encode()  # the guarded decision: no v5 field written


def test_policy_v5_model_decision_round_trips_and_is_unknown_before_5() -> None:
    m = replace(
        EXAMPLES["policy"],
        decision="model_gain",
        method="model",
        model_best_s=5.0,
        model_gain_s=0.25,
        model_margin_s=0.1,
    )
    b = m.encode()
    assert b.startswith(b'{"v":5,') and b'"method":"model","model_best_s":5.0' in b
    assert decode(b) == m
    d = json.loads(b)
    d["v"] = 4  # a version-4 policy carrying the model decision's fields
    with pytest.raises(MessageError) as e:
        decode(json.dumps(d))
    assert e.value.field in POLICY_V5 and "unknown field" in str(e.value)
    with pytest.raises(ValueError, match="not in schema version 4"):
        replace(m, v=4).encode()
    d = json.loads(b)
    d["method"] = "guess"
    with pytest.raises(MessageError) as e:
        decode(json.dumps(d))
    assert e.value.field == "method"


def test_schema_accepts_every_version_this_build_reads() -> None:
    """The JSON Schema stored in MCAP validates every version the decoder reads, and rejects a
    field an older version does not have, and a decision that is not whole."""
    schema = Draft202012Validator(json_schema("policy"))
    new = json.loads(EXAMPLES["policy"].encode())
    assert schema.is_valid(new)
    for v in READ_VERSIONS:
        old = replace(EXAMPLES["policy"], applied_s=None, decision="", decision_reason="")
        old = replace(old, theta_change=None, string_pass_s=None, v=v)
        assert schema.is_valid(json.loads(old.encode())), v  # v3: without the decision
        assert decode(old.encode()) == old
        if v < 3:
            assert not schema.is_valid({**new, "v": v})
    partial = {k: x for k, x in new.items() if k != "string_pass_s"}
    assert not schema.is_valid(partial)
    with pytest.raises(MessageError) as e:
        decode(json.dumps(partial))
    assert e.value.field == "string_pass_s"
    pred = Draft202012Validator(json_schema("pred"))
    d = json.loads(EXAMPLES["pred"].encode())
    assert pred.is_valid(d)
    v1 = {k: x for k, x in d.items() if k not in ("forecast_lo", "forecast_hi")}
    assert pred.is_valid({**v1, "v": 1}) and not pred.is_valid({**d, "v": 1})
    for kind in KINDS:
        # the first version that has the type (state is new in 2), without any later field
        first = next((v for v, kinds in sorted(_NEW_TYPES.items()) if kind in kinds), 1)
        one = json.loads(EXAMPLES[kind].encode())
        for newer, by_kind in _NEW_IN.items():
            if newer > first:
                for k in by_kind.get(kind, set()):
                    one.pop(k, None)
        assert Draft202012Validator(json_schema(kind)).is_valid({**one, "v": first}), kind


def test_params_shed_is_v5_and_absent_at_level_0() -> None:
    """A level-0 params encodes exactly as before schema 5 (no shed field); a shed one is v5
    and round-trips; an older version carrying shed is refused naming the field."""
    p = EXAMPLES["params"]
    assert b"shed" not in p.encode() and p.shed == 0
    shed = replace(p, v=SHED_VERSION, shed=3)
    b = shed.encode()
    assert b.startswith(b'{"v":5,') and b'"shed":3' in b and decode(b) == shed
    with pytest.raises(ValueError):
        replace(p, v=4, shed=1).encode()  # shed > 0 at a version before 5
    d = json.loads(b)
    d["v"] = 4
    with pytest.raises(MessageError) as e:
        decode(json.dumps(d))
    assert e.value.field == "shed" and "unknown field" in str(e.value)
    d["v"], d["shed"] = 5, 5
    with pytest.raises(MessageError) as e:
        decode(json.dumps(d))
    assert e.value.field == "shed"
