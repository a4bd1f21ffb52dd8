"""The twin core: one loop step, ``handle(key, payload) -> outputs``, shared by live and replay.

A :class:`TwinCore` folds a stream of obs samples into per-section trainer state and returns
the messages to publish (bytes, ready for zenoh or MCAP). It reads no clock and draws only from
its own seeded generators, so its output stream is a pure function of the input stream, the
config and the seed: the live twin hands it zenoh samples, replay hands it MCAP records, and
"it replays identically" means "it ran identically".

Overload (``handle(key, payload, shed)``): the level asks the trainer to shed its search — 0
the full search, 1 one move at most, 2 θ held on a section whose θ did not change at its last
step (except every 4th step), 3 θ held, 4 θ held with a persistence forecast (nothing learnt by
the forecast) and the model decision's verdict held: where the twin is sure, the verdict of the
section's last model run since its last snapshot is applied again (the rules and the closed
form still read this step's θ and b), the model runs only when there is none (twin/trainer.py
``SHED_LEVELS``; a section restored from a snapshot holds none, as the live section did after
writing it, so ``replay --from`` verifies too). Every obs is still answered: pred, params,
policy; at level 4 a section's due snapshot waits for its next obs below 4 (at most
``SNAPSHOT_DEFER`` periods). The level applied is the params' ``shed`` (schema 5, absent at 0)
and counted in :attr:`TwinCore.shed_counts`; applying it again to the same state gives the same
level, so replay feeds the recorded levels back and verifies byte for byte. The live twin picks
the level from its inbox lag (bus/twin_service.py); the core reads no clock for it. Steps a
``t_gap`` fills run at level 3 whenever the obs is shed at 1-3, at 4 at 4 (at 0 otherwise).

Stream rules (each counted per reason in :attr:`TwinCore.rejected` / :attr:`TwinCore.events`,
logged once per reason with key and seq, and reported in ``status``). A rejected sample never
changes any state.

=================  ======================================================================
not_json ...       decode errors: every :class:`~.messages.MessageError` code (not_json,
                   missing, wrong_type, nan, negative, range, platoon, version, type,
                   unknown_field, invalid) rejects the sample; so does (as ``range``) a first
                   obs whose dt_s is too short for the trainer's history ring. ``range``: a
                   value outside its physical range (messages.py: counts <= 10,000, dt_s in
                   [0.1, 60] s, t and seq <= 2**53, L_m <= 100 km, speeds <= 300 km/h ...).
joined_late        (event) a section's first obs has seq > 0: this twin joined its run late
                   (or restarted without state); ``missed_before_join`` counts the seqs before
                   it (never silently lost), and its output seq starts at that obs seq, so it
                   never reuses one a twin before it published in the same run.
section_cap        a new section while ``max_sections`` are served (a clear, counted refusal).
retired (event)    a section silent for ``idle_rounds`` rounds (a round: as many well-formed
                   obs, served or refused, as there are sections; the stream's clock, not the
                   wall's; a flood far faster than the real sections ages them too) is retired and
                   leaves a tombstone (run_id, last seq and t, output seq, θ; at most
                   ``max_sections`` kept). ``resume`` (event): its run comes back; it starts
                   from its last θ on the empty road (like ``reanchor``) and its output seq
                   goes on, never reused. Seq and t must still move forward.
internal           an exception while handling the sample: logged with its traceback, the
                   section's state dropped (``section_reset`` event), the loop goes on.
bad_key            the key is not ``<prefix>/<section>/obs``.
key_mismatch       the payload's section is not the key's.
foreign_run        a run_id other than the section's current run, with seq > 0.
restart (event)    a new run_id with seq = 0: the publisher restarted; the section starts afresh
                   (new trainer from θ₀, new generator), its output seq restarts at 0.
inconsistent       l or dt_s changed within a run.
duplicate          seq equal to the last accepted seq.
out_of_order       seq below the last accepted seq, or t not after the last accepted t.
seq_gap (event)    seq jumped: counted (messages lost upstream), the obs is used.
t_gap (event)      t jumped by g > 1: the g − 1 missing steps are filled with the mean inflow
                   of the last minute (no platoons) and the last observed count, then the obs
                   is used. A gap longer than ``max_gap_s`` instead re-anchors (``reanchor``
                   event): a fresh model state at the current θ.
=================  ======================================================================
"""

from __future__ import annotations

import logging
import math
import zlib
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from itertools import chain
from typing import Any, Protocol

import numpy as np
from hqm_twin.twin import forecast
from hqm_twin.twin.b64 import f8_text
from hqm_twin.twin.messages import (
    MAX_HEADWAY_S,
    SHED_VERSION,
    STATE_B64_VERSION,
    STATE_COMPACT_VERSION,
    Control,
    MessageError,
    Obs,
    Params,
    Policy,
    Pred,
    State,
    Status,
    decode,
    decode_obs,
    encode_head,
    encode_values_head,
    key_of,
    new_memo,
    parse_key,
)
from hqm_twin.twin.policy import (
    MODEL_DRAIN_S,
    MODEL_GRID_S,
    HeadwayPolicy,
    ModelChoice,
    ThetaWindow,
    decide_model_values,
    decide_values,
    delta_star,
    model_choice,
    unsure,
)
from hqm_twin.twin.snapshot import (
    SnapshotError,
    columns,
    config_digest,
    restore_trainer,
    trainer_fields,
)
from hqm_twin.twin.trainer import SHED_LEVELS, Trainer, TrainerConfig

log = logging.getLogger("hqm.twin")
DECISIONS = ("guarded", "closed_form", "model")
SNAPSHOT_PHASES = ("section", "boundary")
PHASE_STEPS = 4096  # a section's snapshot phase: crc32(name) mod this, in 1/this of a period
# periods a due snapshot may wait at shed level 4 (a snapshot costs ~6 ms, ~100 µs per obs at
# snapshot_s = 60 and 1 Hz: more than a level-4 step); the next one past them goes out at 4
SNAPSHOT_DEFER = 4


@dataclass(frozen=True)
class TwinConfig:
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    seed: int = 1
    close_loop: bool = False
    max_gap_s: float = 300.0
    prefix: str = "hqm"
    max_sections: int = 5_000  # sections served at once (~200 kB each); beyond: refused
    idle_rounds: int = 3600  # retire a section silent this many rounds (0: never)
    # a ``state`` message per section every snapshot_s of simulated time (0: none)
    snapshot_s: float = 60.0
    # "section": each section takes its state at its own phase of the period (from a hash of
    # its name), so N sections spread their snapshots over the period instead of N at once on
    # its boundary; "boundary": all on the stream period's boundary t = k·snapshot_s (every
    # config stored without the key, so its recording replays byte for byte)
    snapshot_phase: str = "section"
    # "model" (the default): the learned HQM tests candidate headways and the closed form is
    # published beside (twin/policy.decide_model; schema 5). In closed loop on the hard-platoon
    # testbed the guarded closed form moved single seeds by -5.3 % / +2.4 % (noise of a
    # perturbed run) where SUMO's sweeps show no headway better than 0; the model predicts
    # none and applies 0.
    # "guarded": apply Δ* only when sure (twin/policy.decide), publish both (schema 3);
    # "closed_form": the first build's, Δ* as computed. A config without the key (every
    # recording before schema 3) is "closed_form", so it replays byte for byte.
    # "model": the learned HQM tests candidate headways (twin/policy.decide_model; schema 5).
    decision: str = "model"
    # the digest of the dict this config was read from (``from_dict``: a recording's own
    # config), so that a recording made before a key existed keeps the digest its live twin
    # computed: a key added later, filled with its "absent" value, changes to_dict() but not
    # what that twin hashed. Not a field of the config: not compared, not in to_dict().
    stored_digest: str | None = field(default=None, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        errs = []
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            errs.append(f"seed: expected an integer, got {self.seed!r}")
        elif not 0 <= self.seed < 2**63:
            errs.append(f"seed: {self.seed} is outside [0, 2**63)")
        g = self.max_gap_s
        if isinstance(g, bool) or not isinstance(g, int | float) or not 0 < g <= 86400:
            errs.append(f"max_gap_s: expected a number in (0, 86400], got {g!r}")
        for name, lo, hi in (("max_sections", 1, 10_000_000), ("idle_rounds", 0, 10**9)):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
                errs.append(f"{name}: expected an integer in [{lo}, {hi}], got {x!r}")
        if self.snapshot_phase not in SNAPSHOT_PHASES:
            errs.append(
                f"snapshot_phase: expected one of {SNAPSHOT_PHASES}, got {self.snapshot_phase!r}"
            )
        if self.decision not in DECISIONS:
            errs.append(f"decision: expected one of {DECISIONS}, got {self.decision!r}")
        if errs:
            raise ValueError("invalid twin config: " + "; ".join(errs))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "trainer": self.trainer.to_dict(),
            "seed": self.seed,
            "close_loop": self.close_loop,
            "max_gap_s": self.max_gap_s,
            "prefix": self.prefix,
            "max_sections": self.max_sections,
            "idle_rounds": self.idle_rounds,
            "snapshot_s": self.snapshot_s,
            "decision": self.decision,
        }
        if self.snapshot_phase != "boundary":
            # left out at "boundary" (its absence's meaning), so that every config stored
            # before the key keeps its digest and its recordings' snapshots restore
            d["snapshot_phase"] = self.snapshot_phase
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TwinConfig:
        """From ``to_dict`` (a recording's ``hqm.twin`` metadata, an announce). A stored trainer
        config without ``forecast_method`` was written before it existed: that twin published
        the ``hold_mean`` forecast, and replaying its recording must reproduce it; one without
        ``decision`` applied the closed-form Δ* (``closed_form``), one without
        ``forecast_score_warm`` kept every conformal score from ``score_from_s`` on (0). A
        config stored before snapshots existed has no ``snapshot_s`` (off), one stored before
        snapshot phases no ``snapshot_phase`` (all on the period boundary)."""
        stored = d
        d = dict(d)
        d.setdefault("decision", "closed_form")  # absent = the behaviour before it existed
        trd = dict(d.pop("trainer", {}))
        trd.setdefault("forecast_method", "hold_mean")
        trd.setdefault("T_free_band", 0.0)  # absent: T searched in T_min_s..T_max_s only
        trd.setdefault("forecast_score_warm", 0.0)  # absent: scores kept from score_from_s on
        tr = TrainerConfig.from_dict(trd)
        d.setdefault("snapshot_s", 0.0)
        d.setdefault("snapshot_phase", "boundary")
        cfg = TwinConfig(trainer=tr, **d)
        object.__setattr__(cfg, "stored_digest", config_digest(stored))
        return cfg

    def digest(self) -> str:
        """sha256 of the config (what a snapshot must have been made with to be restored):
        of the stored dict for a config read by ``from_dict``, else of ``to_dict()``."""
        if self.stored_digest is not None:
            return self.stored_digest
        return config_digest(self.to_dict())


@dataclass
class Section:
    name: str
    run_id: str
    l: int
    dt_s: float
    trainer: Trainer
    last_seq: int
    last_t: int
    last_total: int = 0
    out_seq: int = 0
    accepted: int = 0
    snap_k: int = -1  # the snapshot period of the last state (or of the first obs)
    snap_seq: int = 0  # seq of the section's next state message (its own stream)
    last_clock: int = 0  # the core's stream clock (obs accepted) at this section's last obs
    # (t, F, γ) of the last THETA_WINDOW_S and its extremes, for the decision (guarded)
    theta_hist: ThetaWindow = field(default_factory=ThetaWindow)
    # the model decision's last verdict since the section's last snapshot (None: none yet),
    # what shed level 4 applies instead of running the model again (TwinCore._train)
    model_held: ModelChoice | None = None
    # the section's last delta_star and its arguments (a pure function: held θ, mostly the
    # same b; a cache only, not in its state)
    hp_of: tuple[Any, ...] = ()
    hp: HeadwayPolicy | None = None


@dataclass(frozen=True)
class Tombstone:
    """What a retired section leaves behind (a few numbers): enough for it to come back under
    the same run without reusing an output seq, from its last θ."""

    run_id: str
    last_seq: int
    last_t: int
    out_seq: int
    theta: tuple[float, float, float, float]


# the policy's fields after l without a decision (closed_form), and the model's without one
_NO_DECISION = (None, "", "", None, None, "", None, None, None)
_NO_MODEL = ("", None, None, None)


def _free_T(obs: Obs) -> float | None:
    """L/v_free(t) of an obs [s], None at v_free = 0 (the trainer's ``T_free_band`` input)."""
    return obs.nominal_T_s if obs.v_free_kmh > 0 else None


def section_rng(seed: int, section: str, run_id: str) -> np.random.Generator:
    ss = np.random.SeedSequence(
        [int(seed), zlib.crc32(section.encode()), zlib.crc32(run_id.encode())]
    )
    return np.random.Generator(np.random.PCG64(ss))


class TwinCore:
    """Per-section online trainers behind one ``handle`` call."""

    def __init__(
        self,
        config: TwinConfig | None = None,
        *,
        on_reject: Callable[[str, str, Any, str], None] | None = None,
        quiet: bool = False,
    ) -> None:
        self.cfg = config or TwinConfig()
        self._quiet = quiet  # no log lines (warm_kernels' throwaway core)
        self.sections: dict[str, Section] = {}
        self.received = 0
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.events: Counter[str] = Counter()
        self._on_reject = on_reject or self._log_once
        self._logged: set[str] = set()
        self.last_t = 0
        self._digest = self.cfg.digest()
        # the schema version of pred/params/policy/control: a twin configured with the
        # forecast of recordings made before schema 2 (hold_mean, no intervals) writes them as
        # those recordings hold them, so that they replay byte for byte
        # ... and one with the closed-form decision writes them without the decision (schema 2)
        # (schema 4 adds only obs fields, which a twin reads and never writes: its outputs stay 3)
        if self.cfg.decision == "model":
            self.out_version = 5  # the model-based decision's fields are new in 5
        elif self.cfg.decision == "guarded":
            self.out_version = 3
        elif self.cfg.trainer.forecast_method == "hold_mean":
            self.out_version = 1
        else:
            self.out_version = 2
        # the schema version of ``state``: 7 (its arrays as base64 of float64); replay of a
        # recording whose states are older writes them as it holds them (4: compact, the
        # score rings' filled part and no sorted copy; before 4 the full encoding); a core
        # resumed from a snapshot goes on writing its states as that snapshot was written
        # (``restore``), so a resumed twin's catch-up compares and its recording stays one form
        self.state_version = STATE_B64_VERSION
        self._state_version_set = False
        self.tombstones: OrderedDict[str, Tombstone] = OrderedDict()  # at most max_sections
        self.retired: list[str] = []  # sections retired since the caller last cleared it
        self.clock = 0  # well-formed obs seen (the idle clock)
        self.shed_counts: Counter[int] = Counter()  # obs trained per shed level applied
        self._next_sweep = 0
        self._horizons = tuple(self.cfg.trainer.horizons_s)  # pred.forecast_h_s
        # section -> its output keys and its output floats' memo (messages.new_memo)
        self._keys: dict[str, tuple[Any, ...]] = {}
        self._phase: dict[str, float] = {}  # section -> its snapshot phase [s] (_period)
        self._obs_keys: dict[str, str] = {}  # an obs key (a str) -> its section (parse_key)

    # ------------------------------------------------------------------ bookkeeping
    def _log_once(self, reason: str, key: str, seq: Any, detail: str) -> None:
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning(
                "rejected %s (key %s, seq %s): %s [logged once per reason]",
                reason,
                key,
                seq,
                detail,
            )

    def _reject(self, reason: str, key: str, seq: Any, detail: str) -> list[tuple[str, bytes]]:
        self.rejected[reason] += 1
        self._on_reject(reason, key, seq, detail)
        return []

    def _event(self, name: str, count: int = 1) -> None:
        if name not in self._logged:
            self._logged.add(name)
            if not self._quiet:
                log.info("stream event %s [logged once per kind]", name)
        self.events[name] += count

    def _new_section(self, obs: Obs, theta0: tuple[float, ...] | None = None) -> Section:
        cfg = self.cfg.trainer if theta0 is None else replace(self.cfg.trainer, theta0=theta0)
        tr = Trainer(
            cfg,
            section_rng(self.cfg.seed, obs.section, obs.run_id),
            l=obs.l,
            dt_s=obs.dt_s,
        )
        return Section(obs.section, obs.run_id, obs.l, obs.dt_s, tr, obs.seq - 1, obs.t - 1)

    def status(self, name: str = "_twin", seq: int = 0) -> Status:
        return Status(
            run_id=name,
            section=name,
            seq=seq,
            t=self.last_t,
            dt_s=1.0,
            role="twin",
            sections=len(self.sections),
            received=self.received,
            accepted=self.accepted,
            rejected=dict(self.rejected),
            events=dict(self.events),
        )

    # ------------------------------------------------------------------ the step
    def handle(self, key: str, payload: bytes, shed: int = 0) -> list[tuple[str, bytes]]:
        """One sample in; the messages to publish out (key, payload) — possibly none.

        ``shed``: the overload level for this sample (``trainer.SHED_LEVELS``; the live twin
        picks it from its backlog, replay reads it from the recorded params). The level the
        trainer applied is the params' ``shed`` (schema 5; absent at 0) and is counted in
        :attr:`shed_counts`; level 0 is the full search, its outputs exactly those without
        shedding. A level outside ``SHED_LEVELS`` is the caller's error (ValueError), raised
        before the sample is looked at.

        Never raises for any input: an exception while processing one sample (a bug, or an
        input the decoder's ranges did not foresee) rejects that sample as ``internal``, is
        logged with its traceback, and drops the section's state (``section_reset`` event:
        a half-done update must not leak into later outputs; its next obs starts it afresh).
        """
        if shed not in SHED_LEVELS:
            raise ValueError(f"shed={shed!r} is not one of {SHED_LEVELS}")
        self.received += 1
        try:
            return self._handle(key, payload, shed)
        except Exception as e:  # one bad sample must never stop the loop
            self.rejected["internal"] += 1
            log.exception("rejected internal (key %s): %s: %s", key, type(e).__name__, e)
            parsed = parse_key(str(key), self.cfg.prefix)
            section = parsed[0] if parsed is not None else None
            if section in self.sections:
                del self.sections[section]
                self._event("section_reset")
            return []

    def handle_batch(
        self, samples: Iterable[tuple[str, bytes]], shed: int = 0
    ) -> list[tuple[str, bytes]]:
        """Samples in, in order; the outputs of all of them, in order: exactly the
        concatenation of :meth:`handle` per sample (the same state changes, the same bytes),
        in one call, so that a live twin drains its inbox a batch at a time (one lock, one
        call, one acknowledgement per batch instead of per sample). ``shed``: the level for
        every sample of the batch (see :meth:`handle`)."""
        out: list[tuple[str, bytes]] = []
        handle = self.handle
        for key, payload in samples:
            out += handle(key, payload, shed)
        return out

    def _handle(self, key: str, payload: bytes, shed: int = 0) -> list[tuple[str, bytes]]:
        # parse_key's answer for an obs key seen before (a str: its answer depends on the key
        # and the config's prefix only), else parse_key's
        section = self._obs_keys.get(key) if type(key) is str else None
        if section is None:
            parsed = parse_key(key, self.cfg.prefix)
            if parsed is None or parsed[1] != "obs":
                return self._reject("bad_key", key, None, "expected <prefix>/<section>/obs")
            section = parsed[0]
            if type(key) is str:
                if len(self._obs_keys) >= 2 * self.cfg.max_sections:  # bounded: junk keys too
                    self._obs_keys.clear()
                self._obs_keys[key] = section
        try:
            obs = decode_obs(payload)
        except MessageError as e:
            return self._reject(e.code, key, None, str(e))
        assert isinstance(obs, Obs)
        if obs.section != section:
            return self._reject("key_mismatch", key, obs.seq, f"payload section {obs.section!r}")
        self.clock += 1  # the stream clock: every well-formed obs, served or not
        if self.cfg.idle_rounds and self.clock >= self._next_sweep:
            self._sweep_idle()
        st = self.sections.get(section)
        if st is None:
            if len(self.sections) >= self.cfg.max_sections:
                return self._reject(
                    "section_cap", key, obs.seq, f"{self.cfg.max_sections} sections served"
                )
            tomb = self.tombstones.get(obs.section)
            if tomb is not None and tomb.run_id == obs.run_id:
                if obs.seq <= tomb.last_seq or obs.t <= tomb.last_t:
                    return self._reject(
                        "out_of_order", key, obs.seq, f"after seq {tomb.last_seq} (retired)"
                    )
                try:
                    st = self._new_section(obs, theta0=tomb.theta)
                except ValueError as e:
                    return self._reject("range", key, obs.seq, str(e))
                st.out_seq = tomb.out_seq  # its output seq goes on, never reused
                if obs.seq > tomb.last_seq + 1:
                    self._event("seq_gap", obs.seq - tomb.last_seq - 1)
                self._event("resume")
            else:
                try:
                    st = self._new_section(obs)
                except ValueError as e:  # a config whose history ring this dt_s cannot hold
                    return self._reject("range", key, obs.seq, str(e))
                self._event("start" if tomb is None else "restart")
                if obs.seq > 0 and tomb is None:  # we joined a run already under way
                    self._event("joined_late")
                    self._event("missed_before_join", obs.seq)
                    # a twin restarted without state must not reuse the output seqs of the
                    # one before it: those answered obs seqs below this one, one output seq
                    # per obs at most, so starting at the obs seq cannot collide
                    st.out_seq = obs.seq
            self.tombstones.pop(obs.section, None)
            self.sections[obs.section] = st
        elif obs.run_id != st.run_id:
            if obs.seq != 0:
                return self._reject(
                    "foreign_run",
                    key,
                    obs.seq,
                    f"run {obs.run_id!r}, section follows {st.run_id!r}",
                )
            try:
                st = self.sections[obs.section] = self._new_section(obs)
            except ValueError as e:
                return self._reject("range", key, obs.seq, str(e))
            self._event("restart")
        seq, t, last_seq, last_t = obs.seq, obs.t, st.last_seq, st.last_t
        if obs.l != st.l or obs.dt_s != st.dt_s:
            return self._reject("inconsistent", key, seq, "l or dt_s changed within a run")
        if seq == last_seq:
            return self._reject("duplicate", key, seq, "seq already seen")
        if seq < last_seq or t <= last_t:
            return self._reject("out_of_order", key, seq, f"after seq {last_seq}, t {last_t}")
        if seq > last_seq + 1:
            self._event("seq_gap", seq - last_seq - 1)
        gap = t - last_t - 1
        if gap > 0:  # filled at level 3 under shedding 1-3 (the obs' own may be 1 or 2), 4 at 4
            self._fill_gap(st, gap, _free_T(obs), 4 if shed == 4 else 3 if shed else 0)
        st.last_seq, st.last_t, st.last_total = seq, t, obs.m + obs.n
        st.accepted += 1
        self.accepted += 1
        st.last_clock = self.clock
        if t > self.last_t:  # max(self.last_t, t)
            self.last_t = t
        return self._train(st, obs, shed)

    def _sweep_idle(self) -> None:
        """Retire the sections that missed ``idle_rounds`` rounds. The clock is the stream's
        own (well-formed obs, over all sections, served or refused), never a wall clock or a
        payload's t, so replay retires exactly as live did and no junk t can age the real
        sections; a full cap of dead sections still drains, since refused obs tick it. A round
        is as many obs as there are sections; one sweep per round keeps the cost O(1) per obs.
        """
        n = len(self.sections)
        self._next_sweep = self.clock + max(64, n)
        horizon = self.cfg.idle_rounds * max(1, n)
        idle = [s for s in self.sections.values() if self.clock - s.last_clock > horizon]
        for st in idle:
            del self.sections[st.name]
            self.tombstones[st.name] = Tombstone(
                st.run_id, st.last_seq, st.last_t, st.out_seq, st.trainer.theta.as_tuple()
            )
            self.tombstones.move_to_end(st.name)
            while len(self.tombstones) > self.cfg.max_sections:
                self.tombstones.popitem(last=False)
            self.retired.append(st.name)
            self._event("retired")

    def _fill_gap(self, st: Section, gap: int, nominal_T_s: float | None, shed: int = 0) -> None:
        tr = st.trainer
        if gap * st.dt_s > self.cfg.max_gap_s:
            self._event("reanchor")
            theta = tr.theta
            cfg = replace(self.cfg.trainer, theta0=theta.as_tuple())
            st.trainer = Trainer(cfg, tr.rng, l=st.l, dt_s=st.dt_s)
            return
        self._event("t_gap", gap)
        a_bar = tr.recent_inflow()
        for _ in range(gap):
            tr.update(a_bar, 0, float(st.last_total), 0.0, nominal_T_s, shed=shed)

    def _train(self, st: Section, obs: Obs, shed: int = 0) -> list[tuple[str, bytes]]:
        up = None
        if obs.up_eta_bin_s is not None:
            up = forecast.Upstream(obs.up_eta_bin_s, obs.up_eta_a, obs.up_eta_b)
        tr = st.trainer
        m, n, t, dt_s, section = obs.m, obs.n, obs.t, obs.dt_s, obs.section
        r = tr.update(float(obs.a), obs.b, float(m), float(n), _free_T(obs), up, shed)
        self.shed_counts[r.shed] += 1
        th = r.theta
        F, gamma = th.F_veh_per_h, th.gamma
        total = m + n
        err = abs(r.m_hat + r.n_hat - total) / total if total > 0 else None
        seq = st.out_seq
        st.out_seq += 1
        v, run_id, obs_seq = self.out_version, obs.run_id, obs.seq
        # the outputs clip at 0: x when above 0, else 0.0 (also for -0.0 and NaN), inline
        cost, mh, nh = r.cost, r.m_hat, r.n_hat
        cost = cost if cost > 0.0 else 0.0
        tcfg = self.cfg.trainer
        # the three outputs written straight from their values (messages.encode_values: the
        # bytes of Pred(...).encode() etc., without the dataclasses), in their fields' order;
        # the six fields they open with written once (messages.encode_head)
        head = encode_head((run_id, section, seq, t, dt_s, obs_seq))
        keys = self._keys.get(section)  # its output keys and its floats' memo, made once
        if keys is None:
            p = self.cfg.prefix
            keys = self._keys[section] = (
                *(key_of(section, k, p) for k in ("pred", "params", "policy")),
                new_memo(),
            )
            if len(self._keys) > 2 * self.cfg.max_sections:
                self._keys.clear()
        memo = keys[3]
        pred = encode_values_head(
            Pred,
            v,
            head,
            (
                run_id,
                section,
                seq,
                t,
                dt_s,
                obs_seq,
                mh if mh > 0.0 else 0.0,
                nh if nh > 0.0 else 0.0,
                m,
                n,
                err,
                cost,
                self._horizons,
                tuple([x if x > 0.0 else 0.0 for x in r.forecast_total]),
                tuple([None if x is None else x if x > 0.0 else 0.0 for x in r.verified_total]),
                tuple([x if x > 0.0 else 0.0 for x in r.forecast_lo]),
                tuple([x if x > 0.0 else 0.0 for x in r.forecast_hi]),
            ),
            memo,
        )
        params = encode_values_head(
            Params,
            SHED_VERSION if r.shed else v,
            head,
            (
                run_id,
                section,
                seq,
                t,
                dt_s,
                obs_seq,
                th.T_s,
                r.T_steps,
                th.rho,
                F,
                gamma,
                cost,
                r.iterations,
                r.evaluations,
                tcfg.objective,
                tcfg.mode,
                tcfg.rule,
                r.shed,
            ),
            memo,
        )
        hp_of = (obs.l, gamma, F, r.b_veh_per_h)
        hp = st.hp
        if hp is None or hp_of != st.hp_of:  # (equal arguments: the same HeadwayPolicy)
            hp = st.hp = delta_star(obs.l, gamma, F, r.b_veh_per_h)
            st.hp_of = hp_of
        applied = hp.delta_star_s
        decision = self.cfg.decision
        if decision in ("guarded", "model"):
            span_s, change = st.theta_hist.push(t, F, gamma, dt_s)
            if decision == "model" and not unsure(hp, change, span_s):
                # the model is consulted only when the twin is sure (θ moves in most steps:
                # there the guarded rules keep 0 and say why, with no model fields); at
                # level 4 its last verdict is held (the section's last consult since its
                # last snapshot, which a replay from that snapshot also has), else it is run
                mc = st.model_held if shed == 4 else None
                if mc is None:  # (tr.headway_delays' fields, without the dataclass)
                    pr = tr.headway_values(MODEL_GRID_S, MODEL_DRAIN_S)
                    mc = st.model_held = model_choice(*pr)
                # decide_model_with's Decision, its fields as they are written (no dataclass)
                applied, _, code, why, change, passing = decide_model_values(
                    hp, change, span_s, mc, obs.l, obs.v_free_kmh
                )
                extra: tuple[Any, ...] = (
                    applied,
                    code,
                    why,
                    change,
                    passing,
                    "model",
                    mc.best_s,
                    mc.gain_s,
                    mc.margin_s,
                )
            else:
                applied, _, code, why, change, passing = decide_values(
                    hp, change, span_s, obs.l, obs.v_free_kmh
                )
                extra = (applied, code, why, change, passing, *_NO_MODEL)
        else:
            extra = _NO_DECISION
        policy = encode_values_head(
            Policy,
            v,
            head,
            (
                run_id,
                section,
                seq,
                t,
                dt_s,
                obs_seq,
                hp.delta_star_s,
                hp.finite,
                hp.reason,
                r.b_veh_per_h,
                F,
                gamma,
                obs.l,
                *extra,
            ),
            memo,
        )
        out = [(keys[0], pred), (keys[1], params), (keys[2], policy)]
        if self.cfg.close_loop and applied is not None:
            common = {"v": v, "run_id": run_id, "section": section, "seq": seq, "t": t}
            ctl = Control(**common, dt_s=dt_s, headway_s=min(applied, MAX_HEADWAY_S), source="twin")
            out.append((key_of(section, "control", self.cfg.prefix), ctl.encode()))
        if self.cfg.snapshot_s > 0:
            k = self._period(t, dt_s, section)
            if st.snap_k < 0:
                st.snap_k = k  # the first obs: no snapshot of a state that holds one step
            elif k > st.snap_k and (r.shed < 4 or k - st.snap_k > SNAPSHOT_DEFER):
                # at shed level 4 a due snapshot waits for the section's next obs below 4
                # (at most SNAPSHOT_DEFER periods: then it is written at 4 too); the level is
                # in the stream, so replay writes it at the same obs
                st.snap_k = k
                out.append((key_of(section, "state", self.cfg.prefix), self.snapshot(st).encode()))
                st.snap_seq += 1
                st.model_held = None  # a section restored from this state holds none
        return out

    # ------------------------------------------------------------------ snapshots
    def _period(self, t: int, dt_s: float, section: str) -> int:
        """The snapshot period that holds t (a state goes out at the first obs of each new
        one). ``boundary``: periods start at t = k·snapshot_s; ``section``: at k·snapshot_s
        + the section's phase (a fraction of the period from crc32 of its name, the same in
        every process and replay), numbered from 1 so that t = 0 is in period >= 0."""
        p = self.cfg.snapshot_s
        if self.cfg.snapshot_phase == "boundary":
            return math.floor(t * dt_s / p)
        off = self._phase.get(section)
        if off is None:  # (a section's phase, computed once)
            off = self._phase[section] = (
                p * (zlib.crc32(section.encode()) % PHASE_STEPS) / PHASE_STEPS
            )
            if len(self._phase) > 2 * self.cfg.max_sections:
                self._phase.clear()
        return math.floor((t * dt_s - off) / p) + 1

    def write_states_as(self, v: int) -> None:
        """Write ``state`` messages at schema version ``v`` (a recording's own: 7 base64, 4-6
        compact at 4, before 4 the full encoding at the outputs' version, so that replay
        compares them byte for byte). Said once, it holds: a later ``restore`` keeps it."""
        self._state_version_set = True
        if v >= STATE_B64_VERSION:
            self.state_version = STATE_B64_VERSION
        elif v >= STATE_COMPACT_VERSION:
            self.state_version = STATE_COMPACT_VERSION
        else:
            self.state_version = 0

    def snapshot(self, st: Section) -> State:
        """The section's complete state after its last accepted obs (a ``state`` message).
        Its seq numbers the section's snapshots (0, 1, 2 ...: a stream of its own, so that
        the recorder sees no gaps); ``out_seq`` is the seq of the section's next outputs."""
        compact = self.state_version >= STATE_COMPACT_VERSION
        b64 = self.state_version >= STATE_B64_VERSION
        return State(
            # 7 (base64 arrays) or 4 (compact), or before 4 the version the other outputs are
            # written with, and at least the one that has ``state`` (2): a recording replays
            # with its own snapshots byte for byte
            v=self.state_version if compact else max(2, self.out_version),
            run_id=st.run_id,
            section=st.name,
            seq=st.snap_seq,
            t=st.last_t,
            dt_s=st.dt_s,
            obs_seq=st.last_seq,
            out_seq=st.out_seq,
            l=st.l,
            last_total=st.last_total,
            accepted=st.accepted,
            config_sha256=self._digest,
            **trainer_fields(st.trainer, compact=compact, b64=b64),
            decision_hist=self._decision_hist(st, b64),
        )

    def _decision_hist(self, st: Section, b64: bool = False) -> dict[str, Any]:
        """The guarded decision's θ window (what its next decisions read), for a snapshot
        (``b64``: each column as base64 of float64, schema 7)."""
        if self.out_version < 3:
            return {}  # no decision state in a schema before 3 (closed_form reads none)
        h = st.theta_hist
        if b64:
            a = np.fromiter(chain.from_iterable(h), np.float64, 3 * len(h)).reshape(-1, 3)
            return {
                "t": f8_text(a[:, 0]),
                "F_veh_per_h": f8_text(a[:, 1]),
                "gamma": f8_text(a[:, 2]),
            }
        return {
            "t": [float(t) for t, _, _ in h],
            "F_veh_per_h": [f for _, f, _ in h],
            "gamma": [g for _, _, g in h],
        }

    def restore(self, payload: bytes | State, *, any_config: bool = False) -> Section:
        """Put a section back in the state a ``state`` message (bytes or decoded) holds;
        the next obs it accepts is the one after ``obs_seq``. Raises :class:`SnapshotError`
        for a snapshot of another config or version, or one that does not fit.

        ``any_config`` (a what-if from a snapshot): take a snapshot made with another config
        as this config's starting state, if it holds all the history this config reads."""
        if isinstance(payload, State):
            s = payload
        else:
            try:
                m = decode(payload, expected="state")
            except MessageError as e:
                raise SnapshotError(f"unusable snapshot: {e}") from None
            assert isinstance(m, State)
            s = m
        where = f"snapshot of {s.section} at t={s.t}"
        if s.config_sha256 != self._digest and not any_config:
            raise SnapshotError(
                f"{where} was made with another twin config (sha256 {s.config_sha256[:12]}, "
                f"this twin's is {self._digest[:12]}): pass the config and seed it ran with"
            )
        try:
            tr = restore_trainer(self.cfg.trainer, s, l=s.l, dt_s=s.dt_s, check_windows=any_config)
        except ValueError as e:
            raise SnapshotError(f"{where}: {e}") from None
        if not self._state_version_set:  # the first snapshot restored says how to write them
            self.write_states_as(s.v)
        st = Section(s.section, s.run_id, s.l, s.dt_s, tr, s.obs_seq, s.t)
        st.last_total, st.out_seq, st.accepted = s.last_total, s.out_seq, s.accepted
        dh = columns(s.decision_hist) if s.v >= STATE_B64_VERSION else s.decision_hist
        if dh:
            st.theta_hist.extend(
                zip(
                    (int(t) for t in dh.get("t", [])),
                    (float(f) for f in dh.get("F_veh_per_h", [])),
                    (float(g) for g in dh.get("gamma", [])),
                    strict=True,
                )
            )
        # the idle clock is this core's own: a restored section counts as just seen
        st.last_clock = self.clock
        self.tombstones.pop(s.section, None)
        st.snap_seq = s.seq + 1
        st.snap_k = self._period(s.t, s.dt_s, s.section) if self.cfg.snapshot_s > 0 else -1
        self.sections[s.section] = st
        self.last_t = max(self.last_t, s.t)
        self._event("restored")
        return st


WARM_STEPS = 100  # the warm-up's steps per shed level (past the first consult of the model)


def warm_kernels(cfg: TwinConfig) -> None:
    """Load every compiled kernel a twin with ``cfg`` calls (numba's import and its on-disk
    cache, ~0.6 s at the first obs of a fresh process, and each kernel's first call later on),
    on a throwaway core fed a made-up section at every shed level, so that a live twin pays it
    before it subscribes and not as a lag spike on its first obs. Nothing of it is kept: the
    throwaway core's sections, RNGs and outputs go with it; the kernels are pure functions."""
    core = TwinCore(
        replace(cfg, idle_rounds=0, snapshot_s=min(cfg.snapshot_s, 30.0)),
        on_reject=lambda *_: None,
        quiet=True,
    )
    l, key, run_id = 10, key_of("warm-up", "obs", cfg.prefix), "warm-up"
    q = 0
    for t in range(WARM_STEPS * len(SHED_LEVELS)):
        a = (t * 37) % 3  # 0, 1, 2: one vehicle a step on average, a platoon every 29 s
        b = l if t % 29 == 0 else 0
        q = max(0, q + a - 1)
        obs = Obs(
            run_id=run_id, section="warm-up", seq=t, t=t, dt_s=1.0, a=a, b=b, m=q, n=0, l=l,
            v_free_kmh=100.0, L_m=1000.0,
        )  # fmt: skip
        core.handle(key, obs.encode(), SHED_LEVELS[t // WARM_STEPS])


class Handler(Protocol):
    """What drive() needs: a TwinCore, or a wrapper of one (the live service locks it)."""

    def handle(self, key: str, payload: bytes) -> list[tuple[str, bytes]]: ...


def drive_batches(
    core: Handler,
    batches: Iterable[list[tuple[str, bytes]]],
    sink: Callable[[str, bytes], None],
    tick: Callable[[int], None] | None = None,
) -> int:
    """:func:`drive` over a source that yields what it holds a batch at a time (the live
    twin's inbox, drained under one lock): each sample's outputs go to ``sink`` as soon as it
    is handled (a batch never holds back its first outputs), ``tick(n)`` once per batch of
    n. The same outputs in the same order as drive(). Returns the samples consumed."""
    n = 0
    for batch in batches:
        for key, payload in batch:
            for k, p in core.handle(key, payload):
                sink(k, p)
        n += len(batch)
        if tick is not None:
            tick(len(batch))
    return n


def drive(
    core: Handler,
    source: Iterable[tuple[str, bytes]],
    sink: Callable[[str, bytes], None],
    tick: Callable[[], None] | None = None,
) -> int:
    """The one loop that drives the learner: ``for sample in source: sink(core.handle(...))``.

    The live twin passes a zenoh subscriber as the source and zenoh puts as the sink; replay
    passes the recorded obs and a collector. Returns the number of samples consumed.
    """
    n = 0
    for key, payload in source:
        for k, p in core.handle(key, payload):
            sink(k, p)
        n += 1
        if tick is not None:
            tick()
    return n
