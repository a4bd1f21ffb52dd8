"""``hqm twin --resume FILE.mcap``: continue a twin from the snapshots in a recording.

The recording is the one a live ``hqm record`` keeps writing (complete, or still open: every
complete chunk reads back). For each section the latest ``state`` is restored into the core;
then the recorded obs after it are handled again, so that from the snapshot's step on the
twin's outputs are byte for byte those of a twin that never stopped. Outputs the recording
already holds (the dead twin published them) are compared, not published again; the rest are
published. Meanwhile the live subscriber buffers what arrives; catch-up re-reads the file until
it reaches the first buffered obs of every section (the recorder closes a chunk at least every
second), then the live loop takes over and drops the buffered obs catch-up already handled.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hqm_twin.bus.drops import DropSet
from hqm_twin.recorder.resume_cache import RESUME_KEY
from hqm_twin.replay.reader import Recording, open_recording
from hqm_twin.replay.shed import Levels, obs_level, shed_of
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.errors import HqmError
from hqm_twin.twin.messages import MessageError, Obs, decode

log = logging.getLogger("hqm.twin")
TWIN_OUT = ("pred", "params", "policy", "control", "state")


class ResumeError(HqmError):
    """A recording the twin cannot resume from."""


@dataclass
class ResumeReport:
    restored: dict[str, int] = field(default_factory=dict)  # section -> t of its snapshot
    replayed_obs: int = 0
    already_recorded: int = 0  # outputs recomputed, found identical in the file, not re-sent
    mismatched: int = 0  # outputs recomputed that differ from the file (must stay 0)
    published: int = 0
    reads: int = 0
    holes: list[str] = field(default_factory=list)  # sections whose gap never closed

    def describe(self) -> str:
        ts = sorted(self.restored.values())
        where = f"t={ts[0]}..{ts[-1]}" if ts else "none"
        text = (
            f"resumed {len(self.restored)} sections from snapshots ({where}), re-read "
            f"{self.replayed_obs} obs, {self.already_recorded} outputs already recorded, "
            f"{self.published} published"
        )
        if self.mismatched:
            text += f", {self.mismatched} DIFFER from the recording"
        if self.holes:
            text += f"; obs lost before the live stream for {len(self.holes)} sections"
        return text


def check_config(rec: Recording, cfg: TwinConfig) -> None:
    """The recording's own twin config (if it has one) must be this twin's."""
    meta = rec.metadata.get("hqm.twin", {})
    if "config" not in meta:
        return
    try:
        stored = TwinConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError):
        return
    if stored.to_dict() != cfg.to_dict():
        a, b = stored.to_dict(), cfg.to_dict()
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        if "trainer" in diff:
            ta, tb = a["trainer"], b["trainer"]
            diff.remove("trainer")
            diff += [f"trainer.{k}" for k in sorted(ta) if ta.get(k) != tb.get(k)]
        raise ResumeError(
            f"{rec.path} was recorded by a twin with another config (differs in "
            f"{', '.join(diff)}); resume with the same --config/--set/--seed"
        )


def latest_states(rec: Recording) -> dict[str, bytes]:
    """The last ``state`` payload of every section, in file order."""
    topics = [c.topic for c in rec.channels.values() if c.kind == "state"]
    out: dict[str, bytes] = {}
    if not topics:
        return out
    for m in rec.messages(topics):
        if m.section:
            out[m.section] = m.data
    return out


class Catchup:
    """Restore + re-read a recording file, run on the twin's loop thread before it goes
    live (``hqm twin --resume FILE.mcap``)."""

    def __init__(self, path: str | Path, *, settle_s: float = 1.5, timeout_s: float = 15.0):
        self.path = Path(path)
        self.settle_s = settle_s
        self.timeout_s = timeout_s
        self.report = ResumeReport()
        self._ev = threading.Event()
        self._outs: list[tuple[str, bytes]] = []
        self._recorded: dict[str, dict[tuple[str, int], bytes]] = {}

    def check(self, cfg: TwinConfig) -> None:
        """Refuse a recording or snapshot this config cannot continue (before going live)."""
        rec = open_recording(self.path)
        check_config(rec, cfg)
        scratch = TwinCore(cfg)
        for payload in latest_states(rec).values():
            scratch.restore(payload)

    def _fetch(
        self, svc: Any, first: bool
    ) -> tuple[dict[str, bytes], list[tuple[str, str, bytes]]]:
        """(latest state per section, every (topic, kind, payload) in recorded order)."""
        rec = open_recording(self.path)
        if first:
            check_config(rec, svc.core.cfg)
        msgs = [(m.topic, m.kind or "", m.data) for m in rec.messages() if m.kind]
        return (latest_states(rec) if first else {}), msgs

    def _read(self, svc: Any, first: bool) -> None:
        states, msgs = self._fetch(svc, first)
        self.report.reads += 1
        core: TwinCore = svc.core
        for section, payload in states.items():
            with svc.lock:
                st = core.restore(payload)
            self.report.restored[section] = st.last_t
        recorded: dict[str, dict[tuple[str, int], bytes]] = {}
        obs: list[tuple[str, bytes, Obs]] = []
        levels: Levels = {}  # the dead twin's shed levels: the same outputs again
        drops = DropSet()  # the obs the dead twin dropped at its full inbox: skipped again
        for _topic, kind, data in msgs:
            if kind == "status":
                drops.add_status(data)
        for topic, kind, data in msgs:
            if kind == "obs":
                if drops and drops.dropped(topic, data):
                    continue
                try:
                    o = decode(data, expected="obs")
                except MessageError:
                    continue
                assert isinstance(o, Obs)
                st = core.sections.get(o.section)
                if st is not None and o.run_id == st.run_id and o.seq <= st.last_seq:
                    continue  # before the snapshot, or handled by an earlier read
                obs.append((topic, data, o))
            elif kind in TWIN_OUT:
                try:
                    d = json.loads(data)
                    ident = (d["run_id"], d["seq"])
                except (ValueError, KeyError, TypeError):
                    continue
                recorded.setdefault(topic, {})[ident] = data
                if kind == "params":
                    got = shed_of(data)
                    if got is not None:
                        levels[got[0]] = got[1]
        for key, data, _o in obs:
            with svc.lock:
                self._outs.extend(core.handle(key, data, obs_level(levels, data)))
            self.report.replayed_obs += 1
        for topic, got in recorded.items():  # the file only grows; the bus cache moves on
            self._recorded.setdefault(topic, {}).update(got)

    def _publish(self, svc: Any) -> None:
        """Send what catch-up computed and the recording does not hold yet (once the dead
        twin's last outputs are on disk: the file was read settle_s after we started)."""
        for k, p in self._outs:
            d = json.loads(p)
            old = self._recorded.get(k, {}).get((d["run_id"], d["seq"]))
            if old is None:
                svc.sink(k, p)
                self.report.published += 1
            elif old == p:
                self.report.already_recorded += 1
            else:
                self.report.mismatched += 1
                log.error("resume: recomputed %s differs from the recording", k)
                svc.sink(k, p)
                self.report.published += 1
        self._outs.clear()

    def _holes(self, svc: Any) -> list[str]:
        first = svc.first_pending_seq()
        out = []
        for section, (run_id, seq) in first.items():
            st = svc.core.sections.get(section)
            if st is not None and st.run_id == run_id and seq > st.last_seq + 1:
                out.append(section)
        return out

    def __call__(self, svc: Any) -> dict[str, tuple[str, int]]:
        """Run catch-up on ``svc`` (a TwinService); returns section -> (run_id, last seq)."""
        t0 = time.monotonic()
        self._read(svc, first=True)
        while True:
            # obs published before the subscriber existed, and the dead twin's last outputs,
            # reach the file within a chunk period (the recorder closes one at least every
            # second): one read after settle_s has them all; after that, a hole is a hole
            left = self.settle_s - (time.monotonic() - t0)
            if left > 0:
                self._ev.wait(left)
                self._read(svc, first=False)
            svc.pull_pending()
            holes = self._holes(svc)
            if not holes:
                break
            if time.monotonic() - t0 > self.timeout_s:
                self.report.holes = holes
                log.warning("resume: obs before the live stream lost for %s", holes[:5])
                break
            self._ev.wait(0.25)
            self._read(svc, first=False)
        self._publish(svc)
        print(f"hqm twin: {self.report.describe()}", flush=True)
        return {s: (st.run_id, st.last_seq) for s, st in svc.core.sections.items()}


class BusCatchup(Catchup):
    """The same from the bus (``hqm twin --resume-bus``): the recorder's ``hqm/_resume/**``
    queryable answers, per section, its latest snapshot and what was recorded after it
    (:mod:`hqm_twin.recorder.resume_cache`). No file, no flush delay: a short settle."""

    def __init__(self, *, settle_s: float = 0.5, timeout_s: float = 15.0, prefix: str = "hqm"):
        super().__init__(Path("<bus>"), settle_s=settle_s, timeout_s=timeout_s)
        self.prefix = prefix
        self._restored: set[str] = set()

    def check(self, cfg: TwinConfig) -> None:  # the snapshots are checked as they come
        return None

    def _fetch(
        self, svc: Any, first: bool
    ) -> tuple[dict[str, bytes], list[tuple[str, str, bytes]]]:
        states: dict[str, bytes] = {}
        msgs: list[tuple[str, str, bytes]] = []
        n = 0
        import zenoh

        # every reply, in order: the default consolidation keeps only the last per key
        replies = svc.session.get(
            f"{self.prefix}/{RESUME_KEY}/**",
            timeout=10.0,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            n += 1
            parts = str(ok.key_expr).split("/")
            if len(parts) != 4:
                continue
            section, kind = parts[2], parts[3]
            data = ok.payload.to_bytes()
            if kind == "state":
                if section not in self._restored:
                    states[section] = data
            elif kind == "truncated":
                log.warning("resume: the recorder kept only the last part of %s", section)
            else:
                msgs.append((f"{self.prefix}/{section}/{kind}", kind, data))
        if first and n == 0:
            raise ResumeError(
                "--resume-bus: no recorder answered on the bus (hqm record serves the "
                f"snapshots on {self.prefix}/{RESUME_KEY}/**)"
            )
        self._restored |= set(states)
        return states, msgs
