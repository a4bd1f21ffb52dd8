"""Schema 7 states: every array as base64 of little-endian float64. Bit for bit both ways,
every field checked on decode (a malformed array is a MessageError naming it), older states
still decode and restore, and replay writes states as the recording holds them."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.replay.verb import verify
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.forecast import ForecastState
from hqm_twin.twin.messages import (
    _ENCODER,
    READ_VERSIONS,
    STATE_B64_VERSION,
    MessageError,
    State,
    decode,
    f8_array,
    f8_text,
    json_schema,
    key_of,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator


def _stream(n: int, steps: int):
    cor = make_corridor(n, steps, 5)
    return [(key_of(s.name, "obs"), s.obs(t, "r1").encode()) for t in range(steps) for s in cor]


def _states(v: int, steps: int = 400, cfg: TwinConfig | None = None) -> list[bytes]:
    core = TwinCore(cfg or TwinConfig())
    core.write_states_as(v)
    out = []
    for k, p in _stream(1, steps):
        out += [q for ko, q in core.handle(k, p) if ko.endswith("/state")]
    return out


@pytest.fixture(scope="module")
def v7() -> bytes:
    return _states(7)[-1]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=300))
def test_f8_text_round_trips_every_double_bit_for_bit(xs: list[float]) -> None:
    a = np.array(xs, dtype=np.float64)
    text = f8_text(a)
    assert text == base64.b64encode(struct.pack(f"<{len(xs)}d", *xs)).decode()
    back = f8_array(json.loads(json.dumps(text)), "x")
    assert back.tobytes() == a.tobytes()  # -0.0, subnormals, the extremes: the same bits


def test_a_v7_state_is_the_v4_state_in_other_text(v7: bytes) -> None:
    """The same snapshot at 4 and at 7: the same doubles everywhere; v7 is what a twin
    writes, re-encodes to its own bytes and is smaller."""
    p4 = _states(4)[-1]
    s4, s7 = decode(p4), decode(v7)
    assert isinstance(s4, State) and isinstance(s7, State)
    assert (s4.v, s7.v, STATE_B64_VERSION, s7.t) == (4, 7, 7, s4.t)
    assert s7.encode() == v7 and _ENCODER.encode(s7.to_dict()).encode() == v7
    assert TwinCore().state_version == STATE_B64_VERSION
    for name, col in s4.ring.items():
        assert f8_array(s7.ring[name], name).tobytes() == np.array(col).tobytes()
    for name, col in s4.decision_hist.items():
        assert f8_array(s7.decision_hist[name], name).tobytes() == np.array(col).tobytes()
    f4, f7 = ForecastState.from_dict(s4.forecast), ForecastState.from_dict(s7.forecast)
    for a, b in zip(f4.hs, f7.hs, strict=True):
        for name in ("L", "EX", "PRED", "LO", "HI", "VALID", "Z", "ZS"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
        assert (a.H, a.wsum, a.a_lo, a.a_hi, a.nz) == (b.H, b.wsum, b.a_lo, b.a_hi, b.nz)
        assert b.EX.flags.writeable and b.Z.flags.writeable and b.VALID.flags.writeable
    assert np.isinf(f7.hs[1].HI).any() or np.isfinite(f7.hs[1].HI).all()
    assert f7.to_dict(True, True) == s7.forecast and f7.to_dict(True) == s4.forecast
    assert len(v7) < 0.75 * len(p4)


def test_the_json_schema_takes_both_encodings(v7: bytes) -> None:
    val = Draft202012Validator(json_schema("state"))
    assert STATE_B64_VERSION in READ_VERSIONS
    p4 = _states(4)[-1]
    val.validate(json.loads(v7))
    val.validate(json.loads(p4))
    d = json.loads(v7)
    d["ring"]["A"] = [1.0, 2.0]  # a list at 7
    assert not val.is_valid(d)
    d = json.loads(p4)
    d["ring"]["A"] = f8_text([1.0, 2.0])  # base64 below 7
    assert not val.is_valid(d)
    d = json.loads(v7)
    d["forecast"]["hs"][0]["ZS"] = d["forecast"]["hs"][0]["Z"]  # no sorted copy at 7
    assert not val.is_valid(d)


def _bad(v7: bytes, edit) -> MessageError:
    d = json.loads(v7)
    edit(d)
    with pytest.raises(MessageError) as e:
        decode(json.dumps(d).encode())
    return e.value


def _h(d: dict, i: int = 0) -> dict:
    return d["forecast"]["hs"][i]


NAN = base64.b64encode(struct.pack("<3d", 1.0, float("nan"), 2.0)).decode()
INF = base64.b64encode(struct.pack("<2d", 1.0, float("inf"))).decode()
NEG_INF = base64.b64encode(struct.pack("<1d", float("-inf"))).decode()


@pytest.mark.parametrize(
    ("edit", "field", "reason"),
    [
        (lambda d: d["ring"].update(A="AAAA*AAAAAA="), "ring.A", "invalid base64"),
        (lambda d: d["ring"].update(A="AAAAAAAAAAA"), "ring.A", "invalid base64"),
        (lambda d: d["ring"].update(A="AAAAAAAA"), "ring.A", "not whole float64"),
        (lambda d: d["ring"].update(A=NAN), "ring.A", "NaN"),
        (lambda d: d["ring"].update(C=INF), "ring.C", "infinite"),
        (lambda d: d["ring"].update(A=[1.0, 2.0]), "ring.A", "expected a base64 string"),
        (lambda d: d["ring"].update(A="QUFB" * (1 << 22)), "ring.A", "characters of base64"),
        (lambda d: d["decision_hist"].update(t=12), "decision_hist.t", "base64 string"),
        (lambda d: _h(d).update(Z=_h(d)["Z"][:-12]), "forecast.hs[0].Z", "where its shape says"),
        (lambda d: _h(d, 1).update(EX=_h(d)["EX"]), "forecast.hs[1].EX", "where its shape says"),
        (lambda d: _h(d).update(HI=NEG_INF * 2), "forecast.hs[0].HI", "invalid base64"),
        (lambda d: _h(d).update(LO=INF), "forecast.hs[0].LO", "its shape says 60"),
        (
            lambda d: _h(d).update(VALID=f8_text(np.ones(15))),
            "forecast.hs[0].VALID",
            "neither 0 nor 1",
        ),
        (lambda d: _h(d).update(L=""), "forecast.hs[0].L", "no expert"),
        (lambda d: _h(d).update(nz=-1), "forecast.hs[0].nz", "negative"),
        (lambda d: _h(d).update(ZS=_h(d)["Z"]), "forecast.hs[0].ZS", "unknown field"),
        (lambda d: _h(d).pop("window"), "forecast.hs[0].window", "missing"),
        (lambda d: d["forecast"].update(hs=_h(d)), "forecast.hs", "expected a list"),
        (lambda d: d["forecast"].update(lev=None), "forecast.lev", "expected a number"),
    ],
)
def test_a_malformed_v7_array_is_refused_naming_it(v7: bytes, edit, field, reason) -> None:
    e = _bad(v7, edit)
    assert e.kind == "state" and e.field == field and reason in e.reason, e


def test_infinity_only_where_a_fallback_band_puts_it(v7: bytes) -> None:
    def set_hi(d: dict, val: float) -> None:
        hi = np.frombuffer(base64.b64decode(_h(d)["HI"]), "<f8").copy()
        hi[3] = val
        _h(d)["HI"] = f8_text(hi)

    d = json.loads(v7)
    set_hi(d, np.inf)
    assert decode(json.dumps(d).encode()).forecast["hs"][0]["HI"] == _h(d)["HI"]
    e = _bad(v7, lambda d: set_hi(d, -np.inf))
    assert (e.field, e.reason) == ("forecast.hs[0].HI", "infinite values are not allowed")
    e = _bad(v7, lambda d: set_hi(d, np.nan))
    assert (e.field, e.reason) == ("forecast.hs[0].HI", "NaN is not allowed")


@pytest.mark.parametrize("v", [2, 3, 4, 5, 6])
def test_older_states_decode_and_restore_into_a_v7_twin(v: int) -> None:
    """A state of each older version (2-3 full, 4-6 compact, JSON numbers) restores into
    this build and the twin goes on byte for byte — writing its states as the one it was
    restored from was written (a resumed twin's catch-up compares them, and its recording
    keeps one form), every other output as a twin that never stopped."""
    # outputs at 3 (2 with the closed form): a full state is written at that version
    cfg = TwinConfig(decision="closed_form" if v == 2 else "guarded")
    stream = _stream(1, 300)
    ref = TwinCore(cfg)
    ref_all = [(k, q) for kp in stream for k, q in ref.handle(*kp)]
    old = TwinCore(cfg)
    old.write_states_as(v)
    want_all = [(k, q) for kp in stream for k, q in old.handle(*kp)]
    p = [q for k, q in want_all if k.endswith("/state")][1]
    d = json.loads(p)
    d["v"] = v  # 5 and 6 hold states exactly as 4 does (no state field is new in them)
    p = json.dumps(d, separators=(",", ":")).encode()
    s = decode(p)
    assert isinstance(s, State) and s.v == v and isinstance(s.ring["A"], tuple | list)
    core = TwinCore(cfg)
    core.restore(p)
    got = [(k, q) for k, q0 in stream if decode(q0).t > s.t for k, q in core.handle(k, q0)]
    want = [(k, q) for k, q in want_all if decode(q).t > s.t]
    assert got == want
    states = [decode(q).v for k, q in got if k.endswith("/state")]
    assert states == [4 if v >= 4 else v] * 3  # (5 and 6 hold their states as 4 does)
    outputs = [(k, q) for k, q in got if not k.endswith("/state")]
    assert outputs == [(k, q) for k, q in ref_all if not k.endswith("/state") and decode(q).t > s.t]
    # a state restored into a twin told how to write them (replay) does not change that
    told = TwinCore(cfg)
    told.write_states_as(7)
    told.restore(p)
    assert told.state_version == 7


def _record(path: Path, v: int, steps: int = 200) -> Path:
    cfg = TwinConfig(snapshot_s=30.0)
    core = TwinCore(cfg)
    core.write_states_as(v)
    meta = {"hqm.twin": {"config": json.dumps(cfg.to_dict(), sort_keys=True), "seed": "0"}}
    with McapRecorder(path, metadata=meta) as w:
        for i, (k, p) in enumerate(_stream(2, steps)):
            ns = (i + 1) * 1_000_000
            w.write(k, p, ns, ns)
            for j, (ko, po) in enumerate(core.handle(k, p)):
                w.write(ko, po, ns + j + 1, ns + j + 1)
    return path


@pytest.mark.parametrize("v", [4, 7])
def test_replay_writes_states_as_the_recording_holds_them(tmp_path: Path, v: int) -> None:
    r = verify(_record(tmp_path / f"v{v}.mcap", v))
    assert r.identical, r.difference and r.difference.describe()
    assert r.replayed.get("state", 0) >= 10 or sum(r.replayed.values()) > 1000


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@st.composite
def forecast_states(draw) -> ForecastState:
    from hqm_twin.twin.forecast import HorizonState

    K = draw(st.integers(1, 6))
    hs = []
    for _ in range(draw(st.integers(1, 3))):
        H, window = draw(st.integers(1, 5)), draw(st.integers(1, 9))
        nz = draw(st.integers(0, 20))
        n = min(nz, window)

        def arr(m: int, elems=finite) -> np.ndarray:
            return np.array(draw(st.lists(elems, min_size=m, max_size=m)), dtype=np.float64)

        z = np.zeros(window)
        z[:n] = arr(n)
        zs = np.zeros(window)
        zs[:n] = np.sort(z[:n], kind="stable")
        hs.append(
            HorizonState(
                H=H,
                L=arr(K),
                wsum=draw(finite),
                EX=arr(H * K).reshape(H, K),
                PRED=arr(H),
                LO=arr(H),
                HI=arr(H, st.one_of(finite, st.just(np.inf))),
                VALID=np.array(
                    draw(st.lists(st.booleans(), min_size=2 * H, max_size=2 * H))
                ).reshape(H, 2),
                a_lo=draw(finite),
                a_hi=draw(finite),
                Z=z,
                ZS=zs,
                nz=nz,
            )
        )
    t = draw(st.integers(-1, 10**9))
    return ForecastState(t, *(draw(finite) for _ in range(5)), hs=hs)


@settings(max_examples=100, deadline=None)
@given(forecast_states())
def test_a_forecast_state_round_trips_through_a_v7_state_bit_for_bit(fc: ForecastState) -> None:
    """Any forecast state (any shape, -0.0, subnormals, +inf band edges): to_dict(b64), JSON,
    the v7 field checks, from_dict: the same arrays, bit for bit, the sorted copy rebuilt."""
    from hqm_twin.twin.messages import _check_forecast64

    d = json.loads(_ENCODER.encode(fc.to_dict(True, True)))
    _check_forecast64("state", "forecast", d)
    back = ForecastState.from_dict(d)
    assert (back.t, back.ew_a, back.lev_w) == (fc.t, fc.ew_a, fc.lev_w)
    for a, b in zip(fc.hs, back.hs, strict=True):
        for name in ("L", "EX", "PRED", "LO", "HI", "VALID", "Z", "ZS"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
        assert (a.H, a.nz, a.wsum, a.a_lo, a.a_hi) == (b.H, b.nz, b.wsum, b.a_lo, b.a_hi)


def test_the_compiled_base64_is_binascii_byte_for_byte() -> None:
    """twin/b64.py (what a twin writes with) against messages.f8_text / u1_text (binascii),
    around the small-array switch and every tail length (n bytes mod 3)."""
    from hqm_twin.twin import b64
    from hqm_twin.twin.messages import u1_text

    rng = np.random.default_rng(7)
    for n in [0, 1, 2, 3, 4, 5, 255, 256, 257, 1000, 6940, 7200, 20_001]:
        x = rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n)
        x[: n // 7] = rng.choice([0.0, -0.0, 5e-324, -np.inf, np.inf, 1.7976931348623157e308])
        assert b64.f8_text(x) == f8_text(x) and type(b64.f8_text(x)) is type(f8_text(x))
        flags = rng.integers(0, 2, 3 * n + 1).astype(bool)
        assert b64.u1_text(flags) == u1_text(flags)
    for m in range(b64.SMALL - 9, b64.SMALL + 9):  # every tail at the switch
        raw = rng.integers(0, 256, m, dtype=np.uint8)
        assert b64._text(raw) == base64.b64encode(raw.tobytes()).decode()
    ex = rng.standard_normal((300, 21))  # a 2-D ring, row-major
    assert b64.f8_text(ex) == f8_text(ex) == f8_text(ex.reshape(-1))
    assert b64.f8_text(ex[::2]) == f8_text(np.ascontiguousarray(ex[::2]))  # a strided view


def test_the_history_window_is_read_across_the_ring_wrap() -> None:
    from hqm_twin.twin.snapshot import _window

    rng = np.random.default_rng(1)
    for size in (5, 8, 64):
        col = rng.standard_normal(size)
        for t in range(3 * size):
            for n in range(1, min(t + 1, size) + 1):
                idx = np.arange(t - n + 1, t + 1) % size
                assert _window(col, size, t, n).tobytes() == col[idx].tobytes(), (size, t, n)


def test_resume_from_a_v7_state_past_the_ring_wrap_is_byte_identical() -> None:
    """The history ring (2048 steps) has wrapped: the window a v7 state holds is cut across
    the ring's end, and the twin restored from it goes on byte for byte."""
    cfg = TwinConfig(snapshot_s=300.0)
    stream = _stream(1, 2400)
    ref = TwinCore(cfg)
    out = [(k, q) for kp in stream for k, q in ref.handle(*kp)]
    size = next(iter(ref.sections.values())).trainer.ring.size
    s = [decode(q) for k, q in out if k.endswith("/state")][-1]
    assert s.v == 7 and s.t > size and (s.t + 1) % size < 900  # its window wraps
    core = TwinCore(cfg)
    core.restore(s.encode())
    got = [(k, q) for k, q0 in stream if decode(q0).t > s.t for k, q in core.handle(k, q0)]
    assert got and got == [(k, q) for k, q in out if decode(q).t > s.t]
