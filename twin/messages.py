"""The message schema: every payload that crosses zenoh or lands in MCAP.

One module, imported by every part. Payloads are compact JSON objects, each type with a
version and a JSON Schema (:func:`json_schema`), so any MCAP tool decodes a recording
without our code. Time inside a payload is the simulation step ``t`` and ``dt_s``; no
wall-clock time ever enters a payload (that is what makes replay bit-identical).

Units: counts are vehicles (``n`` and ``n_hat`` count CAVs as vehicles, not as non-CAV
equivalents); speeds km/h; capacities veh/h; times s. Field names carry their unit.

Decoding validates everything and raises one error type, :class:`MessageError`, whose
``field`` and ``reason`` name what was wrong (missing, wrong type, NaN/inf, negative count,
b not whole platoons, unknown version, unknown type ...).
"""

from __future__ import annotations

import base64
import binascii
import functools
import json
import math
import re
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

from hqm_twin.twin.errors import HqmError

SCHEMA_VERSION = 5  # what this build writes (2: pred.forecast_lo / forecast_hi, state;
# 3: the twin's headway decision in policy: applied_s, decision, decision_reason, ...;
# 4: obs.up_eta_*: the approach's vehicles by time to the section entrance; status.shard: a
# sharded twin's owners, handoffs, takeovers and lag; states with compact forecast rings;
# 5: the model-based headway decision in policy: method, model_best_s, model_gain_s, ...;
# params.shed, the overload level applied to that obs (bus/twin_service.py; absent = 0, the
# full search, so a level-0 params encodes exactly as before), and status.load: the live twin's
# lag, backlog, current level and obs per level)
READ_VERSIONS = (1, 2, 3, 4, 5, 6, 7)  # what it reads: recordings made before still decode
SHED_VERSION = 5  # params with shed > 0, and status with load, are written at this version
# 6: status.drops, the obs the live twin dropped at its full inbox (bus/drops.py): a status
# that reports some is written at this version, one with none stays at SHED_VERSION
DROPS_VERSION = 6
OBS_UP_ETA = ("up_eta_bin_s", "up_eta_a", "up_eta_b")  # v4, optional: all or none
STATE_COMPACT_VERSION = 4  # a state of version 4: the forecast's score rings compact (no new
# field: the filled part of each ring and no sorted copy, twin/forecast.py); a twin writes its
# states at 4, replay of an older recording writes them as the recording holds them
# 7: a state whose numeric arrays are base64 text (no new field): every ``ring`` and
# ``decision_hist`` column and every array of ``forecast`` is the base64 (RFC 4648, padded) of
# its values as little-endian IEEE-754 float64 (``VALID``: one byte 0/1 per entry), layout in
# :func:`_check_forecast64` and the JSON Schema; a twin writes its states at 7, replay of an
# older recording writes them as the recording holds them (2-3 full, 4 compact)
STATE_B64_VERSION = 7
POLICY_V3 = ("applied_s", "decision", "decision_reason", "theta_change", "string_pass_s")
POLICY_V5 = ("method", "model_best_s", "model_gain_s", "model_margin_s")  # all or none
# the fields a version does not know (a v1 payload carrying them is rejected as unknown)
_NEW_IN: dict[int, dict[str, set[str]]] = {
    2: {"pred": {"forecast_lo", "forecast_hi"}},
    3: {"policy": set(POLICY_V3), "state": {"decision_hist"}},
    4: {"obs": set(OBS_UP_ETA), "status": {"shard"}},
    5: {"policy": set(POLICY_V5), "params": {"shed"}, "status": {"load"}},
    6: {"status": {"drops"}},
    7: {},  # a new encoding of the state's arrays, no new field
}
# the message types a version does not know: the snapshot (``state``) is new in version 2, so
# a v1 ``state`` payload is refused (no v1 build wrote one); the other types are in every version
_NEW_TYPES: dict[int, set[str]] = {2: {"state"}}
# Physical and representational limits (DESIGN.md: every field has a range). A value outside
# its range is rejected naming the field, so no finite absurdity (m = 2**64, t = 10**4000,
# dt_s = 5e-324) reaches the model: counts fit a float exactly, times fit a double exactly.
MAX_SAFE_INT = 2**53  # t, seq and every counter: exact in a JSON reader's double
MAX_COUNT = 10_000  # vehicles per step or on a section (a few thousand at most on a real road)
MAX_PLATOON = 100  # vehicles in one platoon
DT_MIN_S, DT_MAX_S = 0.1, 60.0  # the step length a twin accepts
MAX_SPEED_KMH = 300.0
MAX_LENGTH_M = 100_000.0  # a section is at most 100 km
MAX_HEADWAY_S = 600.0  # as a scenario's headway_s
MAX_STR = 256  # run_id, reason, source, role: characters
MAX_CONFIG = 65_536  # announce.config (a TwinConfig as JSON): characters
# state (a snapshot): its history columns and its forecast state are big, and bounded too
MAX_HISTORY = 1 << 20  # steps per history column (the trainer's MAX_RING)
MAX_COLUMNS = 16  # history columns in a snapshot
MAX_TREE = 1 << 22  # numbers in a snapshot's forecast state (score rings of 7200 per horizon)
MAX_UP_BINS = 64  # obs.up_eta_a / up_eta_b: bins of time to the section entrance
MAX_DEPTH = 6  # nesting of a snapshot's forecast state (hs[i].EX[s][k]: 5)
MAX_HORIZONS = 64  # forecast horizons in a snapshot (v7)
MAX_EXPERTS = 4096  # forecast experts per horizon in a snapshot (v7; 21 at grid_step 0.2)
MAX_WINDOW = 1 << 22  # a forecast score ring's length (v7; as ForecastState.from_dict)
SECTION_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
KINDS = ("obs", "pred", "params", "policy", "control", "status", "announce", "state")


class MessageError(HqmError, ValueError):
    """A payload that is not a valid message. ``field`` names the culprit, ``reason`` says why."""

    def __init__(self, field: str, reason: str, kind: str | None = None) -> None:
        self.field = field
        self.reason = reason
        self.kind = kind
        where = f"{kind}." if kind else ""
        super().__init__(f"{where}{field}: {reason}")

    @property
    def code(self) -> str:
        """A short stable reason code for counters: e.g. ``missing``, ``nan``, ``version``."""
        r = self.reason
        for key, code in (
            ("not JSON", "not_json"),
            ("missing", "missing"),
            ("unknown version", "version"),
            ("unknown message type", "type"),
            ("NaN", "nan"),
            ("infinite", "nan"),
            ("negative", "negative"),
            ("whole platoons", "platoon"),
            ("above the maximum", "range"),
            ("below the minimum", "range"),
            ("characters of text", "range"),
            # value errors whose text says "expected": not a wrong type
            ("message type", "type"),
            ("characters of", "invalid"),
            ("expected one of", "invalid"),
            ("one per horizon", "invalid"),
            ("expected", "wrong_type"),
            ("unknown field", "unknown_field"),
        ):
            if key in r:
                return code
        return "invalid"


# --------------------------------------------------------------------------- field specs
# kind: "int", "num", "str", "bool", "section", "num?" (number or null), "nums" (list of
# numbers), "nums?" (list of number-or-null), "ints", "counts" (object str -> int >= 0),
# "cols" (object str -> list of numbers, a snapshot's history), "tree" (bounded JSON object)


@dataclass(frozen=True)
class _F:
    name: str
    kind: str
    minimum: float | None = None
    exclusive_minimum: float | None = None
    maximum: float | None = None
    enum: tuple[str, ...] | None = None
    doc: str = ""
    max_len: int = MAX_STR  # "str" fields: characters
    max_items: int | None = None  # list fields: entries (minimum / maximum then bound each)


_COMMON = (
    _F("v", "int", doc="schema version"),
    _F("type", "str", doc="message type"),
    _F("run_id", "str", doc="the run this message belongs to (the publisher's run)"),
    _F("section", "section", doc="section name, the <section> of hqm/<section>/<kind>"),
    _F("seq", "int", minimum=0, doc="per-publisher, per-section sequence number"),
    _F("t", "int", minimum=0, doc="simulation step"),
    _F("dt_s", "num", minimum=DT_MIN_S, maximum=DT_MAX_S, doc="step length [s]"),
)

_SPECS: dict[str, tuple[_F, ...]] = {
    "obs": (
        _F("a", "int", 0, None, MAX_COUNT, doc="non-CAVs that entered the section in step t [veh]"),
        _F("b", "int", 0, None, MAX_COUNT, doc="CAVs that entered in step t [veh], whole platoons"),
        _F("m", "int", 0, None, MAX_COUNT, doc="non-CAVs on the section at the end of t [veh]"),
        _F("n", "int", 0, None, MAX_COUNT, doc="CAVs on the section at the end of t [veh]"),
        _F("l", "int", 1, None, MAX_PLATOON, doc="platoon size [veh]"),
        _F("v_free_kmh", "num", None, 0, MAX_SPEED_KMH, doc="current free-flow speed [km/h]"),
        _F("L_m", "num", None, 0, MAX_LENGTH_M, doc="section length [m]"),
        _F("headway_s", "num", 0, None, MAX_HEADWAY_S, doc="platoon headway applied [s]; 0=off"),
        # v4, optional, all three or none: what a roadside unit on the approach sees at the end
        # of t (positions and speeds then, nothing later)
        _F(
            "up_eta_bin_s",
            "num",
            exclusive_minimum=0,
            maximum=DT_MAX_S,
            doc="v4: width of the up_eta bins [s]",
        ),
        _F(
            "up_eta_a",
            "ints",
            minimum=0,
            maximum=MAX_COUNT,
            max_items=MAX_UP_BINS,
            doc="v4: non-CAVs on the approach whose distance to the section / own speed is in "
            "[k, k+1) bins; as many bins as the approach reaches at the free-flow speed [veh]",
        ),
        _F(
            "up_eta_b",
            "ints",
            minimum=0,
            maximum=MAX_COUNT,
            max_items=MAX_UP_BINS,
            doc="v4: CAVs likewise (vehicles, not platoons) [veh]",
        ),
    ),
    "pred": (
        _F("obs_seq", "int", minimum=0, doc="seq of the obs this answers"),
        _F("m_hat", "num", minimum=0, doc="nowcast of m [veh]"),
        _F("n_hat", "num", minimum=0, doc="nowcast of n [veh] (CAVs as vehicles)"),
        _F("m", "int", minimum=0, doc="observed m [veh]"),
        _F("n", "int", minimum=0, doc="observed n [veh]"),
        _F("error", "num?", minimum=0, doc="|(m_hat+n_hat)-(m+n)|/(m+n); null when m+n=0"),
        _F("cost", "num", minimum=0, doc="the trainer's cost J at theta*(t)"),
        _F("forecast_h_s", "ints", doc="forecast horizons [s]"),
        _F("forecast_total", "nums", doc="m+n forecast for t+H issued at t [veh]"),
        _F("verified_total", "nums?", doc="hindcast: m+n for t from t-H, inflows that came"),
        _F("forecast_lo", "nums", doc="v2: lower end of the central 90 % interval for t+H [veh]"),
        _F("forecast_hi", "nums", doc="v2: upper end of the central 90 % interval for t+H [veh]"),
    ),
    "params": (
        _F("obs_seq", "int", minimum=0),
        _F("T_s", "num", exclusive_minimum=0, doc="traverse time [s]"),
        _F("T_steps", "int", minimum=1, doc="traverse time [steps]"),
        _F("rho", "num", minimum=0, maximum=1, doc="non-CAV priority"),
        _F("F_veh_per_h", "num", exclusive_minimum=0, doc="bottleneck capacity [veh/h]"),
        _F("gamma", "num", minimum=1, doc="CAV scaling factor"),
        _F("cost", "num", minimum=0, doc="J(t; theta*)"),
        _F("iterations", "int", minimum=0, doc="moves made by the search this step"),
        _F("evaluations", "int", minimum=0, doc="candidate evaluations this step"),
        _F("objective", "str", enum=("J1", "J2"), doc="stationary J1 or discounted J2"),
        _F("mode", "str", enum=("fast", "exact"), doc="windowed or full-history cost"),
        _F("rule", "str", enum=("paper", "work_conserving"), doc="discharge rule"),
        _F(
            "shed",
            "int",
            minimum=0,
            maximum=4,
            doc="v5, the overload level applied to this obs (0 or absent: full search; 1: one "
            "move at most; 2: theta held on a quiet section; 3: theta held; 4: theta held, "
            "persistence forecast, decision from the window's ends)",
        ),
    ),
    "policy": (
        _F("obs_seq", "int", minimum=0),
        _F("delta_star_s", "num?", minimum=0, doc="Delta* = (l/gamma)/(F-b) [s]; null if none"),
        _F("finite", "bool", doc="false when F <= b: no finite headway clears the bottleneck"),
        _F("reason", "str", doc="why delta_star_s is null, else empty"),
        _F("b_veh_per_h", "num", minimum=0, doc="measured CAV inflow used [veh/h]"),
        _F("F_veh_per_h", "num", exclusive_minimum=0),
        _F("gamma", "num", minimum=1),
        _F("l", "int", minimum=1),
        # v3: the decision (absent before)
        _F("applied_s", "num", minimum=0, doc="v3: headway the twin applies [s] (0: none)"),
        _F(
            "decision",
            "str",
            enum=(
                "sure",
                "warm_up",
                "theta_moving",
                "F_le_b",
                "below_string_passing_time",
                "model_gain",
                "model_no_gain",
            ),
            doc="v3: sure = applied_s is delta_star_s; else why the twin keeps 0 "
            "(v5, method model: model_gain = applied_s is model_best_s, model_no_gain = 0)",
        ),
        _F("decision_reason", "str", doc="v3: the decision in words (empty when sure)"),
        _F("theta_change", "num?", minimum=0, doc="v3: max relative change of F, gamma"),
        _F("string_pass_s", "num", minimum=0, doc="v3: a platoon's own passing time [s]"),
        # v5: the model-based decision (absent before, and from the guarded decision)
        _F("method", "str", enum=("model",), doc="v5: how applied_s was chosen"),
        _F("model_best_s", "num", minimum=0, doc="v5: candidate of least predicted delay [s]"),
        _F("model_gain_s", "num", doc="v5: its predicted saving vs 0 [s per vehicle]"),
        _F("model_margin_s", "num", minimum=0, doc="v5: the saving it must exceed [s/veh]"),
    ),
    "control": (
        _F("headway_s", "num", 0, None, MAX_HEADWAY_S, doc="headway the controller must apply [s]"),
        _F("source", "str", doc="who set it: twin or user"),
    ),
    "status": (
        _F("role", "str", doc="who publishes it: twin (the only role that sends status)"),
        _F("sections", "int", minimum=0, doc="sections served"),
        _F("received", "int", minimum=0, doc="samples received"),
        _F("accepted", "int", minimum=0, doc="obs accepted and trained on"),
        _F("rejected", "counts", doc="rejected samples by reason"),
        _F("events", "counts", doc="handled stream events by kind (gap, restart ...)"),
        _F(
            "shard",
            "tree",
            doc="v4, a sharded twin (hqm twin --shard): members it sees, sections it owns, "
            "handoffs, takeovers, late and suppressed outputs, lag",
            max_len=1 << 16,
        ),
        _F(
            "load",
            "tree",
            doc="v5, the live twin's load: lag_s (the oldest sample waiting), backlog "
            "(samples waiting), level (the shed level now), shed (obs per level applied)",
            max_len=1 << 16,
        ),
        _F(
            "drops",
            "tree",
            doc="v6, the obs the live twin dropped at its full inbox since its last status: "
            "ranges {section: [[run_id, first seq, last seq], ...]}, obs (obs listed in the "
            "ranges of every status so far), unlisted (drops it could not list); absent when "
            "none (bus/drops.py)",
            max_len=1 << 16,
        ),
    ),
    "announce": (
        _F("role", "str", doc="who announces itself: twin"),
        _F("hqm_version", "str", doc="hqm-twin version of the announcing process"),
        _F("key_expr", "str", doc="the obs key expression it serves"),
        _F("seed", "int", minimum=0, doc="seed of the trainer's draws"),
        _F(
            "config",
            "str",
            doc="its complete config (TwinConfig) as a JSON object in a string",
            max_len=MAX_CONFIG,
        ),
    ),
    "state": (
        _F("obs_seq", "int", minimum=0, doc="seq of the last obs the section accepted"),
        _F("out_seq", "int", minimum=0, doc="seq the section's next outputs get"),
        _F("l", "int", 1, None, MAX_PLATOON, doc="platoon size [veh]"),
        _F("last_total", "int", 0, None, 2 * MAX_COUNT, doc="m+n of the last obs [veh] (gaps)"),
        _F("accepted", "int", minimum=0, doc="obs the section accepted so far"),
        _F("config_sha256", "str", doc="sha256 of the twin config (canonical JSON)", max_len=64),
        _F("theta0", "nums", doc="the trainer's start theta (T_s, rho, F_veh_per_h, gamma)"),
        _F("trainer_t", "int", minimum=-1, doc="the trainer's internal step (-1: none yet)"),
        _F("T_steps", "int", 1, None, MAX_HISTORY, doc="theta*: traverse time [steps]"),
        _F("rho", "num", minimum=0, maximum=1, doc="theta*: non-CAV priority"),
        _F("F_veh_per_h", "num", exclusive_minimum=0, doc="theta*: capacity [veh/h]"),
        _F("gamma", "num", minimum=1, doc="theta*: CAV scaling factor"),
        _F("ring_size", "int", 1, None, MAX_HISTORY, doc="length of the trainer's history ring"),
        _F(
            "ring",
            "cols",
            doc="history columns; each list holds the last len steps, ending at trainer_t",
            max_len=MAX_HISTORY,
        ),
        _F("rng", "str", doc="the section generator: PCG64 state:inc:has_uint32:uinteger (hex)"),
        _F(
            "forecast",
            "tree",
            doc="the published forecast's state (ForecastState.to_dict); {} for hold_mean",
            max_len=MAX_TREE,
        ),
        _F(
            "decision_hist",
            "cols",
            doc="the guarded decision's window: t, F_veh_per_h and gamma of its last steps",
            max_len=MAX_HISTORY,
        ),
    ),
}

_INT_KINDS_BOOL_SAFE = True  # bools are not ints in our schema (JSON true is not 1)


def _check_num(kind: str, name: str, x: Any, f: _F) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise MessageError(name, f"expected a number, got {type(x).__name__}", kind)
    if isinstance(x, float):
        if math.isnan(x):
            raise MessageError(name, "NaN is not allowed", kind)
        if math.isinf(x):
            raise MessageError(name, "infinite values are not allowed", kind)
    _check_range(kind, name, x, f)
    return x


def _check_range(kind: str, name: str, x: float, f: _F) -> None:
    if f.minimum is not None and x < f.minimum:
        what = "negative" if x < 0 else "below the minimum:"
        raise MessageError(name, f"{what} value {x!r} (must be >= {f.minimum})", kind)
    if f.exclusive_minimum is not None and x <= f.exclusive_minimum:
        what = "negative or zero" if x <= 0 else "below the minimum:"
        raise MessageError(name, f"{what} value {x!r} (must be > {f.exclusive_minimum})", kind)
    if f.maximum is not None and x > f.maximum:
        shown = repr(x) if len(repr(x)) <= 40 else f"of {len(str(x))} digits"
        raise MessageError(name, f"value {shown} above the maximum {f.maximum}", kind)


def _validate_field(kind: str, f: _F, x: Any) -> Any:
    name, k = f.name, f.kind
    if k == "int":
        if isinstance(x, bool) or not isinstance(x, int):
            if isinstance(x, float) and math.isnan(x):
                raise MessageError(name, "NaN is not allowed", kind)
            if isinstance(x, float) and math.isinf(x):
                raise MessageError(name, "infinite values are not allowed", kind)
            raise MessageError(name, f"expected an integer, got {type(x).__name__}", kind)
        _check_range(kind, name, x, f)
        if f.maximum is None and x > MAX_SAFE_INT:  # every integer fits a double exactly
            raise MessageError(name, f"value above the maximum 2**53 ({len(str(x))} digits)", kind)
        return x
    if k == "num":
        return _check_num(kind, name, x, f)
    if k == "num?":
        return None if x is None else _check_num(kind, name, x, f)
    if k in ("str", "section"):
        if not isinstance(x, str):
            raise MessageError(name, f"expected a string, got {type(x).__name__}", kind)
        if len(x) > f.max_len:
            raise MessageError(name, f"{len(x)} characters of text, above {f.max_len}", kind)
        if k == "section" and not SECTION_RE.match(x):
            raise MessageError(name, "expected 1-64 characters of [A-Za-z0-9_-]", kind)
        if f.enum is not None and x not in f.enum:
            raise MessageError(name, f"expected one of {list(f.enum)}, got {x!r}", kind)
        return x
    if k == "bool":
        if not isinstance(x, bool):
            raise MessageError(name, f"expected a boolean, got {type(x).__name__}", kind)
        return x
    if k in ("nums", "nums?", "ints"):
        if not isinstance(x, list):
            raise MessageError(name, f"expected a list, got {type(x).__name__}", kind)
        if f.max_items is not None and len(x) > f.max_items:
            raise MessageError(name, f"{len(x)} entries, above the maximum {f.max_items}", kind)
        out = []
        bounds: dict[str, Any] = {}
        if f.max_items is not None:  # a bounded list bounds its entries too
            bounds = {"minimum": f.minimum, "maximum": f.maximum}
        for i, e in enumerate(x):
            sub = _F(f"{name}[{i}]", {"nums": "num", "nums?": "num?", "ints": "int"}[k], **bounds)
            out.append(_validate_field(kind, sub, e))
        return tuple(out)
    if k == "cols":
        if not isinstance(x, dict):
            raise MessageError(name, f"expected an object, got {type(x).__name__}", kind)
        if len(x) > MAX_COLUMNS:
            raise MessageError(name, f"{len(x)} columns, above the maximum {MAX_COLUMNS}", kind)
        out_cols: dict[str, list[float]] = {}
        for key, e in x.items():
            if len(key) > 16:
                raise MessageError(name, f"{len(key)} characters of text, above 16", kind)
            if isinstance(e, list) and len(e) > f.max_len:
                raise MessageError(
                    f"{name}.{key}", f"{len(e)} entries, above the maximum {f.max_len}", kind
                )
            out_cols[key] = list(_validate_field(kind, _F(f"{name}.{key}", "nums"), e))
        return out_cols
    if k == "tree":
        if not isinstance(x, dict):
            raise MessageError(name, f"expected an object, got {type(x).__name__}", kind)
        budget = [f.max_len]  # numbers, strings and containers
        _check_tree(kind, name, x, 0, budget)
        return x
    if k == "cols64":
        if not isinstance(x, dict):
            raise MessageError(name, f"expected an object, got {type(x).__name__}", kind)
        if len(x) > MAX_COLUMNS:
            raise MessageError(name, f"{len(x)} columns, above the maximum {MAX_COLUMNS}", kind)
        for key, e in x.items():
            if len(key) > 16:
                raise MessageError(name, f"{len(key)} characters of text, above 16", kind)
            f8_array(e, f"{name}.{key}", kind, max_n=f.max_len)
        return dict(x)
    if k == "fc64":
        if not isinstance(x, dict):
            raise MessageError(name, f"expected an object, got {type(x).__name__}", kind)
        if x:
            _check_forecast64(kind, name, x)
        return x
    if k == "counts":
        if not isinstance(x, dict):
            raise MessageError(name, f"expected an object, got {type(x).__name__}", kind)
        for key, e in x.items():
            _validate_field(kind, _F(f"{name}.{key}", "int", minimum=0), e)
        return dict(sorted(x.items()))
    raise AssertionError(k)  # pragma: no cover


def _fast_check(f: _F) -> Any:
    """A quick test that a value passes ``f`` unchanged (or, for lists, as a tuple): True for
    every common valid value, never True for an invalid one. Anything else (an invalid value,
    an unusual type, the kinds without a fast test) goes through :func:`_validate_field`, which
    raises the exact error or returns what the fast test declined. Decoding is on the twin's
    hot path (one obs per section per step) and on every read-back of a recording."""
    k = f.kind
    inf = math.inf
    lo = -inf if f.minimum is None else f.minimum
    xlo = -inf if f.exclusive_minimum is None else f.exclusive_minimum
    if k == "int":
        hi_i = MAX_SAFE_INT if f.maximum is None else f.maximum

        def ok_int(x: Any) -> bool:
            return type(x) is int and lo <= x <= hi_i and x > xlo

        return ok_int
    if k in ("nums", "nums?", "ints"):
        # as _validate_field: a bounded list (max_items) bounds its entries too
        if f.max_items is None:
            sub = _F(f.name, {"nums": "num", "nums?": "num?", "ints": "int"}[k])
        else:
            sub = _F(
                f.name,
                {"nums": "num", "nums?": "num?", "ints": "int"}[k],
                minimum=f.minimum,
                maximum=f.maximum,
            )
        ok_e = _fast_check(sub)
        n_max = math.inf if f.max_items is None else f.max_items

        def ok_list(x: Any) -> bool:
            return type(x) is list and len(x) <= n_max and all(ok_e(e) for e in x)

        return ok_list
    if k in ("num", "num?"):
        hi = inf if f.maximum is None else f.maximum
        nullable = k.endswith("?")

        def ok_num(x: Any) -> bool:  # NaN fails every comparison
            if x is None:
                return nullable
            t = type(x)
            return (t is float or t is int) and lo <= x <= hi and x > xlo and -inf < x < inf

        return ok_num
    if k in ("str", "section"):
        n, enum, sec = f.max_len, f.enum, k == "section"

        def ok_str(x: Any) -> bool:
            return (
                type(x) is str
                and len(x) <= n
                and (enum is None or x in enum)
                and (not sec or SECTION_RE.match(x) is not None)
            )

        return ok_str
    if k == "bool":
        return lambda x: type(x) is bool
    return None  # cols, tree, counts: always the full check


def _check_tree(kind: str, name: str, x: Any, depth: int, budget: list[int]) -> None:
    """A JSON tree of bounded size and depth whose numbers are finite (null allowed: the
    forecast state writes an infinite band edge as null)."""
    if depth > MAX_DEPTH:
        raise MessageError(name, f"nested deeper than {MAX_DEPTH}, above the maximum", kind)
    budget[0] -= 1
    if budget[0] < 0:
        raise MessageError(name, f"entries above the maximum {MAX_TREE} of a snapshot", kind)
    if x is None or isinstance(x, bool):
        return
    if isinstance(x, int | float):
        if isinstance(x, float) and math.isnan(x):
            raise MessageError(name, "NaN is not allowed", kind)
        if isinstance(x, float) and math.isinf(x):
            raise MessageError(name, "infinite values are not allowed", kind)
        if isinstance(x, int) and abs(x) > MAX_SAFE_INT:
            raise MessageError(name, f"value above the maximum 2**53 ({len(str(x))} digits)", kind)
        return
    if isinstance(x, str):
        if len(x) > MAX_STR:
            raise MessageError(name, f"{len(x)} characters of text, above {MAX_STR}", kind)
        return
    if isinstance(x, list):
        budget[0] -= len(x)  # a long list is refused before it is walked
        if budget[0] < 0:
            raise MessageError(name, f"entries above the maximum {MAX_TREE} of a snapshot", kind)
        budget[0] += len(x)
        for i, e in enumerate(x):
            _check_tree(kind, f"{name}[{i}]", e, depth + 1, budget)
        return
    if isinstance(x, dict):
        for key, e in x.items():
            if len(key) > 64:
                raise MessageError(name, f"{len(key)} characters of text, above 64", kind)
            _check_tree(kind, f"{name}.{key}", e, depth + 1, budget)
        return
    raise MessageError(name, f"expected JSON, got {type(x).__name__}", kind)  # pragma: no cover


# ------------------------------------------------------------- v7: arrays as base64 text
# A state of version 7 carries each numeric array as one JSON string: the base64 (RFC 4648,
# standard alphabet, padded, no line breaks) of its entries in order as little-endian IEEE-754
# float64 ("<f8", 8 bytes each), or for a flag array (VALID) one byte 0 or 1 per entry ("|u1").
# The same doubles bit for bit (no text round trip), a third of the characters of their repr.


class B64(str):
    """Base64 text (the alphabet A-Z a-z 0-9 + / =, which JSON writes as it is): what
    :func:`f8_text` and :func:`u1_text` give, so that the encoder writes it without the
    escaper's pass over it (any other string goes through the escaper)."""

    __slots__ = ()


def f8_text(a: Any) -> B64:
    """The base64 text of an array of doubles as a v7 state carries it."""
    import numpy as np

    buf = np.ascontiguousarray(a, dtype="<f8")
    return B64(binascii.b2a_base64(buf, newline=False).decode("ascii"))


def u1_text(a: Any) -> B64:
    """The base64 text of a flag array (bools as bytes 0/1) as a v7 state carries it."""
    import numpy as np

    buf = np.ascontiguousarray(a, dtype="|u1")
    return B64(binascii.b2a_base64(buf, newline=False).decode("ascii"))


def _b64_bytes(x: Any, name: str, kind: str | None, max_bytes: int) -> bytes:
    if not isinstance(x, str):
        raise MessageError(name, f"expected a base64 string, got {type(x).__name__}", kind)
    limit = 4 * -(-max_bytes // 3)
    if len(x) > limit:  # refused before it is decoded
        why = f"{len(x)} characters of base64, above the maximum {limit}"
        raise MessageError(name, why, kind)
    try:
        return base64.b64decode(x, validate=True)
    except (binascii.Error, ValueError) as e:
        raise MessageError(name, f"invalid base64 ({e})", kind) from None


def f8_array(
    x: Any,
    name: str,
    kind: str | None = "state",
    *,
    max_n: int = MAX_HISTORY,
    n: int | None = None,
    allow_inf: bool = False,
) -> Any:
    """The doubles (a read-only numpy array) of a v7 base64 array, checked: valid base64, a
    whole number of 8-byte entries, at most ``max_n`` (exactly ``n`` if given), no NaN and no
    infinity (``allow_inf``: +inf allowed, a fallback band's edge). Raises MessageError."""
    import numpy as np

    raw = _b64_bytes(x, name, kind, 8 * (max_n if n is None else n))
    if len(raw) % 8:
        raise MessageError(name, f"{len(raw)} bytes, not whole float64 entries (8 bytes)", kind)
    a = np.frombuffer(raw, dtype="<f8")
    if n is not None and a.shape[0] != n:
        raise MessageError(name, f"{a.shape[0]} entries where its shape says {n}", kind)
    if a.shape[0] > max_n:
        raise MessageError(name, f"{a.shape[0]} entries, above the maximum {max_n}", kind)
    if not np.isfinite(a).all():
        if np.isnan(a).any():
            raise MessageError(name, "NaN is not allowed", kind)
        if not allow_inf or (a == -np.inf).any():
            raise MessageError(name, "infinite values are not allowed", kind)
    return a


def u1_array(x: Any, name: str, kind: str | None = "state", *, n: int) -> Any:
    """The flags (a read-only numpy bool array) of a v7 base64 flag array of ``n`` bytes,
    each 0 or 1. Raises MessageError."""
    import numpy as np

    raw = _b64_bytes(x, name, kind, n)
    if len(raw) != n:
        raise MessageError(name, f"{len(raw)} entries where its shape says {n}", kind)
    a = np.frombuffer(raw, dtype="|u1")
    if (a > 1).any():
        raise MessageError(name, "a flag that is neither 0 nor 1", kind)
    return a.view(bool)


FORECAST64 = ("t", "ew_a", "ew_b", "ew_w", "lev", "lev_w", "hs")  # a v7 forecast's keys
HORIZON64 = ("H", "L", "wsum", "EX", "PRED", "LO", "HI", "VALID", "a_lo", "a_hi", "Z")
HORIZON64 += ("window", "nz")  # and each horizon's, in the order a twin writes them


def _keys(kind: str, name: str, d: Any, keys: tuple[str, ...]) -> None:
    if not isinstance(d, dict):
        raise MessageError(name, f"expected an object, got {type(d).__name__}", kind)
    for k in d:
        if k not in keys:
            raise MessageError(f"{name}.{k}", "unknown field", kind)
    for k in keys:
        if k not in d:
            raise MessageError(f"{name}.{k}", "missing field", kind)


def _check_forecast64(kind: str, name: str, x: dict[str, Any]) -> None:
    """A v7 forecast state (ForecastState.to_dict(b64=True)): ``t`` (int >= -1), the EWMAs
    ``ew_a``, ``ew_b``, ``ew_w``, ``lev``, ``lev_w`` (numbers), ``hs``: per horizon (at most
    64) ``H`` (steps), ``L`` (K doubles: the experts' discounted losses, 1 <= K <= 4096),
    ``wsum``, ``EX`` (H·K doubles, row s % H after row: the experts issued at s), ``PRED``,
    ``LO``, ``HI`` (H doubles each; HI may be +inf: a fallback band), ``VALID`` (2·H flags,
    row-major: issued / score kept), ``a_lo``, ``a_hi`` (numbers), ``Z`` (the filled part of
    the score ring, min(nz, window) doubles in arrival order), ``window`` (its length) and
    ``nz`` (scores seen). Every number finite; every array's length exactly as said."""
    _keys(kind, name, x, FORECAST64)
    num = _F("", "num")
    _validate_field(kind, _F(f"{name}.t", "int", minimum=-1), x["t"])
    for k in FORECAST64[1:6]:
        _validate_field(kind, _renamed(num, f"{name}.{k}"), x[k])
    hs = x["hs"]
    if not isinstance(hs, list):
        raise MessageError(f"{name}.hs", f"expected a list, got {type(hs).__name__}", kind)
    if len(hs) > MAX_HORIZONS:
        raise MessageError(
            f"{name}.hs", f"{len(hs)} entries, above the maximum {MAX_HORIZONS}", kind
        )
    budget = MAX_TREE
    for i, h in enumerate(hs):
        at = f"{name}.hs[{i}]"
        _keys(kind, at, h, HORIZON64)
        H = _validate_field(kind, _F(f"{at}.H", "int", 1, None, MAX_HISTORY), h["H"])
        window = _validate_field(kind, _F(f"{at}.window", "int", 1, None, MAX_WINDOW), h["window"])
        nz = _validate_field(kind, _F(f"{at}.nz", "int", minimum=0), h["nz"])
        for k in ("wsum", "a_lo", "a_hi"):
            _validate_field(kind, _renamed(num, f"{at}.{k}"), h[k])
        K = f8_array(h["L"], f"{at}.L", kind, max_n=MAX_EXPERTS).shape[0]
        if K == 0:
            raise MessageError(f"{at}.L", "0 entries: no expert", kind)
        budget -= K + H * K + 5 * H + min(nz, window)
        if budget < 0:
            raise MessageError(at, f"entries above the maximum {MAX_TREE} of a snapshot", kind)
        f8_array(h["EX"], f"{at}.EX", kind, n=H * K)
        for k in ("PRED", "LO"):
            f8_array(h[k], f"{at}.{k}", kind, n=H)
        f8_array(h["HI"], f"{at}.HI", kind, n=H, allow_inf=True)
        u1_array(h["VALID"], f"{at}.VALID", kind, n=2 * H)
        f8_array(h["Z"], f"{at}.Z", kind, n=min(nz, window))


def _renamed(f: _F, name: str) -> _F:
    """``f`` under another name (a nested field's path)."""
    return _F(name, f.kind, f.minimum, f.exclusive_minimum, f.maximum, f.enum)


# --------------------------------------------------------------------------- dataclasses

_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


@functools.cache
def _names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


@functools.cache
def _layout(
    cls: type, v: int, bare: bool, no_model: bool = False
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The fields ``to_dict`` writes (in field order, after v and type) and those it leaves
    out (which must then be empty), for a message class at version ``v``; ``bare``: a policy
    without the decision, an obs without the roadside unit; ``no_model``: a policy without
    the model-based decision, a params without a shed level."""
    unknown = set(_unknown_in(v, cls.KIND))  # type: ignore[attr-defined]
    if bare:
        unknown |= set(POLICY_V3) if issubclass(cls, Policy) else set(OBS_UP_ETA)
    if no_model:  # a policy without the model decision, a params of the full search
        unknown |= set(POLICY_V5) if issubclass(cls, Policy) else {"shed"}
    names = [n for n in _names(cls) if n != "v"]
    return tuple(n for n in names if n not in unknown), tuple(n for n in names if n in unknown)


# The encoder of every message without to_dict's dict: for each (class, version, layout) a
# writer compiled once (as dataclasses compiles __init__) that puts the keys' text and each
# value's text together the way ``_ENCODER`` writes them: a str through json's own escaper
# (ensure_ascii), a float through ``float.__repr__`` (finite: NaN/inf go to json, which
# raises), an int through ``int.__repr__``, a tuple or list of those as a JSON list, and any
# value of another type (None, bool, a dict, a numpy scalar, a subclass) through ``_ENCODER``
# itself. The bytes are those of ``_ENCODER.encode(msg.to_dict())``, byte for byte
# (tests/test_encode_fast.py); the twin's outputs skip the dataclass too (core._train).
_ESC = json.encoder.encode_basestring_ascii  # the C escaper when built, as _ENCODER uses
# (``repr`` of an exact float or int is ``float.__repr__`` / ``int.__repr__``, as json writes
# them, without the slot wrapper's call: the writers call it only after ``type(x) is ...``)
_WRITER_NS = {
    "E": _ESC,
    "J": _ENCODER.encode,
    "R": repr,
    "NI": -math.inf,
    "PI": math.inf,
}


def _text64(x: Any) -> str:
    """A v7 state's ``ring``, ``decision_hist`` or ``forecast`` as ``_ENCODER`` writes it,
    without the escaper's pass over its base64 text (:class:`B64`): dicts with str keys,
    lists, B64 text, finite floats and ints written here, anything else through
    ``_ENCODER`` (the same bytes either way)."""
    t = type(x)
    if t is B64:
        return '"' + x + '"'
    if t is dict and all(type(k) is str for k in x):
        return "{" + ",".join([_ESC(k) + ":" + _text64(v) for k, v in x.items()]) + "}"
    if t is list:
        return "[" + ",".join([_text64(v) for v in x]) + "]"
    if t is float and -math.inf < x < math.inf:
        return float.__repr__(x)
    if t is int:
        return int.__repr__(x)
    return _ENCODER.encode(x)


def _floats(x: Any) -> str:
    """A tuple of floats as ``_ENCODER`` writes it (anything else: through ``_ENCODER``)."""
    if type(x) is tuple:
        try:
            s = ",".join(map(float.__repr__, x))
        except TypeError:  # an entry that is not a float (None, an int ...)
            return _ENCODER.encode(x)
        if "n" not in s:  # the repr of a finite float has no n (nan, inf: json raises)
            return f"[{s}]"
    return _ENCODER.encode(x)


_INTS_LAST: tuple[Any, str] = ((), "[]")  # the last tuple of ints written, and its text


def _ints(x: Any) -> str:
    """A tuple of ints as ``_ENCODER`` writes it (anything else: through ``_ENCODER``); the
    text of the last all-int tuple is kept by identity (a twin writes its horizons each obs:
    the same tuple, and a tuple of ints never changes)."""
    global _INTS_LAST
    last = _INTS_LAST  # (one read: a pair replaced as a whole, never half)
    if x is last[0]:
        return last[1]
    if type(x) is not tuple:
        return _ENCODER.encode(x)
    s = "[" + ",".join([repr(e) if type(e) is int else _ENCODER.encode(e) for e in x]) + "]"
    if all(type(e) is int for e in x):
        _INTS_LAST = (x, s)
    return s


# The text of the twin's float fields whose value mostly repeats from one output of a section
# to its next (θ and what follows from it, held between the search's moves and at shed levels
# 2-4; n_hat while the CAVs on the section stay; F and gamma, in params and policy, and cost,
# in pred and params, within one obs): a section's memo (:func:`new_memo`, one per section,
# kept by its caller) holds per field its last (value, text): ``repr`` of a float is the
# costliest part of writing it (~0.5 µs for 17 digits). Only finite non-zero exact floats are
# kept (0.0 == -0.0 but their texts differ; equal non-zero floats have one repr), so a value
# equal to the one kept has its text. The bytes are the same either way.
STICKY_FIELDS = (
    "n_hat",
    "cost",
    "T_s",
    "rho",
    "F_veh_per_h",
    "gamma",
    "delta_star_s",
    "b_veh_per_h",
    "applied_s",
    "theta_change",
    "string_pass_s",
    "model_best_s",
    "model_gain_s",
    "model_margin_s",  # (a new value at each obs at level 0, held at 4 with the verdict)
)
_SLOT = {n: i for i, n in enumerate(STICKY_FIELDS)}


def new_memo() -> list[tuple[Any, str]]:
    """An empty memo of a section's repeating float fields, for :func:`encode_values_head`."""
    return [(None, "")] * len(STICKY_FIELDS)


def _sticky(x: float, m: list[tuple[Any, str]], k: int) -> str:
    """The text of exact float ``x`` not in memo ``m`` at ``k`` (kept there when finite and
    not 0, as one pair: a reader never sees half of it)."""
    if -math.inf < x < math.inf:
        s = repr(x)
        if x:
            m[k] = (x, s)
        return s
    return _ENCODER.encode(x)  # NaN, ±inf: json's ValueError


def _value_text(kind: str, x: str, slot: int | None = None) -> str:
    """The expression (in a compiled writer) of the JSON text of value ``x`` of field kind
    ``kind``: a fast path for the exact types the kind expects, ``_ENCODER`` for the rest.
    ``slot``: a float field whose value mostly repeats from one output of a section to its
    next: its text is taken from the section's memo ``m`` when the value is the one it holds
    at ``slot`` (:func:`_sticky`). The expressions use no ``'`` and no backslash (they go into
    an f-string)."""
    if kind == "int":
        return f"(R({x}) if type({x}) is int else J({x}))"
    if kind in ("num", "num?"):
        if slot is not None:  # (p: the memo's pair, read once)
            fast = (
                f"(p[1] if {x} == (p := m[{slot}])[0] else S({x}, m, {slot})) if type({x}) is float"
            )
        else:
            fast = f"R({x}) if type({x}) is float and NI < {x} < PI"
        if kind == "num":
            return f"({fast} else J({x}))"
        return f'({fast} else "null" if {x} is None else J({x}))'
    if kind in ("str", "section"):
        return f"(E({x}) if type({x}) is str else J({x}))"
    if kind == "bool":  # (True and False are json's true and false; anything else: json's)
        return f'("true" if {x} is True else "false" if {x} is False else J({x}))'
    if kind in ("nums", "nums?"):
        return f"FL({x})"
    if kind in ("cols64", "fc64"):
        return f"T64({x})"
    if kind == "ints":
        return f"IN({x})"
    return f"J({x})"


@functools.cache
def _value_names(cls: type) -> tuple[str, ...]:
    """The fields :func:`encode_values` takes, in order: the class's fields without ``v``."""
    return tuple(n for n in _names(cls) if n != "v")


@functools.cache
def _flag_index(cls: type) -> tuple[int, int, int]:
    """Positions in :func:`_value_names` of the fields that pick the layout (-1: none):
    policy ``applied_s`` (bare when None) and ``method`` (no model when empty), obs
    ``up_eta_bin_s`` (bare when None), params ``shed`` (no shed level when 0)."""
    names = _value_names(cls)
    if issubclass(cls, Policy):
        return 0, names.index("applied_s"), names.index("method")
    if issubclass(cls, Obs):
        return 1, names.index("up_eta_bin_s"), -1
    if issubclass(cls, Params):
        return 2, -1, names.index("shed")
    return -1, -1, -1


def _writer(name: str, args: str, n: int, parts: list[tuple[bool, str]], **ns: Any) -> Any:
    """A writer compiled from ``parts`` (literal text, or an expression of ``_value_text``):
    ``def name(args)`` unpacking the ``n`` values ``x`` into x0, x1 ... and returning one
    f-string of the parts, in order (the expressions evaluated left to right, as a join of
    them would). Built from our own field names and kinds only."""
    text = []
    for literal, part in parts:
        if "'" in part or "\\" in part or "\n" in part:
            raise AssertionError(f"not for an f-string: {part!r}")
        text.append(part.replace("{", "{{").replace("}", "}}") if literal else "{" + part + "}")
    names = "".join(f"x{i}, " for i in range(n))
    src = f"def {name}({args}):\n    ({names}) = x\n    return f'{''.join(text)}'\n"
    env = dict(_WRITER_NS, FL=_floats, T64=_text64, IN=_ints, S=_sticky, **ns)
    exec(src, env)  # a writer built from our own field names and kinds only
    return env[name]


@functools.cache
def _enc_plan(cls: type, v: int, bare: bool, no_model: bool) -> tuple[Any, tuple[Any, ...]]:
    """A writer of the payload from the values (a str), per :func:`_layout`, and (name,
    position) of the fields left out (which must be empty)."""
    emit, left_out = _layout(cls, v, bare, no_model)
    pos = {n: i for i, n in enumerate(_value_names(cls))}
    kind = cls.KIND  # type: ignore[attr-defined]
    spec = {f.name: f.kind for f in _specs_at(kind, v)}
    parts = [(True, "{" + '"v":' + _ENCODER.encode(v) + ',"type":' + _ESC(kind))]
    for n in emit:
        parts.append((True, "," + _ESC(n) + ":"))
        parts.append((False, _value_text(spec.get(n, ""), f"x{pos[n]}")))
    parts.append((True, "}"))
    write = _writer("_write", "x", len(pos), parts)
    return write, tuple((n, pos[n]) for n in left_out)


def encode_values(cls: type[Message], v: int, values: tuple[Any, ...]) -> bytes:
    """The payload of ``cls(*values, v=v).encode()`` without building the message: ``values``
    are the class's fields without ``v``, in field order (:func:`_value_names`). The same
    bytes (the same key order, version rules, float text, escaping, ``null``) and the same
    ValueError for a field the version does not have."""
    if type(v) is not int:  # (a plan is cached per v, and True == 1): the reference path
        return _ENCODER.encode(cls(*values, v=v).to_dict()).encode()
    which, i_bare, i_model = _flag_index(cls)
    if which == 0:
        bare, no_model = values[i_bare] is None, not values[i_model]
    elif which == 1:
        bare, no_model = values[i_bare] is None, False
    elif which == 2:
        bare, no_model = False, not values[i_model]
    else:
        bare = no_model = False
    write, left_out = _enc_plan(cls, v, bare, no_model)
    for name, i in left_out:
        if values[i]:
            raise ValueError(f"{cls.KIND}.{name}: not in schema version {v}")
    return write(values).encode()


# The twin's three outputs (pred, params, policy) open with the same six fields, written the
# same way: their text is made once per obs (encode_head) and put into each of the three
# (encode_values_head), instead of three times.
OUTPUT_HEAD = ("run_id", "section", "seq", "t", "dt_s", "obs_seq")


@functools.cache
def _head_kinds() -> tuple[str, ...]:
    spec = {f.name: f.kind for f in _ALL_SPECS["pred"]}
    return tuple(spec[n] for n in OUTPUT_HEAD)


@functools.cache
def _head_writer() -> Any:
    parts = []
    for i, (n, kind) in enumerate(zip(OUTPUT_HEAD, _head_kinds(), strict=True)):
        parts.append((True, "," + _ESC(n) + ":"))
        parts.append((False, _value_text(kind, f"x{i}")))
    return _writer("_head", "x", len(OUTPUT_HEAD), parts)


def encode_head(values: tuple[Any, ...]) -> str:
    """The text of the outputs' first fields (``OUTPUT_HEAD``: run_id, section, seq, t, dt_s,
    obs_seq) as every output's writer puts it, for :func:`encode_values_head`. Raises as
    :func:`encode_values` would for a value of these fields json refuses."""
    return _head_write(values)  # type: ignore[no-any-return]


@functools.cache
def _enc_plan_head(cls: type, v: int, bare: bool, no_model: bool) -> Any:
    """:func:`_enc_plan`'s writer taking the head's text (the first six fields written) and
    the values, or None for a layout that does not open with ``OUTPUT_HEAD`` of the same kinds.
    Its floats of :data:`STICKY_FIELDS` are written through the memo ``m`` it takes."""
    emit, _ = _layout(cls, v, bare, no_model)
    pos = {n: i for i, n in enumerate(_value_names(cls))}
    kind = cls.KIND  # type: ignore[attr-defined]
    spec = {f.name: f.kind for f in _ALL_SPECS[kind]}
    k = len(OUTPUT_HEAD)
    if emit[:k] != OUTPUT_HEAD or tuple(spec[n] for n in emit[:k]) != _head_kinds():
        return None
    if any(pos[n] != i for i, n in enumerate(OUTPUT_HEAD)):
        return None
    parts = [(True, "{" + '"v":' + _ENCODER.encode(v) + ',"type":' + _ESC(kind)), (False, "h")]
    for n in emit[k:]:
        parts.append((True, "," + _ESC(n) + ":"))
        parts.append((False, _value_text(spec.get(n, ""), f"x{pos[n]}", _SLOT.get(n))))
    parts.append((True, "}"))
    return _writer("_write", "h, x, m", len(pos), parts)


# (cls, v, bare, no_model) -> (_enc_plan_head's writer, _enc_plan's fields left out): one
# dict look-up per output instead of two cached calls
_HEAD_PLANS: dict[tuple[Any, ...], tuple[Any, tuple[Any, ...]]] = {}
_FLAGS: dict[type, tuple[int, int, int]] = {}  # cls -> _flag_index(cls)


def encode_values_head(
    cls: type[Message],
    v: int,
    head: str,
    values: tuple[Any, ...],
    memo: list[tuple[Any, str]] | None = None,
) -> bytes:
    """:func:`encode_values` (the same bytes, the same ValueError for a field the version does
    not have) with the head's text made already: ``head`` = ``encode_head(values[:6])``;
    ``memo``: the section's (:func:`new_memo`), which the texts of its repeating floats are
    taken from and kept in (None: a new one)."""
    if type(v) is not int:
        return encode_values(cls, v, values)
    flags = _FLAGS.get(cls)
    if flags is None:
        flags = _FLAGS[cls] = _flag_index(cls)
    which, i_bare, i_model = flags
    if which == 0:
        bare, no_model = values[i_bare] is None, not values[i_model]
    elif which == 2:
        bare, no_model = False, not values[i_model]
    elif which == -1:
        bare = no_model = False
    else:  # an obs (no output of the twin's)
        return encode_values(cls, v, values)
    at = (cls, v, bare, no_model)
    plan = _HEAD_PLANS.get(at)
    if plan is None:
        plan = _HEAD_PLANS[at] = (_enc_plan_head(*at), _enc_plan(*at)[1])
    write, left_out = plan
    if write is None:
        return encode_values(cls, v, values)
    for name, i in left_out:
        if values[i]:
            raise ValueError(f"{cls.KIND}.{name}: not in schema version {v}")
    return write(head, values, new_memo() if memo is None else memo).encode()  # type: ignore[no-any-return]


@dataclass(frozen=True)
class Message:
    """Fields shared by every message."""

    KIND: ClassVar[str] = ""
    run_id: str
    section: str
    seq: int
    t: int
    dt_s: float
    # the schema version it is encoded with (a decoded message keeps its own); an older
    # version leaves out the fields it does not know (they must then be empty)
    v: int = field(default=SCHEMA_VERSION, kw_only=True)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"v": self.v, "type": self.KIND}
        cls = type(self)
        # a policy without the decision (the closed form only) leaves its fields out, one
        # without the model-based decision those (v5), an obs without a roadside unit the
        # unit's, and a params of the full search (shed 0) its shed level (v5)
        is_policy = isinstance(self, Policy)
        bare = (is_policy and self.applied_s is None) or (
            isinstance(self, Obs) and self.up_eta_bin_s is None
        )
        no_model = (is_policy and not self.method) or (isinstance(self, Params) and not self.shed)
        emit, left_out = _layout(cls, self.v, bare, no_model)
        for name in left_out:
            if getattr(self, name):
                raise ValueError(f"{self.KIND}.{name}: not in schema version {self.v}")
        for name in emit:
            val = getattr(self, name)
            d[name] = list(val) if isinstance(val, tuple) else val
        return d

    def encode(self) -> bytes:
        """Compact, deterministic JSON (field order fixed, no NaN): exactly
        ``json.dumps(self.to_dict())`` with the separators "," and ":" (see
        :func:`encode_values`, which writes it without the dict)."""
        d = self.__dict__
        return encode_values(type(self), self.v, tuple(d[n] for n in _value_names(type(self))))

    def key(self, prefix: str = "hqm") -> str:
        """The key this message is published on: :func:`key_of` its section and kind."""
        return key_of(self.section, self.KIND, prefix)


@dataclass(frozen=True)
class Obs(Message):
    KIND: ClassVar[str] = "obs"
    a: int
    b: int
    m: int
    n: int
    l: int
    v_free_kmh: float
    L_m: float
    headway_s: float = 0.0
    # v4 (None / () when there is no roadside unit: left out of the payload)
    up_eta_bin_s: float | None = None
    up_eta_a: tuple[int, ...] = ()
    up_eta_b: tuple[int, ...] = ()

    @property
    def total(self) -> int:
        return self.m + self.n

    @property
    def nominal_T_s(self) -> float:
        """Nominal traverse time L/v(t) [s]."""
        return self.L_m / (self.v_free_kmh / 3.6)


@dataclass(frozen=True)
class Pred(Message):
    KIND: ClassVar[str] = "pred"
    obs_seq: int
    m_hat: float
    n_hat: float
    m: int
    n: int
    error: float | None
    cost: float
    forecast_h_s: tuple[int, ...] = ()
    forecast_total: tuple[float, ...] = ()
    verified_total: tuple[float | None, ...] = ()
    forecast_lo: tuple[float, ...] = ()
    forecast_hi: tuple[float, ...] = ()


@dataclass(frozen=True)
class Params(Message):
    KIND: ClassVar[str] = "params"
    obs_seq: int
    T_s: float
    T_steps: int
    rho: float
    F_veh_per_h: float
    gamma: float
    cost: float
    iterations: int
    evaluations: int
    objective: str
    mode: str
    rule: str
    shed: int = 0  # v5 (0: left out of the payload)


@dataclass(frozen=True)
class Policy(Message):
    KIND: ClassVar[str] = "policy"
    obs_seq: int
    delta_star_s: float | None
    finite: bool
    reason: str
    b_veh_per_h: float
    F_veh_per_h: float
    gamma: float
    l: int
    # v3 (None / "" in an older message)
    applied_s: float | None = None
    decision: str = ""
    decision_reason: str = ""
    theta_change: float | None = None
    string_pass_s: float | None = None
    # v5 (None / "" in an older message)
    method: str = ""
    model_best_s: float | None = None
    model_gain_s: float | None = None
    model_margin_s: float | None = None


@dataclass(frozen=True)
class Control(Message):
    KIND: ClassVar[str] = "control"
    headway_s: float
    source: str = "twin"


@dataclass(frozen=True)
class Status(Message):
    KIND: ClassVar[str] = "status"
    role: str
    sections: int
    received: int
    accepted: int
    rejected: dict[str, int] = field(default_factory=dict)
    events: dict[str, int] = field(default_factory=dict)
    shard: dict[str, Any] = field(default_factory=dict)
    load: dict[str, Any] = field(default_factory=dict)  # v5
    drops: dict[str, Any] = field(default_factory=dict)  # v6


@dataclass(frozen=True)
class Announce(Message):
    """What a live twin says about itself on ``hqm/<name>/announce`` (at start, every
    status interval, and to any query): enough for a recording made by separate processes to
    be replayed with nothing but the file. ``run_id`` and ``section`` are the twin's name."""

    KIND: ClassVar[str] = "announce"
    role: str
    hqm_version: str
    key_expr: str
    seed: int
    config: str


@dataclass(frozen=True)
class State(Message):
    """A section's complete twin state after step ``t`` (a snapshot): enough to resume it
    byte for byte (see :mod:`hqm_twin.twin.snapshot`). Before version 7 floats are JSON
    numbers written with Python's shortest round-tripping repr, so decode(encode(x)) gives
    back the same doubles; at version 7 (:data:`STATE_B64_VERSION`) every array (``ring`` and
    ``decision_hist`` columns, the forecast's arrays) is base64 text of little-endian float64
    (:func:`f8_text`), kept as that text in the decoded message (checked: :func:`f8_array`)."""

    KIND: ClassVar[str] = "state"
    obs_seq: int
    out_seq: int
    l: int
    last_total: int
    accepted: int
    config_sha256: str
    theta0: tuple[float, ...]
    trainer_t: int
    T_steps: int
    rho: float
    F_veh_per_h: float
    gamma: float
    ring_size: int
    ring: dict[str, Any]  # column -> list of floats (v2-6) or base64 text (v7)
    rng: str
    forecast: dict[str, Any] = field(default_factory=dict)
    decision_hist: dict[str, Any] = field(default_factory=dict)


TYPES: dict[str, type[Message]] = {
    "obs": Obs,
    "pred": Pred,
    "params": Params,
    "policy": Policy,
    "control": Control,
    "status": Status,
    "announce": Announce,
    "state": State,
}

_ALL_SPECS = {kind: _COMMON + spec for kind, spec in _SPECS.items()}
_OPTIONAL = {
    "obs": {"headway_s", *OBS_UP_ETA},
    "pred": {"forecast_h_s", "forecast_total", "verified_total", "forecast_lo", "forecast_hi"},
    "policy": {*POLICY_V3, *POLICY_V5},  # all or none per version: the guarded decision
    # writes the v3 fields only, the model-based one the v5 fields too
    "control": {"source"},
    "status": {"rejected", "events", "shard", "load", "drops"},
    "params": {"shed"},
    "state": {"forecast", "decision_hist"},
}


@functools.cache
def _unknown_in(v: int, kind: str) -> frozenset[str]:
    """The fields of ``kind`` that schema version ``v`` does not have (every encode asks)."""
    out: set[str] = set()
    for newer, by_kind in _NEW_IN.items():
        if v < newer:
            out |= by_kind.get(kind, set())
    return frozenset(out)


# v7: a state's arrays as base64 text (STATE_B64_VERSION): the same fields, other kinds
_B64_KINDS = {"ring": "cols64", "decision_hist": "cols64", "forecast": "fc64"}


@functools.cache
def _specs_at(kind: str, v: int) -> tuple[_F, ...]:
    """The field specs of ``kind`` at version ``v`` (a v7 state's arrays are base64)."""
    specs = _ALL_SPECS[kind]
    if kind != "state" or v < STATE_B64_VERSION:
        return specs
    out = []
    for f in specs:
        k = _B64_KINDS.get(f.name)
        out.append(f if k is None else _F(f.name, k, doc=f.doc, max_len=f.max_len))
    return tuple(out)


@functools.cache
def _plan(kind: str, v: int) -> tuple[frozenset[str], tuple[tuple[_F, Any], ...]]:
    """The fields version ``v`` of ``kind`` knows, and (field, fast check) for those after
    ``v`` and ``type``, in spec order."""
    specs = _specs_at(kind, v)
    known = frozenset({f.name for f in specs} - _unknown_in(v, kind))
    return known, tuple((f, _fast_check(f)) for f in specs[2:] if f.name in known)


def from_dict(d: Any, expected: str | None = None) -> Message:
    """Validate a decoded JSON object and build its message. Raises :class:`MessageError`."""
    if not isinstance(d, dict):
        raise MessageError("<payload>", f"expected a JSON object, got {type(d).__name__}")
    if "v" not in d:
        kind = d.get("type")
        raise MessageError("v", "missing field", kind if isinstance(kind, str) else None)
    v = d["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("v", f"expected an integer, got {type(v).__name__}")
    if v not in READ_VERSIONS:
        raise MessageError("v", f"unknown version {v} (this build reads {list(READ_VERSIONS)})")
    kind = d.get("type")
    if kind is None:
        raise MessageError("type", "missing field")
    if not isinstance(kind, str) or kind not in TYPES:  # a list/object is unhashable
        raise MessageError("type", f"unknown message type {kind!r}")
    since = _since(kind)
    if v < since:
        raise MessageError("v", f"unknown version {v} of {kind} (it is new in version {since})")
    if expected is not None and kind != expected:
        raise MessageError("type", f"expected message type {expected!r}, got {kind!r}", kind)
    known, checks = _plan(kind, v)
    optional = _OPTIONAL.get(kind, set())
    if not known.issuperset(d):
        for k in d:  # the first unknown one, in the payload's order
            if k not in known:
                raise MessageError(k, "unknown field", kind)
    kwargs = _taker(kind, v)(d)  # every field present and common: the compiled checks
    if kwargs is None:  # else one by one, each raising its exact error
        kwargs = _take_fields(kind, d, checks, optional)
    if kind == "obs":
        if kwargs["b"] % kwargs["l"] != 0:
            raise MessageError(
                "b", f"{kwargs['b']} CAVs is not whole platoons of l={kwargs['l']}", kind
            )
        have = [n for n in OBS_UP_ETA if n in d]
        if have and len(have) != len(OBS_UP_ETA):
            miss = next(n for n in OBS_UP_ETA if n not in d)
            raise MessageError(miss, "missing field (the approach's counts come whole)", kind)
        if have and len(kwargs["up_eta_a"]) != len(kwargs["up_eta_b"]):
            raise MessageError(
                "up_eta_b",
                f"{len(kwargs['up_eta_b'])} entries for the {len(kwargs['up_eta_a'])} bins "
                "of up_eta_a (one per bin)",
                kind,
            )
    if kind == "policy":
        have = [n for n in POLICY_V3 if n in d]
        if have and len(have) != len(POLICY_V3):
            miss = next(n for n in POLICY_V3 if n not in d)
            raise MessageError(miss, "missing field (the decision comes whole)", kind)
    if kind == "pred":
        nh = len(kwargs.get("forecast_h_s", ()))
        for name in ("forecast_total", "verified_total", "forecast_lo", "forecast_hi"):
            if name in kwargs and len(kwargs[name]) != nh:
                if name in ("forecast_lo", "forecast_hi") and not kwargs[name]:
                    continue  # a forecast without intervals
                raise MessageError(name, f"expected {nh} entries, one per horizon", kind)
    return _build(TYPES[kind], kwargs, v)


def _take_fields(
    kind: str, d: dict[str, Any], checks: tuple[tuple[_F, Any], ...], optional: set[str]
) -> dict[str, Any]:
    """The fields' values of a decoded object (lists as tuples), in spec order, each checked:
    a missing one that is not optional, or the first invalid one, raises its MessageError."""
    kwargs: dict[str, Any] = {}
    for f, ok in checks:
        name = f.name
        if name not in d:
            if name in optional:
                continue
            raise MessageError(name, "missing field", kind)
        x = d[name]
        if ok is not None and ok(x):
            kwargs[name] = tuple(x) if type(x) is list else x
        else:
            kwargs[name] = _validate_field(kind, f, x)
    return kwargs


@functools.cache
def _taker(kind: str, v: int) -> Any:
    """:func:`_take_fields` compiled for ``kind`` at version ``v`` for the common case: the
    same fast checks (:func:`_fast_check`) inlined for the scalar fields, the others' called;
    it returns the same dict when every field present passes them (and no required one is
    missing), else None, and the caller takes the fields one by one (the exact error)."""
    _, checks = _plan(kind, v)
    optional = _OPTIONAL.get(kind, set())
    ns: dict[str, Any] = {"MISS": object(), "SEC": SECTION_RE.match, "NI": -math.inf}
    ns["PI"] = math.inf
    lines = ["def _take(d):", "    kw = {}"]
    for i, (f, ok) in enumerate(checks):
        k = f.kind
        lo = -math.inf if f.minimum is None else f.minimum
        xlo = -math.inf if f.exclusive_minimum is None else f.exclusive_minimum
        ns[f"lo{i}"], ns[f"xlo{i}"] = lo, xlo
        if k == "int":
            ns[f"hi{i}"] = MAX_SAFE_INT if f.maximum is None else f.maximum
            test = f"type(x) is int and lo{i} <= x <= hi{i} and x > xlo{i}"
        elif k in ("num", "num?"):
            ns[f"hi{i}"] = math.inf if f.maximum is None else f.maximum
            test = (
                f"(type(x) is float or type(x) is int) and lo{i} <= x <= hi{i} and x > xlo{i}"
                " and NI < x < PI"
            )
            if k == "num?":
                test = f"x is None or ({test})"
        elif k in ("str", "section"):
            ns[f"enum{i}"] = f.enum
            test = f"type(x) is str and len(x) <= {f.max_len}"
            if f.enum is not None:
                test += f" and x in enum{i}"
            if k == "section":
                test += " and SEC(x) is not None"
        elif k == "bool":
            test = "type(x) is bool"
        elif ok is not None:  # lists: the fast check itself
            ns[f"ok{i}"] = ok
            test = f"ok{i}(x)"
        else:  # cols, tree, counts: only the full check
            test = "False"
        value = "tuple(x)" if k in ("nums", "nums?", "ints") else "x"
        missing = "pass" if f.name in optional else "return None"
        lines += [
            f"    x = d.get({f.name!r}, MISS)",
            "    if x is MISS:",
            f"        {missing}",
            f"    elif {test}:",
            f"        kw[{f.name!r}] = {value}",
            "    else:",
            "        return None",
        ]
    lines.append("    return kw")
    exec("\n".join(lines) + "\n", ns)  # checks built from our own field specs only
    return ns["_take"]


@functools.cache
def _since(kind: str) -> int:
    """The first schema version that has message type ``kind``."""
    return min((ver for ver, kinds in _NEW_TYPES.items() if kind in kinds), default=1)


@functools.cache
def _defaults(cls: type) -> tuple[dict[str, Any], tuple[tuple[str, Any], ...]]:
    """A message class's field defaults: the values, and (name, factory) of the others."""
    fs = fields(cls)
    values = {f.name: f.default for f in fs if f.default is not MISSING}
    factories = tuple((f.name, f.default_factory) for f in fs if f.default_factory is not MISSING)
    return values, factories


def _build(cls: type[Message], kwargs: dict[str, Any], v: int) -> Message:
    """``cls(**kwargs, v=v)`` for validated ``kwargs`` (every field without a default given),
    without the frozen dataclass's ``__init__``, which sets each field through
    ``object.__setattr__`` (several µs per obs on the twin's hot path): the instance's
    ``__dict__`` is filled with what that ``__init__`` would set (the messages have no
    ``__post_init__``), so it compares, hashes and encodes as one built by ``__init__``."""
    o = object.__new__(cls)
    values, factories = _defaults(cls)
    d = o.__dict__
    d.update(values)
    for name, make in factories:
        if name not in kwargs:
            d[name] = make()
    d.update(kwargs)
    d["v"] = v
    return o


# ------------------------------------------------------------- the obs as publishers write it
# A fast path of :func:`decode` for the exact text an :class:`Obs` encodes to (Obs.encode, as
# every publisher writes it): the fields in their order, no space, no escape, plain ASCII
# strings, the float fields as float text, the counts' lists of small ints; with or without the
# roadside unit. One regular expression over the bytes takes the values apart, and the same
# checks as the general path's (the fields' bounds, whole platoons, one bin per bin) take
# them; anything else (another shape, any value it declines) goes the general way, which
# answers with exactly the message or the MessageError it always did. Its answer is the
# general path's, the same values of the same types (tests/test_decode_fast.py).
_FAST_INT = rb"(0|[1-9][0-9]{0,15})"  # a JSON integer >= 0 (json: int)
# a float's text as float.__repr__ writes a finite one >= 0 (json: float, its fraction or
# exponent makes it one); an integer's text for a "num" field (json: int) goes the general way
_FAST_FLOAT = rb"((?:0|[1-9][0-9]{0,16})(?:\.[0-9]{1,17}(?:e[-+][0-9]{1,3})?|e[-+][0-9]{1,3}))"
_FAST_TABLE = 1024  # the entries of a counts' list read by table: 0 .. 1023 (else the general)


def _fast_source(kind: str, names: tuple[str, ...]) -> tuple[bytes, list[str], dict[str, Any]]:
    """The regular expression of a ``kind`` payload holding exactly ``names`` (after v and
    type, in spec order), the lines that take its groups (``g0`` = v, then one per field) to
    checked values ``x<i>`` (``return None`` for any value the general path may answer
    otherwise), and their namespace."""
    specs = {f.name: f for f in _ALL_SPECS[kind]}
    rx = [rb'\{"v":([0-9]),"type":' + _ESC(kind).encode()]
    ns: dict[str, Any] = {"NI": -math.inf, "PI": math.inf}
    lines: list[str] = []
    for i, name in enumerate(names):
        f, g, x = specs[name], f"g{i + 1}", f"x{i}"
        rx.append(("," + _ESC(name) + ":").encode())
        if f.kind in ("int", "num"):
            num = f.kind == "num"
            rx.append(_FAST_FLOAT if num else _FAST_INT)
            # the general path's bounds (_taker): those the spec has; an int at most 2**53
            # when it has no maximum, a number finite (no NaN: float() of these digits)
            hi = f.maximum if f.maximum is not None else math.inf if num else MAX_SAFE_INT
            test = []
            if f.minimum is not None:
                ns[f"lo{i}"] = f.minimum
                test.append(f"lo{i} <= {x}")
            if f.exclusive_minimum is not None:
                ns[f"xlo{i}"] = f.exclusive_minimum
                test.append(f"{x} > xlo{i}")
            if num and f.minimum is None and f.exclusive_minimum is None:
                test.append(f"NI < {x}")
            ns[f"hi{i}"] = hi
            test.append(f"{x} {'<' if hi == math.inf else '<='} hi{i}")
            lines += [
                f"    {x} = {'float' if num else 'int'}({g})",
                f"    if not ({' and '.join(test)}):",
            ]
        elif f.kind in ("str", "section"):
            if f.kind == "section":  # SECTION_RE's characters: a string json takes as it is
                pat = SECTION_RE.pattern
                assert pat[0] == "^" and pat[-1] == "$" and "\\\\" not in pat, pat
                body = pat[1:-1].encode()
                assert f.max_len >= 64, f.max_len
            else:  # printable ASCII but '"' and '\\' (no escape), at most max_len of them
                body = rb"[ !#-\[\]-~]{0,%d}" % f.max_len
            rx.append(b'"(' + body + b')"')
            lines.append(f"    {x} = {g}.decode('ascii')")
            if f.enum is None:
                continue
            ns[f"enum{i}"] = f.enum
            lines.append(f"    if {x} not in enum{i}:")
        elif f.kind == "ints" and f.max_items is not None:
            assert f.minimum is not None and f.maximum is not None
            width = f.max_items * (len(str(int(f.maximum))) + 1)
            rx.append(rb"\[([0-9,]{0,%d})\]" % width)
            top = min(int(f.maximum), _FAST_TABLE - 1)
            table = {str(k).encode(): k for k in range(max(0, math.ceil(f.minimum)), top + 1)}
            ns[f"tab{i}"] = table.__getitem__
            ns[f"n{i}"] = f.max_items
            # every entry the canonical text of an int in bounds (a key of the table), else
            # KeyError (the caller's try): the general path
            lines.append(f"    {x} = tuple(map(tab{i}, {g}.split(b','))) if {g} else ()")
            lines.append(f"    if len({x}) > n{i}:")
        else:  # pragma: no cover - a kind the obs has not
            raise AssertionError(f.kind)
        lines.append("        return None")
    return b"".join(rx), lines, ns


@functools.cache
def _obs_fast() -> Any:
    """The compiled fast path of :func:`decode` for an obs (see above): the Obs of a payload
    as Obs.encode writes it, or None (then the general path decides)."""
    kind, cls = "obs", Obs
    names = tuple(f.name for f in _ALL_SPECS[kind][2:])
    base = tuple(n for n in names if n not in OBS_UP_ETA)
    assert names == base + OBS_UP_ETA, names
    rx, lines, ns = _fast_source(kind, names)
    # the roadside unit's three fields come all or none: its group is optional
    cut = rx.index(("," + _ESC(OBS_UP_ETA[0]) + ":").encode())
    rx = rx[:cut] + b"(?:" + rx[cut:] + b")?" + rb"\}"
    k_unit = next(i for i, line in enumerate(lines) if line.startswith(f"    x{len(base)} ="))
    values, factories = _defaults(cls)
    assert not factories and "v" in values

    def versions(have: tuple[str, ...]) -> frozenset[int]:
        return frozenset(
            v for v in READ_VERSIONS if v >= _since(kind) and _plan(kind, v)[0].issuperset(have)
        )

    def build(have: tuple[str, ...]) -> str:
        # the instance's __dict__ in the order _build fills it: the defaults (fields order),
        # then the fields given, in spec order; v last (already in place)
        order = list(values) + [n for n in have if n not in values]
        pos = {n: i for i, n in enumerate(names)}
        items = []
        for n in order:
            if n == "v":
                items.append("'v': v")
            elif n in have:
                items.append(f"{n!r}: x{pos[n]}")
            else:
                ns[f"d_{n}"] = values[n]
                items.append(f"{n!r}: d_{n}")
        return "SET(o, '__dict__', {" + ", ".join(items) + "})"

    i_b, i_l = names.index("b"), names.index("l")
    i_ua, i_ub = names.index("up_eta_a"), names.index("up_eta_b")
    ns.update(
        RX=re.compile(rx).fullmatch,
        V_BASE=versions(base),
        V_UNIT=versions(names),
        NEW=object.__new__,
        SET=object.__setattr__,
        CLS=cls,
    )
    groups = ", ".join(f"g{i}" for i in range(len(names) + 1))
    src = [
        "def _fast(p):",
        "    m = RX(p)",
        "    if m is None:",
        "        return None",
        f"    ({groups}) = m.groups()",
        "    v = int(g0)",
        *lines[:k_unit],
        f"    if x{i_b} % x{i_l}:",
        "        return None",
        "    o = NEW(CLS)",
        f"    if g{len(base) + 1} is None:",
        "        if v not in V_BASE:",
        "            return None",
        "        " + build(base),
        "        return o",
        "    if v not in V_UNIT:",
        "        return None",
        "    try:",
        *["    " + line for line in lines[k_unit:]],
        "    except KeyError:",
        "        return None",
        f"    if len(x{i_ua}) != len(x{i_ub}):",
        "        return None",
        "    " + build(names),
        "    return o",
    ]
    exec("\n".join(src) + "\n", ns)  # built from our own field specs only
    return ns["_fast"]


# NaN/Infinity literals become floats here so that the field checks reject them naming the
# field (a payload must never carry them; Python's json accepts them). One decoder for all.
_DECODER = json.JSONDecoder(parse_constant=float)


def decode(payload: bytes | bytearray | memoryview | str, expected: str | None = None) -> Message:
    """Decode and validate one payload. Raises :class:`MessageError` naming field and reason."""
    if type(payload) is bytes and (expected is None or expected == "obs"):
        m = _obs_fast()(payload)  # an obs as the publishers write it, else None
        if m is not None:
            return m  # type: ignore[no-any-return]
    return _decode(payload, expected)


def decode_obs(payload: bytes | bytearray | memoryview | str) -> Message:
    """``decode(payload, expected="obs")``: the same Obs, or the same MessageError (the
    twin's hot path: one per obs)."""
    if type(payload) is bytes:
        m = _obs_fast()(payload)  # an obs as the publishers write it, else None
        if m is not None:
            return m  # type: ignore[no-any-return]
    return _decode(payload, "obs")


def _decode(payload: bytes | bytearray | memoryview | str, expected: str | None = None) -> Message:
    """:func:`decode` the general way: any payload, and the error of any bad one."""
    try:
        if isinstance(payload, str):
            text = payload
        else:
            b = bytes(payload)
            # json.detect_encoding's answer for a payload that opens with "{" then a byte
            # that is not 0 (every object we write), without asking it
            enc = "utf-8" if b[:1] == b"{" and b[1:2] != b"\0" else json.detect_encoding(b)
            text = b.decode(enc, "surrogatepass")  # as json.loads does
        d, end = _DECODER.raw_decode(text) if text[:1] == "{" else (None, -1)
        if end != len(text):  # leading or trailing space, extra data, not an object: json's way
            d = _DECODER.decode(text)
    except (ValueError, UnicodeDecodeError, RecursionError) as e:  # deep nesting: RecursionError
        raise MessageError("<payload>", f"not JSON: {e}") from None
    return from_dict(d, expected)


# --------------------------------------------------------------------------- JSON Schema


def _schema_of(f: _F) -> dict[str, Any]:
    k = f.kind
    s: dict[str, Any]
    if k == "int":
        s = {"type": "integer"}
        if f.maximum is None:
            s["maximum"] = MAX_SAFE_INT
    elif k == "num":
        s = {"type": "number"}
    elif k == "num?":
        s = {"type": ["number", "null"]}
    elif k == "str":
        s = {"type": "string", "maxLength": f.max_len}
    elif k == "section":
        s = {"type": "string", "pattern": SECTION_RE.pattern}
    elif k == "bool":
        s = {"type": "boolean"}
    elif k == "nums":
        s = {"type": "array", "items": {"type": "number"}}
    elif k == "nums?":
        s = {"type": "array", "items": {"type": ["number", "null"]}}
    elif k == "ints":
        s = {"type": "array", "items": {"type": "integer"}}
    elif k == "counts":
        s = {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}}
    elif k == "cols":
        s = {
            "type": "object",
            "maxProperties": MAX_COLUMNS,
            "additionalProperties": {
                "type": "array",
                "items": {"type": "number"},
                "maxItems": f.max_len,
            },
        }
    elif k == "tree":
        s = {"type": "object"}
    else:  # pragma: no cover
        raise AssertionError(k)
    if f.max_items is not None:  # a bounded list: its entries carry the bounds
        s["maxItems"] = f.max_items
        for key, val in (("minimum", f.minimum), ("maximum", f.maximum)):
            if val is not None:
                s["items"][key] = val
        if f.doc:
            s["description"] = f.doc
        return s
    if f.minimum is not None:
        s["minimum"] = f.minimum
    if f.exclusive_minimum is not None:
        s["exclusiveMinimum"] = f.exclusive_minimum
    if f.maximum is not None:
        s["maximum"] = f.maximum
    if f.enum is not None:
        s["enum"] = list(f.enum)
    if f.doc:
        s["description"] = f.doc
    return s


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message type, as stored in MCAP."""
    specs = _ALL_SPECS[kind]
    props = {f.name: _schema_of(f) for f in specs}
    # every version this build reads validates: a field new in version n is absent below n
    props["v"] = {"enum": list(READ_VERSIONS), "description": "schema version"}
    props["type"] = {"const": kind, "description": "message type"}
    required = [f.name for f in specs if f.name not in _OPTIONAL.get(kind, set())]
    per_version: list[dict[str, Any]] = []
    for newer, by_kind in sorted(_NEW_IN.items()):
        new = sorted(by_kind.get(kind, set()))
        if not new:
            continue
        older = [v for v in READ_VERSIONS if v < newer]
        if older:
            per_version.append(
                {
                    "if": {"properties": {"v": {"enum": older}}},
                    "then": {"not": {"anyOf": [{"required": [n]} for n in new]}},
                }
            )
    out: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"hqm.{kind}.v{SCHEMA_VERSION}",
        "title": f"hqm.{kind}",
        "type": "object",
        "properties": props,
        "required": required,
        "additionalProperties": False,
    }
    if per_version:
        out["allOf"] = per_version
    if kind == "policy":  # the decision comes whole or not at all
        out["dependentRequired"] = {n: [m for m in POLICY_V3 if m != n] for n in POLICY_V3}
    if kind == "obs":  # the approach's counts likewise
        out["dependentRequired"] = {n: [m for m in OBS_UP_ETA if m != n] for n in OBS_UP_ETA}
    if kind == "obs":
        out["description"] = "One step of a section. b is a multiple of l (whole platoons)."
    if kind == "state":
        _state_schema(out, props)
    return out


def _b64_schema(what: str) -> dict[str, Any]:
    return {
        "type": "string",
        "contentEncoding": "base64",
        "pattern": "^[A-Za-z0-9+/]*={0,2}$",
        "description": what,
    }


def _state_schema(out: dict[str, Any], props: dict[str, Any]) -> None:
    """A state's arrays: JSON lists of numbers before version 7, base64 text at 7."""
    f8 = "base64 of the entries as little-endian IEEE-754 float64 (8 bytes each)"
    cols_old: dict[str, Any] = {}
    for name in ("ring", "decision_hist"):
        s = props[name]
        cols_old[name] = {"additionalProperties": s.pop("additionalProperties")}
        s["description"] += f" (v7: each column the {f8}, oldest first)"
    props["forecast"]["description"] += " (v7: its arrays as base64, see the v7 branch)"
    num = {"type": "number"}
    horizon = {
        "type": "object",
        "additionalProperties": False,
        "required": list(HORIZON64),
        "properties": {
            "H": {"type": "integer", "minimum": 1, "maximum": MAX_HISTORY},
            "L": _b64_schema(f"K experts' discounted losses: {f8}, K >= 1"),
            "wsum": num,
            "EX": _b64_schema(f"the experts issued at s, row s % H of K each (H*K): {f8}"),
            "PRED": _b64_schema(f"point issued at s, entry s % H (H): {f8}"),
            "LO": _b64_schema(f"interval low edge issued at s (H): {f8}"),
            "HI": _b64_schema(f"interval high edge issued at s (H, +inf: a fallback band): {f8}"),
            "VALID": _b64_schema(
                "issued at s / its score kept, row s % H of 2 (2*H): one byte 0 or 1 each"
            ),
            "a_lo": num,
            "a_hi": num,
            "Z": _b64_schema(
                f"the score ring's filled part, min(nz, window) in arrival order: {f8}"
            ),
            "window": {"type": "integer", "minimum": 1, "maximum": MAX_WINDOW},
            "nz": {"type": "integer", "minimum": 0, "maximum": MAX_SAFE_INT},
        },
    }
    fc64 = {
        "anyOf": [
            {"type": "object", "maxProperties": 0},
            {
                "type": "object",
                "additionalProperties": False,
                "required": list(FORECAST64),
                "properties": {
                    "t": {"type": "integer", "minimum": -1, "maximum": MAX_SAFE_INT},
                    **{k: num for k in FORECAST64[1:6]},
                    "hs": {"type": "array", "maxItems": MAX_HORIZONS, "items": horizon},
                },
            },
        ]
    }
    older = [v for v in READ_VERSIONS if v < STATE_B64_VERSION]
    newer = [v for v in READ_VERSIONS if v >= STATE_B64_VERSION]
    b64col = {"additionalProperties": _b64_schema(f8)}
    out.setdefault("allOf", []).extend(
        [
            {
                "if": {"properties": {"v": {"enum": older}}},
                "then": {"properties": cols_old},
            },
            {
                "if": {"properties": {"v": {"enum": newer}}},
                "then": {"properties": {"ring": b64col, "decision_hist": b64col, "forecast": fc64}},
            },
        ]
    )


def schema_name(kind: str) -> str:
    """The MCAP schema name of a message type."""
    return f"hqm.{kind}"


def key_of(section: str, kind: str, prefix: str = "hqm") -> str:
    """``<prefix>/<section>/<kind>``: the one place a key is built."""
    return f"{prefix}/{section}/{kind}"


def parse_key(key: str, prefix: str | None = None) -> tuple[str, str] | None:
    """``<prefix>/<section>/<kind>`` -> (section, kind), or None for a key of another shape
    (with ``prefix`` given: also for another prefix). The one place a key is taken apart."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[2] not in KINDS:
        return None
    if prefix is not None and parts[0] != prefix:
        return None
    return parts[1], parts[2]


_head_write = _head_writer()  # encode_head's writer (its specs are all defined by now)
