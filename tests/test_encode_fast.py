"""The compiled writers (messages.encode_values, Message.encode) against the reference encoding
``json`` of ``to_dict()``: the same bytes for every value, or the same error.

Values are drawn wide: None where a field allows it (and where it does not), floats from 5e-324
to 1.8e308 and their negatives, NaN and infinities (json refuses them: so must the writer),
ints up to 2**64, bools where numbers go, unicode and control characters in the strings
(section names included: encoding does not validate), numpy scalars, empty and long tuples,
every schema version (a field a version does not have must be empty, else ValueError), and
the layouts (a policy with and without the decision and the model's fields, a params with
and without a shed level, an obs with and without the roadside unit).
"""

from __future__ import annotations

import math

import numpy as np
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin import messages
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import (
    _ENCODER,
    READ_VERSIONS,
    SHED_VERSION,
    STICKY_FIELDS,
    Control,
    Obs,
    Params,
    Policy,
    Pred,
    Status,
    _value_names,
    decode,
    encode_head,
    encode_values,
    encode_values_head,
    key_of,
    new_memo,
)
from hypothesis import given, settings
from hypothesis import strategies as st

floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1e-300, max_value=1e-300),
    st.sampled_from([0.0, -0.0, 1.0, 0.1, 1e16, 1e-7, 5e-324, 1.7976931348623157e308, 123.0]),
    st.floats(allow_nan=False, allow_infinity=False).map(np.float64),
)
ints = st.one_of(st.integers(0, 10), st.integers(-(2**64), 2**64))
nums = st.one_of(floats, ints, st.booleans())
texts = st.one_of(
    st.text(max_size=12),
    st.sampled_from(["", "r1", "syn-0000", "é€😀", '"\\\n\t\x00', "\u2028\ud7ff"]),
)
# mostly the kind's own type, now and then None, a bool or another type
num_f = st.one_of(floats, floats, ints, st.none())
int_f = st.one_of(ints, ints, ints, st.booleans(), st.none(), floats)
str_f = st.one_of(texts, texts, texts, st.none(), st.integers())
tup_f = st.one_of(
    st.tuples(),
    st.lists(st.one_of(floats, floats, st.none(), ints), max_size=6).map(tuple),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=6).map(tuple),
    st.lists(ints, max_size=4),
)


def _field(name: str, cls: type):
    ann = cls.__dataclass_fields__[name].type
    if "tuple" in ann:
        return tup_f
    if "dict" in ann:
        return st.dictionaries(texts, st.one_of(ints, floats, texts, st.none()), max_size=3)
    if ann.startswith("float"):
        return num_f
    if ann.startswith("int"):
        return int_f
    if ann.startswith("bool"):
        return st.one_of(st.booleans(), st.none(), ints)
    return str_f


def _values(cls: type):
    return st.tuples(*(_field(n, cls) for n in _value_names(cls)))


def _reference(cls: type, v: int, values: tuple) -> bytes | type:
    try:
        return _ENCODER.encode(cls(*values, v=v).to_dict()).encode()
    except (ValueError, TypeError) as e:
        return type(e)


def _fast(cls: type, v: int, values: tuple) -> bytes | type:
    try:
        out = encode_values(cls, v, values)
    except (ValueError, TypeError) as e:
        return type(e)
    assert cls(*values, v=v).encode() == out  # Message.encode is the same writer
    return out


CLASSES = (Pred, Params, Policy, Obs, Control, Status)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(CLASSES).flatmap(lambda c: st.tuples(st.just(c), _values(c))))
def test_writer_gives_json_bytes_or_its_error(case):
    cls, values = case
    for v in READ_VERSIONS:
        assert _fast(cls, v, values) == _reference(cls, v, values), (cls.KIND, v, values)


@settings(max_examples=200, deadline=None)
@given(
    _values(Policy),
    st.sampled_from([None, 0.0, 1.5]),
    st.sampled_from(["", "model"]),
    st.sampled_from([0, 1, 4]),
)
def test_layouts_policy_and_params(values, applied, method, shed):
    """A policy with and without the decision and the model's fields; a params with and
    without a shed level: each layout at each version, against json."""
    names = _value_names(Policy)
    vals = list(values)
    vals[names.index("applied_s")] = applied
    vals[names.index("method")] = method
    pvals = (*values[:6], 1.0, 2, 0.5, 2000.0, 1.2, 3.0, 4, 9, "J2", "fast", "paper", shed)
    for v in READ_VERSIONS:
        assert _fast(Policy, v, tuple(vals)) == _reference(Policy, v, tuple(vals))
        assert _fast(Params, v, pvals) == _reference(Params, v, pvals)


def _fast_head(cls: type, v: int, values: tuple, memo: list | None = None) -> bytes | type:
    try:
        return encode_values_head(cls, v, encode_head(values[:6]), values, memo)
    except (ValueError, TypeError) as e:
        return type(e)


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from((Pred, Params, Policy)).flatmap(lambda c: st.tuples(st.just(c), _values(c))),
    st.sampled_from([None, 0.0, 1.5]),
    st.sampled_from(["", "model"]),
    st.sampled_from([0, 1, 4]),
)
def test_head_written_once_gives_the_same_bytes(case, applied, method, shed):
    """The outputs' six opening fields written once (encode_head) and put into each output
    (encode_values_head): encode_values' bytes or its error, at every version and layout."""
    cls, values = case
    vals = list(values)
    names = _value_names(cls)
    if cls is Policy:
        vals[names.index("applied_s")] = applied
        vals[names.index("method")] = method
    if cls is Params:
        vals[names.index("shed")] = shed
    for v in READ_VERSIONS:
        assert _fast_head(cls, v, tuple(vals)) == _fast(cls, v, tuple(vals)), (cls.KIND, v)


# values a section's memo must never confuse: equal but of another sign (0.0, -0.0), equal
# but of another type (1, True, numpy), the smallest and largest floats, NaN and infinities
EDGE = (
    0.0,
    -0.0,
    1.0,
    1,
    True,
    False,
    np.float64(1.0),
    np.float64(-0.0),
    5e-324,
    -5e-324,
    2.2250738585072014e-308,
    1e16,
    1e-7,
    1.7976931348623157e308,
    -1.5,
    math.inf,
    -math.inf,
    math.nan,
    0.1,
    0.30000000000000004,
    584.4756987727735,
    None,
)


# a few values a section's repeating floats are drawn from: equal ones apart from their sign
# or type, or any of EDGE and the wide floats
POOLS = st.one_of(
    st.sampled_from(
        [
            [0.0, -0.0],
            [-0.0, 0.0, 1.0],
            [1.0, 1],
            [1.0, True, 2.5],
            [np.float64(1.0), 1.0],
            [np.float64(-0.0), 0.0, -0.0],
            [math.nan, 2.5],
            [math.inf, 1.7976931348623157e308, -math.inf],
        ]
    ),
    st.lists(st.one_of(st.sampled_from(EDGE), floats, ints), min_size=1, max_size=3),
)


def _output(cls: type, pool: list):
    """The values of an output, its repeating floats (STICKY_FIELDS) drawn from ``pool`` (a
    few values), so that one section's outputs repeat them, in every layout."""
    names = _value_names(cls)
    sticky = st.sampled_from(pool)
    fields = tuple(sticky if n in STICKY_FIELDS else _field(n, cls) for n in names)

    def layout(vals, applied, method, shed):
        vals = list(vals)
        if cls is Policy:
            vals[names.index("applied_s")] = applied
            vals[names.index("method")] = method
        if cls is Params:
            vals[names.index("shed")] = shed
        return cls, tuple(vals)

    return st.builds(
        layout,
        st.tuples(*fields),
        st.one_of(st.none(), sticky),  # applied_s (None: a policy without the decision)
        st.sampled_from(["", "model"]),
        st.sampled_from([0, 1, 4]),
    )


@settings(max_examples=300, deadline=None)
@given(
    POOLS.flatmap(
        lambda pool: st.lists(
            st.sampled_from((Pred, Params, Policy)).flatmap(lambda c: _output(c, pool)),
            min_size=1,
            max_size=12,
        )
    ),
    st.sampled_from([1, 2, 3, 5]),
)
def test_section_memo_gives_the_message_bytes(outputs, version):
    """A section's outputs in turn through one memo (its floats' texts kept from one output to
    the next), at the versions a twin writes (and params at SHED_VERSION): every payload is
    ``Message(...).encode()``'s and json's bytes, or their error, whatever the memo holds."""
    memo = new_memo()
    for cls, values in outputs:
        v = SHED_VERSION if cls is Params and values[-1] else version
        assert _fast_head(cls, v, values, memo) == _reference(cls, v, values), (cls.KIND, v)


def test_section_memo_keeps_sign_and_type_apart():
    """Equal values of another sign or type after a kept one: each written as itself."""
    memo = new_memo()
    names = _value_names(Params)
    base = list(_values_params())
    for x in (2.5, 2.5, 1.0, 1, True, np.float64(1.0), 1.0, 0.0, -0.0, -0.0, 0.0, -1.0, 1.0):
        vals = list(base)
        for name in ("T_s", "gamma", "rho"):
            vals[names.index(name)] = x
        out = _fast_head(Params, 5, tuple(vals), memo)
        assert out == _reference(Params, 5, tuple(vals)), x
    vals = list(base)
    vals[names.index("rho")] = math.nan  # after the memo held values: still json's error
    assert _fast_head(Params, 5, tuple(vals), memo) is ValueError


def _values_params() -> tuple:
    return (
        "r1",
        "s",
        0,
        1,
        1.0,
        0,
        27.0,
        27,
        0.25,
        3912.25,
        1.5,
        0.5,
        0,
        1,
        "J2",
        "fast",
        "paper",
        4,
    )


def test_twin_outputs_are_the_dataclass_bytes():
    """Every output of a twin run (past the J2 window, where the decision is sure and the
    model is consulted, and with snapshots, at each shed level) decodes to a message whose
    reference encoding is the bytes published."""
    cor = make_corridor(3, 620, seed=3)
    msgs = [(key_of(c.name, "obs"), c.obs(t, "r1").encode()) for t in range(620) for c in cor]
    seen: set[tuple[str, str]] = set()
    for shed in (0, 4):
        core = TwinCore(TwinConfig(snapshot_s=60.0))
        for i, (k, p) in enumerate(msgs):
            for key, out in core.handle(k, p, shed if i > 1500 else 0):
                m = decode(out)
                assert _ENCODER.encode(m.to_dict()).encode() == out, key
                if m.KIND == "policy":
                    seen.add((m.decision, m.method))
    assert ("model_no_gain", "model") in seen or ("model_gain", "model") in seen, seen
    assert any(d == "theta_moving" for d, _ in seen), seen


def test_nan_refused_like_json():
    vals = list(_sample_pred())
    vals[_value_names(Pred).index("m_hat")] = math.nan
    try:
        encode_values(Pred, 5, tuple(vals))
    except ValueError:
        pass
    else:  # pragma: no cover
        raise AssertionError("a NaN was written")


def _sample_pred() -> tuple:
    return (
        "r1",
        "s",
        0,
        1,
        1.0,
        0,
        1.0,
        0.0,
        1,
        0,
        None,
        0.5,
        (60,),
        (1.0,),
        (None,),
        (0.5,),
        (1.5,),
    )


# ------------------------------------------------------------------------- the decoder
_OBS = {
    "v": 5,
    "type": "obs",
    "run_id": "r1",
    "section": "syn-0000",
    "seq": 5,
    "t": 5,
    "dt_s": 1.0,
    "a": 2,
    "b": 10,
    "m": 3,
    "n": 10,
    "l": 10,
    "v_free_kmh": 100.0,
    "L_m": 750.0,
    "headway_s": 0.0,
}
odd = st.one_of(
    st.none(),
    st.booleans(),
    floats,
    ints,
    texts,
    st.lists(st.integers(-2, 5), max_size=3),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
)


def _outcome(d, slow: bool):
    saved = messages._taker
    if slow:  # fault injection (labelled): the compiled checks bypassed, one by one instead
        messages._taker = lambda kind, v: lambda d: None
    try:
        return messages.from_dict(d, "obs")
    except messages.MessageError as e:
        return (e.field, e.reason)
    finally:
        messages._taker = saved


@settings(max_examples=400, deadline=None)
@given(
    st.dictionaries(st.sampled_from([*_OBS, "up_eta_bin_s", "up_eta_a", "x"]), odd, max_size=4),
    st.sets(st.sampled_from(list(_OBS)), max_size=2),
    st.sampled_from(READ_VERSIONS),
)
def test_compiled_checks_decide_as_the_field_checks(changes, dropped, v):
    """An obs with fields changed to odd values, dropped, or unknown ones added, at each
    version: the compiled checks give the same message, or the same error, as the field by
    field checks."""
    d = {**_OBS, "v": v, **changes}
    for k in dropped:
        d.pop(k, None)
    fast, slow = _outcome(d, False), _outcome(d, True)
    assert fast == slow
    if isinstance(fast, Obs):
        assert fast.__dict__ == slow.__dict__
        assert fast.encode() == slow.encode()
