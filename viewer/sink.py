"""The rerun side of the viewer: payloads in, columns of scalars out, and the default blueprint.

:class:`RerunSink` is the one place that turns hqm messages into rerun data. It is fed one
payload at a time (``log_payload``) by the live path and by file conversion alike, buffers
messages per section and kind and sends them as one column per series with the columnar
API (``send_columns``), so a live run and the conversion of its recording log the same
entities, the same values on the same timelines. It never logs through rerun's
module-global recording: the :class:`rerun.RecordingStream` is passed in.

Timelines (every row carries all three, except the viewer's own counters: log_time only):

- ``sim_time`` (duration, ``t * dt_s``): the main timeline; a replay and its live run line up.
- ``step`` (sequence, the payload's ``t``).
- ``log_time`` (timestamp): the MCAP ``log_time`` / the live receive time. It comes from the
  caller, never from a clock in here, so converting a file twice gives identical data.

Entity paths, under ``<prefix>/<section>/`` (``prefix`` empty for a single source; one prefix
per file when several recordings are shown together):

==================================  =====================================================
``total/observed``                  obs m+n [veh]
``total/predicted``                 pred m_hat+n_hat [veh]
``m/observed``, ``m/predicted``     obs m, pred m_hat [veh]
``n/observed``, ``n/predicted``     obs n, pred n_hat [veh] (CAVs as vehicles)
``error/step``                      pred.error (fraction; null -> a gap)
``error/time_average``              mean of the non-null pred.error so far (the summary's)
``error/rolling``                   mean of the non-null pred.error of the last 300 s
``theta/T_s/learned``               params.T_s [s]
``theta/T_s/nominal``               obs.nominal_T_s: L/v(t) [s]
``theta/<c>/learned``               params rho, F_veh_per_h, gamma
``theta/<c>/paper_nominal``         the paper's nominal value (T 37 s, rho 0.5, F 3600, gamma 2)
``theta/<c>/paper_learned``         the paper's learned value (31 s, 0.9, 4000, 3)
``forecast/<H>s/forecast``          pred.forecast_total issued at t, logged at t+H [veh]
``forecast/<H>s/lo``, ``.../hi``    its 90 % interval (pred.forecast_lo/hi), at t+H: the band
                                    drawn against ``total/observed`` (sim_time and step
                                    timelines only: t+H has no log time yet)
``headway/delta_star``              policy.delta_star_s [s] (null: no finite headway -> a gap)
``headway/decided``                 policy.applied_s [s]: the headway the twin decided
                                    (schema 3, guarded decision; logged only when present)
``headway/model_best``              policy.model_best_s [s]: the candidate headway of least
                                    predicted delay in the twin's model (schema 5, method
                                    model; logged only when present)
``headway/applied``                 obs.headway_s [s]
``headway/commanded``               control.headway_s [s]
``approach/within_60s``             obs.up_eta_a + up_eta_b over the bins that arrive within
                                    60 s: vehicles the roadside unit sees reaching the section
                                    in the next minute (schema 4; logged only when present)
``approach/all``                    the same over every bin: all it sees on the approach [veh]
``load/shed``                       params.shed: the overload level the twin applied to each
                                    obs (schema 5; logged from a section's first shed obs on,
                                    0 for the full search)
``load/lag_s``, ``load/backlog``,   status.load of a live twin (schema 5): the lag [s] of the
``load/level``                      oldest sample waiting, the backlog [samples], the level
``load/trained/<k>``                status.load.shed: obs trained at shed level k so far
``load/dropped``                    status.rejected.overflow: samples the twin dropped at its
                                    full inbox so far (0 while none; listed in status.drops)
``rejected/<role>/total``           sum of status.rejected (0 when nothing was rejected)
``rejected/<role>/<reason>``        status.rejected counts, as published
==================================  =====================================================

A status-only key (the twin's ``hqm/_twin/status``) gets no tab of its own: its rejected
counts appear in every section's "rejected messages" view.

plus ``<prefix>/_viewer/rejected/<reason>``: the viewer's own count of payloads it could not
decode or place (on the ``log_time`` timeline only: a payload that does not decode has no step).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from hqm_twin.twin import hqm
from hqm_twin.twin import messages as M
from hqm_twin.twin.trainer import TrainerConfig
from rerun.encodings import TimeRange, TimeRangeBoundary

THETA = ("T_s", "rho", "F_veh_per_h", "gamma")
# The paper's values (PAPER.md), from the core: nominal testbed and what it learned.
PAPER_NOMINAL: dict[str, float] = dict(zip(THETA, hqm.NOMINAL.as_tuple(), strict=True))
PAPER_LEARNED: dict[str, float] = dict(zip(THETA, hqm.PAPER_LEARNED.as_tuple(), strict=True))
THETA_LABEL = {
    "T_s": "T [s]",
    "rho": "ρ",
    "F_veh_per_h": "F [veh/h]",
    "gamma": "γ",
}
VIEWER_ENTITY = "_viewer"
ROLLING_WINDOW_S = 300.0  # the running error: mean of the non-null errors of the last 300 s
APPROACH_SOON_S = 60.0  # approach/within_60s: the roadside unit's bins arriving within this
_STATUS_KINDS = frozenset({"status", "control", "announce"})

TIMELINE_SIM = "sim_time"
TIMELINE_STEP = "step"
TIMELINE_LOG = "log_time"

# name, colour, width per series (the last path parts under a section)
_OBSERVED = (40, 40, 40)
_PREDICTED = (230, 90, 20)
_STYLE: dict[str, tuple[str, tuple[int, int, int], float]] = {
    "total/observed": ("observed m+n", _OBSERVED, 1.5),
    "total/predicted": ("predicted m̂+n̂", _PREDICTED, 1.5),
    "m/observed": ("m observed", _OBSERVED, 1.0),
    "m/predicted": ("m̂ predicted", _PREDICTED, 1.0),
    "n/observed": ("n observed", _OBSERVED, 1.0),
    "n/predicted": ("n̂ predicted", _PREDICTED, 1.0),
    "error/step": ("error per step", (200, 60, 60), 1.0),
    "error/time_average": ("time-averaged error", (20, 20, 160), 2.0),
    "error/rolling": (f"running error ({ROLLING_WINDOW_S:g} s mean)", (200, 130, 0), 1.5),
    "headway/delta_star": ("Δ* model headway", _PREDICTED, 2.0),
    "headway/decided": ("twin's decided headway", (150, 60, 200), 1.5),
    "headway/model_best": ("model's least-delay headway", (20, 130, 60), 1.0),
    "headway/applied": ("applied headway", _OBSERVED, 1.5),
    "headway/commanded": ("commanded headway", (60, 140, 60), 1.0),
    "approach/within_60s": ("arriving within 60 s", _OBSERVED, 1.5),
    "approach/all": ("on the approach (all it sees)", (120, 120, 120), 1.0),
    "load/shed": ("shed level applied (0 full search .. 4 persistence)", (200, 40, 40), 1.5),
    "load/lag_s": ("twin lag [s]", (20, 20, 160), 1.5),
    "load/backlog": ("twin backlog [samples]", (120, 120, 120), 1.0),
    "load/level": ("twin shed level now", (200, 130, 0), 1.0),
    "load/dropped": ("obs dropped at the twin's full inbox", (0, 0, 0), 2.0),
}
_TRAINED_COLORS = ((60, 140, 60), (20, 20, 160), (150, 60, 200), (200, 130, 0), (200, 40, 40))
for _k, _col in enumerate(_TRAINED_COLORS):
    _STYLE[f"load/trained/{_k}"] = (f"obs trained at shed level {_k}", _col, 1.0)
for _c in THETA:
    _STYLE[f"theta/{_c}/learned"] = (f"{THETA_LABEL[_c]} learned", _PREDICTED, 2.0)
    _STYLE[f"theta/{_c}/paper_nominal"] = (f"paper nominal {PAPER_NOMINAL[_c]:g}", (120,) * 3, 1.0)
    _STYLE[f"theta/{_c}/paper_learned"] = (
        f"paper learned {PAPER_LEARNED[_c]:g}",
        (60, 90, 200),
        1.0,
    )
_STYLE["theta/T_s/nominal"] = ("nominal L/v(t)", _OBSERVED, 1.5)
_FORECAST = (20, 130, 60)
FORECAST_H_S = TrainerConfig().horizons_s  # a plot each in the default blueprint


def _forecast_style(rel: str) -> tuple[str, tuple[int, int, int], float] | None:
    """forecast/<H>s/forecast|lo|hi: the published forecast and its band, at t+H."""
    parts = rel.split("/")
    if len(parts) != 3 or parts[0] != "forecast":
        return None
    h = parts[1]
    if parts[2] == "forecast":
        return (f"forecast issued t−{h}", _FORECAST, 1.5)
    return (f"90 % interval {parts[2]} (issued t−{h})", (120, 190, 140), 1.0)


# a second recording shown beside the first (a what-if beside its original): other colours
_VARIANT = {_OBSERVED: (130, 130, 130), _PREDICTED: (20, 130, 220)}


class PayloadSink(Protocol):
    """What the live loop feeds: :class:`RerunSink`, or several of them (``LiveView``)."""

    def log_payload(
        self, key: str, payload: bytes | bytearray | memoryview, log_time_ns: int
    ) -> bool: ...

    def count_rejected(self, reason: str, n: int = 1) -> None: ...

    def tick(self) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict[str, Any]: ...


@dataclass
class _Rows:
    """Messages of one kind of one section waiting to be sent, with their log times."""

    msgs: list[M.Message] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)


@dataclass
class _SectionState:
    error_sum: float = 0.0
    error_count: int = 0
    # the rolling window: (sim time [s], error) of the non-null errors in the last window
    window: deque[tuple[float, float]] = field(default_factory=deque)
    window_sum: float = 0.0
    shed_seen: bool = False  # a params with shed > 0 came: load/shed is logged from then on


def section_root(prefix: str, section: str) -> str:
    return f"{prefix.strip('/')}/{section}" if prefix.strip("/") else section


def _f64(values: list[Any]) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


class RerunSink:
    """Log hqm payloads into a passed-in :class:`rerun.RecordingStream`.

    ``log_payload(key, payload, log_time_ns)`` decodes one payload (a malformed one is counted
    under ``<prefix>/_viewer/rejected/<reason>`` and skipped, never raised) and buffers it;
    the buffer is sent as one column per series (``send_columns``) once ``flush_rows``
    messages are pending or ``flush_interval_s`` has passed since the last send (``None``:
    only on ``flush``/``close``; file conversion uses that with ``flush_rows=8192``).
    ``close()`` sends what is left and flushes the stream; it does not disconnect
    it (the owner does). Every message of a kind gives exactly one row in each series of
    that kind; a null (pred.error, policy.delta_star_s) gives an empty row: a gap, not a zero.

    ``prefix`` puts every entity under ``<prefix>/`` and into every series name, and
    ``variant=1`` switches observed/predicted colours, so a what-if re-run can be shown
    beside its original in the same plots. With ``blueprint=True`` the sink sends the
    default blueprint (:func:`default_blueprint`) whenever it sees a new section, so a live
    viewer lays itself out as sections appear.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        prefix: str = "",
        variant: int = 0,
        flush_rows: int = 65536,
        flush_interval_s: float | None = 0.5,
        blueprint: bool = True,
        key_prefix: str = "hqm",
    ) -> None:
        if flush_rows < 1:
            raise ValueError("flush_rows must be >= 1")
        if flush_interval_s is not None and flush_interval_s < 0:
            raise ValueError("flush_interval_s must be >= 0 or None")
        self.rec = rec
        self.prefix = prefix.strip("/")
        self.variant = variant
        self.flush_rows = flush_rows
        self.flush_interval_s = flush_interval_s
        self.blueprint = blueprint
        self.key_prefix = key_prefix
        self._rows: dict[tuple[str, str], _Rows] = {}
        self._rejected_rows: dict[str, list[tuple[int, int]]] = {}  # reason -> (log_ns, count)
        self._styled: set[str] = set()
        self._sections: dict[str, _SectionState] = {}
        self._kinds: dict[str, set[str]] = {}
        self._pending = 0
        self._last_flush = time.monotonic()
        self.logged: Counter[str] = Counter()  # messages logged, per kind
        self.rejected: Counter[str] = Counter()  # the viewer's own, per reason
        self.rows = 0  # rows sent, all series
        self._closed = False

    # ------------------------------------------------------------------ public
    @property
    def sections(self) -> list[str]:
        """Every section seen, including status-only keys such as the twin's ``_twin``."""
        return sorted(self._sections)

    @property
    def data_sections(self) -> list[str]:
        """Sections with traffic data (obs, pred, params or policy): one tab each."""
        return sorted(s for s, k in self._kinds.items() if k - _STATUS_KINDS)

    @property
    def status_sections(self) -> list[str]:
        """Sections that carried only status/control so far."""
        return sorted(s for s, k in self._kinds.items() if not k - _STATUS_KINDS)

    def stats(self) -> dict[str, Any]:
        return {
            "logged": dict(sorted(self.logged.items())),
            "rejected": dict(sorted(self.rejected.items())),
            "sections": self.sections,
            "rows": self.rows,
        }

    def log_payload(
        self, key: str, payload: bytes | bytearray | memoryview, log_time_ns: int
    ) -> bool:
        """Log one payload received on ``key``. Returns False if it was rejected (and counted)."""
        if self._closed:
            raise RuntimeError("RerunSink is closed")
        parsed = M.parse_key(key)
        if parsed is None or not str(key).startswith(self.key_prefix + "/"):
            self._reject("bad_key", log_time_ns)
            return False
        section, kind = parsed
        if kind == "state":
            return True  # a snapshot (resume/replay state): nothing to plot
        try:
            msg = M.decode(payload, expected=kind)
        except M.MessageError as e:
            self._reject(e.code, log_time_ns)
            return False
        if msg.section != section:
            self._reject("key_mismatch", log_time_ns)
            return False
        self.log_message(msg, log_time_ns)
        return True

    def log_message(self, msg: M.Message, log_time_ns: int) -> None:
        """Log one decoded message (the payload's ``t``/``dt_s`` give the simulation time)."""
        sec = msg.section
        if sec not in self._sections:
            self._sections[sec] = _SectionState()
        kinds = self._kinds.setdefault(sec, set())
        if msg.KIND not in kinds:
            had_data = bool(kinds - _STATUS_KINDS)
            kinds.add(msg.KIND)
            # a new section, or a status-only one that just got data: lay it out
            if self.blueprint and (len(kinds) == 1 or (not had_data and kinds - _STATUS_KINDS)):
                self.send_blueprint()
        rows = self._rows.get((sec, msg.KIND))
        if rows is None:
            rows = self._rows[(sec, msg.KIND)] = _Rows()
        rows.msgs.append(msg)
        rows.log_ns.append(int(log_time_ns))
        self.logged[msg.KIND] += 1
        self._pending += 1
        self._maybe_flush()

    def count_rejected(self, reason: str, n: int = 1) -> None:
        """Count samples that never reached the sink (e.g. ``overflow`` of a live queue)."""
        if n > 0:
            self.rejected[reason] += n

    def tick(self) -> None:
        """Send the buffered rows if ``flush_interval_s`` has passed (call it when idle)."""
        self._maybe_flush()

    def flush(self) -> None:
        """Send every buffered message as one column per series."""
        for (sec, kind), rows in self._rows.items():
            if rows.msgs:
                self._send_kind(sec, kind, rows)
                rows.msgs.clear()
                rows.log_ns.clear()
        for reason, rej in self._rejected_rows.items():
            if rej:
                self._send_rejected(reason, rej)
                rej.clear()
        self._pending = 0
        self._last_flush = time.monotonic()

    def send_blueprint(self) -> None:
        self.rec.send_blueprint(
            default_blueprint(
                [(self.prefix, s) for s in self.data_sections],
                [(self.prefix, s) for s in self.status_sections],
            )
        )

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self.rec.flush()
        self._closed = True

    # ------------------------------------------------------------------ internals
    def _reject(self, reason: str, log_time_ns: int) -> None:
        self.rejected[reason] += 1
        self._rejected_rows.setdefault(reason, []).append((int(log_time_ns), self.rejected[reason]))
        self._pending += 1
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        if self._pending >= self.flush_rows or (
            self.flush_interval_s is not None
            and self._pending
            and time.monotonic() - self._last_flush >= self.flush_interval_s
        ):
            self.flush()

    def _style(self, path: str, rel: str) -> None:
        """Static series name/colour/width, sent as a static column (``send_columns`` with
        no index) like the data, not through rerun's batcher: the chunk order in the file,
        and so the file, does not depend on thread timing."""
        self._styled.add(path)
        label = f"{self.prefix}: " if self.prefix else ""
        style = _STYLE.get(rel) or _forecast_style(rel)
        if style is None:  # rejected/<role>/<reason>, _viewer/rejected/<reason>
            cols = rr.SeriesLines.columns(names=[label + rel.replace("/", " ")])
        else:
            name, color, width = style
            if self.variant:
                color = _VARIANT.get(color, color)
            cols = rr.SeriesLines.columns(names=[label + name], colors=[color], widths=[width])
        self.rec.send_columns(path, indexes=[], columns=cols)

    def _send_rejected(self, reason: str, rej: list[tuple[int, int]]) -> None:
        root = f"{self.prefix}/{VIEWER_ENTITY}" if self.prefix else VIEWER_ENTITY
        path = f"{root}/rejected/{rr.escape_entity_path_part(reason)}"
        if path not in self._styled:
            self._style(path, f"undecodable {reason}")
        log_ts = np.asarray([r[0] for r in rej], dtype=np.int64).astype("datetime64[ns]")
        # log_time only: a payload that does not decode has no step
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn(TIMELINE_LOG, timestamp=log_ts)],
            columns=rr.Scalars.columns(scalars=_f64([r[1] for r in rej])),
        )
        self.rows += len(rej)

    def _send_forecasts(
        self, root: str, msgs: list[Any], steps: np.ndarray, dts: np.ndarray
    ) -> None:
        """Each horizon's published forecast and its interval, logged at the time it is for
        (t+H), so that the plot holds it against the observation it forecast."""
        by_h: dict[tuple[int, str], list[int]] = {}
        for i, m in enumerate(msgs):
            for k, h in enumerate(m.forecast_h_s):
                by_h.setdefault((h, "forecast"), []).append(i)
                if k < len(m.forecast_lo):
                    by_h.setdefault((h, "band"), []).append(i)
        for (h, what), idx in sorted(by_h.items()):
            ix = np.asarray(idx)
            target = steps[ix] + np.rint(h / dts[ix]).astype(np.int64)
            sim_ns = np.rint(target * dts[ix] * 1e9).astype(np.int64).astype("timedelta64[ns]")
            sub = [
                rr.TimeColumn(TIMELINE_SIM, duration=sim_ns),
                rr.TimeColumn(TIMELINE_STEP, sequence=target),
            ]
            names = ("forecast",) if what == "forecast" else ("lo", "hi")
            for name in names:
                attr = {"forecast": "forecast_total", "lo": "forecast_lo", "hi": "forecast_hi"}
                vals = _f64(
                    [getattr(msgs[i], attr[name])[msgs[i].forecast_h_s.index(h)] for i in idx]
                )
                rel = f"forecast/{h}s/{name}"
                path = f"{root}/{rel}"
                if path not in self._styled:
                    self._style(path, rel)
                self.rec.send_columns(path, indexes=sub, columns=rr.Scalars.columns(scalars=vals))
                self.rows += len(idx)

    def _send_kind(self, sec: str, kind: str, rows: _Rows) -> None:
        msgs = rows.msgs
        root = section_root(self.prefix, sec)
        steps = np.fromiter((m.t for m in msgs), dtype=np.int64, count=len(msgs))
        dts = np.fromiter((m.dt_s for m in msgs), dtype=np.float64, count=len(msgs))
        sim_ns = np.rint(steps * dts * 1e9).astype(np.int64).astype("timedelta64[ns]")
        log_ts = np.asarray(rows.log_ns, dtype=np.int64).astype("datetime64[ns]")
        indexes = [
            rr.TimeColumn(TIMELINE_SIM, duration=sim_ns),
            rr.TimeColumn(TIMELINE_STEP, sequence=steps),
            rr.TimeColumn(TIMELINE_LOG, timestamp=log_ts),
        ]

        def send(rel: str, values: np.ndarray | list[float | None]) -> None:
            path = f"{root}/{rel}"
            if path not in self._styled:
                self._style(path, rel)
            if isinstance(values, np.ndarray):
                column = rr.Scalars.columns(scalars=values)
            else:  # with nulls: a null is an empty row, the plot shows a gap there
                lengths = np.fromiter(
                    (v is not None for v in values), dtype=np.int32, count=len(values)
                )
                flat = _f64([v for v in values if v is not None])
                column = rr.Scalars.columns(scalars=flat).partition(lengths)
            self.rec.send_columns(path, indexes=indexes, columns=column)
            self.rows += len(values)

        def col(name: str) -> np.ndarray:
            return _f64([getattr(m, name) for m in msgs])

        if kind == "obs":
            m_, n_ = col("m"), col("n")
            send("total/observed", m_ + n_)
            send("m/observed", m_)
            send("n/observed", n_)
            send("theta/T_s/nominal", col("nominal_T_s"))
            send("headway/applied", col("headway_s"))
            # v4: the roadside unit's view of the approach (absent on older or synthetic obs)
            if any(getattr(m, "up_eta_bin_s", None) is not None for m in msgs):
                soon: list[float | None] = []
                seen: list[float | None] = []
                for m in msgs:
                    ua, ub = getattr(m, "up_eta_a", ()), getattr(m, "up_eta_b", ())
                    if getattr(m, "up_eta_bin_s", None) is None:
                        soon.append(None)
                        seen.append(None)
                        continue
                    k60 = int(APPROACH_SOON_S // m.up_eta_bin_s)  # type: ignore[attr-defined]
                    soon.append(float(sum(ua[:k60]) + sum(ub[:k60])))
                    seen.append(float(sum(ua) + sum(ub)))
                send("approach/within_60s", soon if None in soon else _f64(soon))
                send("approach/all", seen if None in seen else _f64(seen))
        elif kind == "pred":
            mh, nh = col("m_hat"), col("n_hat")
            send("total/predicted", mh + nh)
            send("m/predicted", mh)
            send("n/predicted", nh)
            errors: list[float | None] = [m.error for m in msgs]  # type: ignore[attr-defined]
            st = self._sections[sec]
            avg: list[float | None] = []
            rolling: list[float | None] = []
            win = st.window
            for m, e in zip(msgs, errors, strict=True):
                now = m.t * m.dt_s
                if e is not None:
                    st.error_sum += e
                    st.error_count += 1
                    win.append((now, e))
                    st.window_sum += e
                while win and win[0][0] <= now - ROLLING_WINDOW_S:
                    st.window_sum -= win.popleft()[1]
                avg.append(st.error_sum / st.error_count if st.error_count else None)
                rolling.append(max(st.window_sum, 0.0) / len(win) if win else None)
            send("error/step", errors if None in errors else _f64(errors))
            send("error/time_average", avg if None in avg else _f64(avg))
            send("error/rolling", rolling if None in rolling else _f64(rolling))
            self._send_forecasts(root, msgs, steps, dts)
        elif kind == "params":
            for c in THETA:
                send(f"theta/{c}/learned", col(c))
                send(f"theta/{c}/paper_nominal", np.full(len(msgs), PAPER_NOMINAL[c]))
                send(f"theta/{c}/paper_learned", np.full(len(msgs), PAPER_LEARNED[c]))
            shed = col("shed")
            st = self._sections[sec]
            st.shed_seen = st.shed_seen or bool(shed.any())
            if st.shed_seen:  # a twin that never shed logs no such series (as before v5)
                send("load/shed", shed)
        elif kind == "policy":
            d: list[float | None] = [m.delta_star_s for m in msgs]  # type: ignore[attr-defined]
            send("headway/delta_star", d if None in d else _f64(d))
            # v3 (guarded decision): what the twin chose beside the closed form Δ*
            a: list[float | None] = [getattr(m, "applied_s", None) for m in msgs]
            if any(x is not None for x in a):
                send("headway/decided", a if None in a else _f64(a))
            # v5 (method model): the model's candidate of least predicted delay
            mb: list[float | None] = [getattr(m, "model_best_s", None) for m in msgs]
            if any(x is not None for x in mb):
                send("headway/model_best", mb if None in mb else _f64(mb))
        elif kind == "control":
            send("headway/commanded", col("headway_s"))
        elif kind == "status":
            # per role: the total rejected (0 when none), then one series per (role, reason)
            # with a row for each status message that carries it
            by_role: dict[str, list[int]] = {}
            for i, m in enumerate(msgs):
                by_role.setdefault(m.role, []).append(i)  # type: ignore[attr-defined]
            for role, idx in by_role.items():
                ix = np.asarray(idx)
                rel = f"rejected/{rr.escape_entity_path_part(role or 'unknown')}/total"
                path = f"{root}/{rel}"
                if path not in self._styled:
                    self._style(path, rel)
                tot = _f64([sum(msgs[i].rejected.values()) for i in idx])  # type: ignore[attr-defined]
                sub = [
                    rr.TimeColumn(TIMELINE_SIM, duration=sim_ns[ix]),
                    rr.TimeColumn(TIMELINE_STEP, sequence=steps[ix]),
                    rr.TimeColumn(TIMELINE_LOG, timestamp=log_ts[ix]),
                ]
                self.rec.send_columns(path, indexes=sub, columns=rr.Scalars.columns(scalars=tot))
                self.rows += len(idx)
            # v5: the live twin's load (lag, backlog, level), a row per status that has it
            loaded = [i for i, m in enumerate(msgs) if getattr(m, "load", None)]
            if loaded:
                ix = np.asarray(loaded)
                sub = [
                    rr.TimeColumn(TIMELINE_SIM, duration=sim_ns[ix]),
                    rr.TimeColumn(TIMELINE_STEP, sequence=steps[ix]),
                    rr.TimeColumn(TIMELINE_LOG, timestamp=log_ts[ix]),
                ]
                series: dict[str, list[Any]] = {
                    name: [msgs[i].load.get(name) for i in loaded]  # type: ignore[attr-defined]
                    for name in ("lag_s", "backlog", "level")
                }
                # what it shed and what it lost: obs trained per level, obs dropped (overflow)
                for k in range(len(_TRAINED_COLORS)):
                    series[f"trained/{k}"] = [
                        msgs[i].load.get("shed", {}).get(str(k))  # type: ignore[attr-defined]
                        for i in loaded
                    ]
                series["dropped"] = [msgs[i].rejected.get("overflow", 0) for i in loaded]  # type: ignore[attr-defined]
                for name, raw in series.items():
                    path = f"{root}/load/{name}"
                    if path not in self._styled:
                        self._style(path, f"load/{name}")
                    col_ = rr.Scalars.columns(scalars=_f64(raw))
                    self.rec.send_columns(path, indexes=sub, columns=col_)
                    self.rows += len(loaded)
            groups: dict[tuple[str, str], list[int]] = {}
            for i, m in enumerate(msgs):
                for reason in m.rejected:  # type: ignore[attr-defined]
                    groups.setdefault((m.role, reason), []).append(i)  # type: ignore[attr-defined]
            for (role, reason), idx in groups.items():
                ix = np.asarray(idx)
                rel = (
                    f"rejected/{rr.escape_entity_path_part(role or 'unknown')}/"
                    f"{rr.escape_entity_path_part(reason)}"
                )
                path = f"{root}/{rel}"
                if path not in self._styled:
                    self._style(path, rel)
                vals = _f64([msgs[i].rejected[reason] for i in idx])  # type: ignore[attr-defined]
                sub = [
                    rr.TimeColumn(TIMELINE_SIM, duration=sim_ns[ix]),
                    rr.TimeColumn(TIMELINE_STEP, sequence=steps[ix]),
                    rr.TimeColumn(TIMELINE_LOG, timestamp=log_ts[ix]),
                ]
                self.rec.send_columns(path, indexes=sub, columns=rr.Scalars.columns(scalars=vals))
                self.rows += len(idx)


# ---------------------------------------------------------------------- blueprint


def _paths(roots: list[str], rel: str) -> list[str]:
    return [f"/{r}/{rel}" for r in roots]


# every plot opens on the whole run (not a window behind the time cursor)
_WHOLE_RUN = rrb.TimeAxis(
    view_range=TimeRange(start=TimeRangeBoundary.infinite(), end=TimeRangeBoundary.infinite())
)
_LEGEND_HIDDEN = rrb.PlotLegend(visible=False)  # small plots: the legend would cover the data


def _plot(name: str, contents: list[str], *, legend: bool = True) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        axis_x=_WHOLE_RUN,
        plot_legend=None if legend else _LEGEND_HIDDEN,
    )


def section_blueprint(
    section: str, prefixes: Iterable[str], status_roots: Iterable[str] = ()
) -> rrb.Container:
    """The layout of one section; with several prefixes their series share each plot.
    ``status_roots`` are entity roots of status-only keys (the twin's ``hqm/_twin/status``)
    whose rejected counts belong in every section's rejected view."""
    prefixes = list(prefixes)
    roots = [section_root(p, section) for p in prefixes]
    total = _plot(
        f"{section}: total m+n, observed vs predicted [veh]",
        [f"+ {p}/**" for p in _paths(roots, "total")],
    )
    error = _plot(
        f"{section}: prediction error |Δ(m+n)|/(m+n)",
        [f"+ {p}/**" for p in _paths(roots, "error")],
    )
    m = _plot(f"{section}: m against m̂ [veh]", [f"+ {p}/**" for p in _paths(roots, "m")])
    n = _plot(f"{section}: n against n̂ [veh]", [f"+ {p}/**" for p in _paths(roots, "n")])
    theta = [
        _plot(
            f"{section}: θ {THETA_LABEL[c]} (orange learned, grey/black nominal)",
            [f"+ {p}/**" for p in _paths(roots, f"theta/{c}")],
            legend=False,
        )
        for c in THETA
    ]
    forecasts = [
        _plot(
            f"{section}: {h}-s forecast and its 90 % band against the observed m+n [veh]",
            [f"+ {p}/**" for p in _paths(roots, f"forecast/{h}s")]
            + _paths(roots, "total/observed"),
        )
        for h in FORECAST_H_S
    ]
    headway = _plot(
        f"{section}: Δ* and applied headway [s]",
        [f"+ {p}/**" for p in _paths(roots, "headway")],
    )
    rejected = _plot(
        f"{section}: rejected messages",
        [f"+ {p}/**" for p in _paths([*roots, *status_roots], "rejected")]
        + [f"+ /{section_root(p, VIEWER_ENTITY)}/**" for p in prefixes],
    )
    approach = _plot(
        f"{section}: approach, vehicles the roadside unit sees arriving [veh]",
        [f"+ {p}/**" for p in _paths(roots, "approach")],
    )
    load = _plot(
        f"{section}: overload (shed level applied; twin lag [s], backlog, level)",
        [f"+ {p}/**" for p in _paths([*roots, *status_roots], "load")],
    )
    return rrb.Vertical(
        total,
        rrb.Horizontal(*forecasts),
        rrb.Horizontal(error, m, n, approach, load, column_shares=[2, 1, 1, 1, 1]),
        rrb.Horizontal(*theta, headway, rejected, column_shares=[1, 1, 1, 1, 1.5, 1]),
        row_shares=[3, 2, 2, 2],
        name=section,
    )


def default_blueprint(
    sources: Iterable[tuple[str, str]], status_sources: Iterable[tuple[str, str]] = ()
) -> rrb.Blueprint:
    """The first screen answers "is the twin tracking?": the total m+n plot big, the error
    beside m and n, then θ, Δ* and rejected counts. One tab per section; ``sources`` are
    (prefix, section) pairs, and several prefixes of one section share its plots.
    ``status_sources`` are (prefix, section) pairs that carry only status (the twin's own
    ``_twin``): no tab of their own, their rejected counts shown in every tab."""
    by_section: dict[str, list[str]] = {}
    for prefix, section in sources:
        lst = by_section.setdefault(section, [])
        if prefix not in lst:
            lst.append(prefix)
    status_roots = sorted({section_root(p, s) for p, s in status_sources})
    tabs = [section_blueprint(s, by_section[s], status_roots) for s in sorted(by_section)]
    if not tabs:
        root: rrb.Container = rrb.Vertical(
            rrb.TimeSeriesView(name="waiting for hqm/**", origin="/")
        )
    elif len(tabs) == 1:
        root = tabs[0]
    else:
        root = rrb.Tabs(*tabs)
    return rrb.Blueprint(
        root,
        rrb.TimePanel(timeline=TIMELINE_SIM),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )
