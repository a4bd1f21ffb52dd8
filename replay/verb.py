"""``hqm replay``: verify a recording bit for bit, re-run it with another config, re-publish it.

* ``hqm replay FILE.mcap --verify`` — a fresh twin core, built from the config and seed stored
  in the recording (``hqm.twin`` metadata), is driven by the recorded obs stream through the
  same loop as the live twin (:func:`~hqm_twin.twin.core.drive`, no zenoh); every ``pred``,
  ``params`` and ``policy`` payload it produces is compared byte for byte with the recorded
  one, in order per channel. Exit 0 with ``identical: N messages``, or 1 naming the first
  message that differs (channel, t, field, both values).
* ``hqm replay FILE.mcap --out NEW.mcap [--config TRAINER.toml | --set key=value ...]`` — a
  what-if re-run: the same observations through another trainer config, written as a new
  recording (obs copied verbatim with their log times, the new twin outputs stamped with the
  log time of the obs that caused them) plus its own ``summary.json`` beside it.
* ``hqm replay FILE.mcap --publish [--rate R | --rate max] [--start-offset S] [--key K ...]
  [--loop] [--prefix P | --remap FROM=TO]`` — the recorded samples back on zenoh, paced by
  simulated time (each message's ``t · dt_s``): ``--rate 1`` is one simulated second per
  second, ``--rate 60`` a minute per second, ``max`` no waiting (reliable with blocking
  congestion control, so nothing is lost). ``--loop`` starts again at the end; ``--prefix``
  and ``--remap`` rewrite the keys, so a recording replays beside a live twin unmixed.

A recording made by a twin that shed work under overload (``params.shed`` > 0, schema 5, see
bus/twin_service.py) verifies with the same levels: ``--verify`` reads each obs' level from its
recorded params and hands it to the core with the obs, so the replayed outputs are the live
ones byte for byte. A what-if (``--out``) runs every obs at level 0 (the full search).

A recording made while the live twin's inbox overflowed holds obs the twin never handled (it
dropped them, counted as ``overflow``): its statuses list which (``status.drops``, schema 6,
bus/drops.py), and ``--verify`` (also ``--from T``) skips exactly those obs and says how many
(``skipped N obs the live twin dropped``), and whether the statuses account for every drop the
twin counted. A what-if (``--out``) feeds every recorded obs (what the road did).

A recording without a footer (a killed recorder, a cut copy) is read as far as it goes: replay
says how many messages and which time range it recovered, and goes on.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hqm_twin.bus import session as bus
from hqm_twin.bus.drops import DropSet
from hqm_twin.bus.flow import CreditGate
from hqm_twin.bus.twin_service import twin_seed
from hqm_twin.recorder.writer import McapRecorder, versions
from hqm_twin.replay import seek
from hqm_twin.replay.info import inspect, render
from hqm_twin.replay.reader import Recording, open_recording
from hqm_twin.replay.shed import ShedFeed, shed_of
from hqm_twin.replay.summary import dumps, summarize
from hqm_twin.twin.config_file import load_trainer_config
from hqm_twin.twin.core import TwinConfig, TwinCore, drive
from hqm_twin.twin.errors import HqmError, UsageError
from hqm_twin.twin.messages import Announce, MessageError, decode
from hqm_twin.twin.outputs import check_output, replacing_file, same_file

TWIN_KINDS = ("pred", "params", "policy", "state")


class ReplayError(HqmError):
    """A recording that cannot be replayed as asked (the message is for the user)."""


def twin_config_of(rec: Recording) -> TwinConfig:
    """The twin that made the recording: its ``hqm.twin`` metadata (``hqm run``, or what a
    live twin announced to ``hqm record``), else the first announcement in the stream."""
    meta = rec.metadata.get("hqm.twin")
    if (not meta or "config" not in meta) and rec.recovery.tail_cut and not rec.message_count:
        raise ReplayError(
            f"{rec.path}: truncated: {rec.recovery.file_size} bytes hold no message and no "
            f"twin config ({rec.recovery.reason})"
        )
    if not meta or "config" not in meta:
        meta = _announced(rec)
    if not meta or "config" not in meta:
        raise ReplayError(
            f"{rec.path}: no hqm.twin metadata and no twin announcement (config and seed) in "
            "it — pass --config/--seed to say which twin to replay"
        )
    try:
        cfg = TwinConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError) as e:
        raise ReplayError(f"{rec.path}: hqm.twin config unreadable: {e}") from None
    return cfg


def _announced(rec: Recording) -> dict[str, str] | None:
    for m in rec.messages([c.topic for c in rec.channels.values() if c.kind == "announce"]):
        try:
            a = decode(m.data, expected="announce")
        except MessageError:
            continue
        assert isinstance(a, Announce)
        return {"config": a.config, "seed": str(a.seed)}
    return None


def obs_source(
    rec: Recording, join_at: dict[str, int] | None = None, drops: DropSet | None = None
) -> Iterator[tuple[str, bytes]]:
    """The recorded obs; with ``join_at``, a section's obs only from the seq at which the live
    twin joined it (a twin started after its publisher), and none of a section it never
    answered; with ``drops``, none the live twin dropped at its full inbox."""
    for m in rec.messages():
        if m.kind == "obs":
            if drops and drops.dropped(m.topic, m.data):
                continue
            if join_at is not None and m.section is not None:
                at = join_at.get(m.section)
                if at is None:
                    continue
                if at > 0:
                    try:
                        seq = json.loads(m.data).get("seq", 0)
                    except (ValueError, AttributeError):
                        seq = 0
                    if isinstance(seq, int) and seq < at:
                        continue
            yield m.topic, m.data


@dataclass
class Difference:
    topic: str
    index: int
    t: Any
    field: str
    recorded: Any
    replayed: Any

    def describe(self) -> str:
        return (
            f"first difference: {self.topic} message #{self.index} (t={self.t}), field "
            f"{self.field!r}: recorded {self.recorded!r}, replayed {self.replayed!r}"
        )


def _first_field_diff(a: bytes | None, b: bytes | None) -> tuple[Any, str, Any, Any]:
    def load(x: bytes | None) -> Any:
        if x is None:
            return None
        try:
            return json.loads(x)
        except ValueError:
            return None

    da, db = load(a), load(b)
    t = (da or db or {}).get("t") if isinstance(da or db, dict) else None
    if a is None or b is None:
        return t, "<message>", None if a is None else "present", None if b is None else "present"
    if not isinstance(da, dict) or not isinstance(db, dict):
        return t, "<payload>", a[:80], b[:80]
    for k in list(da) + [k for k in db if k not in da]:
        if da.get(k, "<missing>") != db.get(k, "<missing>"):
            return t, k, da.get(k, "<missing>"), db.get(k, "<missing>")
    return t, "<bytes>", a[:80], b[:80]  # same JSON, other bytes (formatting)


@dataclass
class VerifyResult:
    identical: bool
    compared: int
    difference: Difference | None
    replayed: dict[str, int]
    recorded: dict[str, int]
    recovery: str
    complete: bool
    wall_s: float
    skipped: list[str] = field(default_factory=list)  # unreadable chunks skipped
    coverage: list[str] = field(default_factory=list)  # sections verified only in part
    dropped: int = 0  # recorded obs skipped: the live twin dropped them (status.drops)
    drops: list[str] = field(default_factory=list)  # what the replay says about them


def _states_as_recorded(core: TwinCore, states: list[bytes]) -> None:
    """The replaying core writes its states as the recording holds them (the version of its
    first state: before 4 the full encoding, 4 compact, 7 base64 arrays), so that they compare
    byte for byte."""
    for payload in states:
        try:
            v = json.loads(payload)["v"]
        except (ValueError, KeyError, TypeError):
            continue
        if isinstance(v, int):
            core.write_states_as(v)
            return


def verify(path: str | Path, config: TwinConfig | None = None) -> VerifyResult:
    t0 = time.perf_counter()
    rec = open_recording(path)
    cfg = config or twin_config_of(rec)
    recorded: dict[str, list[bytes]] = {}
    join_at: dict[str, int] = {}  # section -> obs seq of the live twin's first answer
    first_obs: dict[str, int] = {}
    levels: dict[tuple[str, str, int], int] = {}  # the shed level of each obs (absent: 0)
    drops = DropSet()  # the obs the live twin dropped at its full inbox (status.drops)
    for m in rec.messages():
        if m.kind == "status":
            drops.add_status(m.data)
        if m.kind in TWIN_KINDS:
            recorded.setdefault(m.topic, []).append(m.data)
            if m.kind == "params":
                got = shed_of(m.data)
                if got is not None:
                    levels[got[0]] = got[1]
        if m.section is None or m.kind not in ("pred", "obs"):
            continue
        target = join_at if m.kind == "pred" else first_obs
        if m.section not in target:
            try:
                d = json.loads(m.data)
                target[m.section] = int(d["obs_seq" if m.kind == "pred" else "seq"])
            except (ValueError, KeyError, TypeError):
                pass
    coverage = []
    for sec in sorted(first_obs):
        if sec not in join_at:
            if drops.covers(sec, first_obs[sec], first_obs[sec]):
                continue  # it dropped them at its full inbox: replay skips them (and checks)
            coverage.append(f"section {sec}: never answered by the live twin; not verified")
        elif join_at[sec] > first_obs[sec] and not drops.covers(
            sec, first_obs[sec], join_at[sec] - 1
        ):  # (not a late join when the twin dropped the section's first obs at its inbox)
            coverage.append(
                f"section {sec}: the live twin joined at obs seq {join_at[sec]} (the recording "
                f"starts at {first_obs[sec]}); verified from there"
            )
    replayed: dict[str, list[bytes]] = {}

    def sink(k: str, p: bytes) -> None:
        replayed.setdefault(k, []).append(p)

    core = TwinCore(cfg)
    _states_as_recorded(core, [ps[0] for k, ps in recorded.items() if k.endswith("/state")])
    source = obs_source(rec, join_at if coverage else None, drops)
    drive(ShedFeed(core, levels), source, sink)
    diff, compared = _compare(recorded, replayed, _is_cut(rec))
    return VerifyResult(
        identical=diff is None,
        compared=compared,
        difference=diff,
        replayed={k: len(v) for k, v in sorted(replayed.items())},
        recorded={k: len(v) for k, v in sorted(recorded.items())},
        recovery=rec.recovery.describe(),
        complete=rec.complete,
        wall_s=time.perf_counter() - t0,
        skipped=rec.describe_skipped(),
        coverage=coverage,
        dropped=drops.skipped,
        drops=drops.describe(),
    )


def _is_cut(rec: Recording) -> bool:
    """A recording cut by kill -9 holds fewer twin outputs than its obs make: compare what it
    has ... and so does a complete copy that `hqm recover` made of such a recording, and a
    recording whose damaged chunks were skipped."""
    recovered = rec.metadata.get("hqm.recover", {})
    return not rec.complete or recovered.get("source_complete") == "false" or bool(rec.skipped)


def _compare(
    recorded: dict[str, list[bytes]], replayed: dict[str, list[bytes]], cut: bool
) -> tuple[Difference | None, int]:
    diff: Difference | None = None
    compared = 0
    topics = sorted(
        {t for t in set(recorded) | set(replayed) if t.rsplit("/", 1)[-1] in TWIN_KINDS}
    )
    for topic in topics:
        r, p = recorded.get(topic, []), replayed.get(topic, [])
        n = min(len(r), len(p)) if cut else max(len(r), len(p))
        for i in range(n):
            a = r[i] if i < len(r) else None
            b = p[i] if i < len(p) else None
            if a != b:
                t, fld, va, vb = _first_field_diff(a, b)
                cand = Difference(topic, i, t, fld, va, vb)
                if diff is None or (t is not None and (diff.t is None or t < diff.t)):
                    diff = cand
                break
            compared += 1
    return diff, compared


@dataclass
class FromResult(VerifyResult):
    plan: seek.StartPlan | None = None


def verify_from(path: str | Path, T: int, config: TwinConfig | None = None) -> FromResult:
    """``--verify --from T``: restore every section from its last snapshot at or before T
    (found through the chunk index, see :mod:`hqm_twin.replay.seek`), replay from there and
    compare the outputs from the snapshot's step on."""
    t0 = time.perf_counter()
    rec = open_recording(path)
    cfg = config or twin_config_of(rec)
    p = seek.plan(rec, T)
    core = TwinCore(cfg)
    _states_as_recorded(core, list(p.states.values()))
    for payload in p.states.values():
        core.restore(payload)
    recorded: dict[str, list[bytes]] = {}
    replayed: dict[str, list[bytes]] = {}
    # the stream from the snapshots on, read once: its params hold the shed level of each obs
    # (an obs comes before its params, so the levels are known before the obs are handled)
    msgs = list(seek.stream_from(rec, p))
    levels: dict[tuple[str, str, int], int] = {}
    drops = DropSet()  # the obs the live twin dropped (status.drops), skipped like verify's
    for m in msgs:
        if m.kind == "status":
            drops.add_status(m.data)
        if m.kind == "params":
            got = shed_of(m.data)
            if got is not None:
                levels[got[0]] = got[1]

    def sink(k: str, pl: bytes) -> None:
        if seek.is_after(p, k.split("/")[1] if k.count("/") == 2 else None, pl):
            replayed.setdefault(k, []).append(pl)

    def source() -> Iterator[tuple[str, bytes]]:
        for m in msgs:
            if m.kind in TWIN_KINDS:
                if seek.is_after(p, m.section, m.data):
                    recorded.setdefault(m.topic, []).append(m.data)
            elif m.kind == "obs":
                st = p.snap_t.get(m.section or "")
                if st is None or (seek._t(m.data) or 0) > st:
                    if not drops.dropped(m.topic, m.data):
                        yield m.topic, m.data

    drive(ShedFeed(core, levels), source(), sink)
    diff, compared = _compare(recorded, replayed, _is_cut(rec))
    return FromResult(
        identical=diff is None,
        compared=compared,
        difference=diff,
        replayed={k: len(v) for k, v in sorted(replayed.items())},
        recorded={k: len(v) for k, v in sorted(recorded.items())},
        recovery=rec.recovery.describe(),
        complete=rec.complete,
        wall_s=time.perf_counter() - t0,
        skipped=rec.describe_skipped(),
        plan=p,
        dropped=drops.skipped,
        drops=drops.describe(),
    )


def what_if_outputs(path: str | Path, out: str | Path) -> list[Path]:
    """The files a what-if into ``out`` writes: the recording, ``<stem>.summary.json``, and
    ``summary.json`` when the recording is a ``run.mcap`` or lives in another folder."""
    out = Path(out)
    files = [out, out.parent / (out.stem + ".summary.json")]
    if out.name == "run.mcap" or not same_file(out.parent, Path(path).parent):
        files.append(out.parent / "summary.json")
    return files


def what_if(
    path: str | Path,
    out: str | Path,
    config: TwinConfig,
    *,
    note: str = "",
    force: bool = False,
) -> dict[str, Any]:
    """What-if: the recorded obs through ``config``; a new recording + summary.json.

    ``out`` must not be the input; an existing output is refused unless ``force``. Every
    file is written under a temporary name and renamed when the what-if succeeded."""
    out = Path(out)
    files = what_if_outputs(path, out)
    check_output(out, inputs=[path], force=force, also=files[1:])
    rec = open_recording(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing_file(out) as tmp:
        summary = _what_if(rec, path, tmp, config, note)
    for f in files[1:]:
        with replacing_file(f) as tmp:
            tmp.write_text(dumps(summary))
    return summary


def _what_if(
    rec: Recording, path: str | Path, out: Path, config: TwinConfig, note: str
) -> dict[str, Any]:
    meta = {k: dict(v) for k, v in rec.metadata.items() if k not in ("hqm.twin", "hqm.recorder")}
    meta["hqm.twin"] = {
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "seed": str(config.seed),
    }
    meta["hqm.versions"] = versions()
    meta["hqm.whatif"] = {"source": str(path), "note": note}
    core = TwinCore(config)
    kinds: list[tuple[str, bytes]] = []
    with McapRecorder(
        out, metadata=meta, attachments=[(n, d, mt) for n, mt, d in rec.attachments]
    ) as w:
        for m in rec.messages():
            if m.kind in TWIN_KINDS or m.kind == "control":
                continue  # the original twin's outputs are replaced by the new ones
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            kinds.append((m.kind or "", m.data))
            if m.kind == "obs":
                for k, p in core.handle(m.topic, m.data):
                    w.write(k, p, m.log_time_ns, m.log_time_ns)
                    kinds.append((k.rsplit("/", 1)[-1], p))
    run = rec.metadata.get("hqm.run", {})
    seed = run.get("seed")
    summary = summarize(
        kinds,
        scenario=run.get("scenario"),
        duration_s=float(run["duration_s"]) if "duration_s" in run else None,
        seed=int(seed) if seed is not None and str(seed).lstrip("-").isdigit() else None,
    )
    summary["whatif_of"] = str(path)
    summary["skipped_chunks"] = rec.describe_skipped()
    summary["trainer"] = config.trainer.to_dict()
    summary["twin"] = {
        "rejected": dict(core.rejected),
        "events": dict(core.events),
        "accepted": core.accepted,
    }
    return summary


def what_if_from(
    path: str | Path, out: str | Path, config: TwinConfig, T: int, *, force: bool = False
) -> tuple[dict[str, Any], seek.StartPlan]:
    """What-if from T: each section starts from the recorded twin's snapshot at or before T
    (taken as the starting state of ``config``) and goes on under ``config``. The new
    recording holds the stretch from the snapshots on, its summary covers that stretch.
    Outputs are refused and written as :func:`what_if` writes them (``force``, temp names)."""
    out = Path(out)
    summary_path = out.parent / (out.stem + ".summary.json")
    check_output(out, inputs=[path], force=force, also=[summary_path])
    rec = open_recording(path)
    p = seek.plan(rec, T)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replacing_file(out) as tmp:
        summary = _what_if_from(rec, path, tmp, config, T, p)
    with replacing_file(summary_path) as tmp:
        tmp.write_text(dumps(summary))
    return summary, p


def _what_if_from(
    rec: Recording, path: str | Path, out: Path, config: TwinConfig, T: int, p: seek.StartPlan
) -> dict[str, Any]:
    meta = {k: dict(v) for k, v in rec.metadata.items() if k not in ("hqm.twin", "hqm.recorder")}
    meta["hqm.twin"] = {
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "seed": str(config.seed),
    }
    meta["hqm.versions"] = versions()
    meta["hqm.whatif"] = {"source": str(path), "from_t": str(T), "start": p.describe()}
    core = TwinCore(config)
    for payload in p.states.values():
        core.restore(payload, any_config=True)
    kinds: list[tuple[str, bytes]] = []
    with McapRecorder(
        out, metadata=meta, attachments=[(n, d, mt) for n, mt, d in rec.attachments]
    ) as w:
        for m in seek.stream_from(rec, p):
            if m.kind in TWIN_KINDS or m.kind == "control":
                continue
            st = p.snap_t.get(m.section or "")
            if st is not None and (seek._t(m.data) or 0) <= st:
                continue  # before the section's starting snapshot
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            kinds.append((m.kind or "", m.data))
            if m.kind == "obs":
                for k, pl in core.handle(m.topic, m.data):
                    w.write(k, pl, m.log_time_ns, m.log_time_ns)
                    kinds.append((k.rsplit("/", 1)[-1], pl))
    summary = summarize(kinds, scenario=rec.metadata.get("hqm.run", {}).get("scenario"))
    summary["whatif_of"] = str(path)
    summary["from_t"] = T
    summary["start"] = p.describe()
    summary["trainer"] = config.trainer.to_dict()
    return summary


def messages_from(rec: Recording, T: int | None) -> Iterator[Any]:
    """The recorded messages (all, or from each section's snapshot at or before T on)."""
    if T is None:
        yield from rec.messages()
        return
    p = seek.plan(rec, T)
    for m in seek.stream_from(rec, p):
        st = p.snap_t.get(m.section or "")
        if st is None and p.note and m.section:
            t = seek._t(m.data)
            if t is not None and t < T:
                continue  # no snapshots: from T on
        if st is not None:
            t = seek._t(m.data)
            if t is not None and t < st:
                continue
        yield m


def _matches(topic: str, patterns: list[str]) -> bool:
    if not patterns:
        return True
    import zenoh

    k = zenoh.KeyExpr(topic)
    return any(k.intersects(zenoh.KeyExpr(p)) for p in patterns)


_T_RE = re.compile(rb'"t"\s*:\s*(\d+)\s*[,}]')
_DT_RE = re.compile(rb'"dt_s"\s*:\s*([0-9.eE+-]+)\s*[,}]')


def sim_time_s(payload: bytes) -> float | None:
    """t · dt_s of a payload [s of simulated time], or None when it carries no step."""
    mt = _T_RE.search(payload)
    md = _DT_RE.search(payload)
    if mt is None or md is None:
        return None
    try:
        return int(mt.group(1)) * float(md.group(1))
    except ValueError:
        return None


def parse_remap(text: str) -> tuple[str, str]:
    """``--remap FROM=TO``: a leading key prefix and its replacement (``hqm=replay``)."""
    src, sep, dst = text.partition("=")
    src, dst = src.strip().strip("/"), dst.strip().strip("/")
    if not sep or not src or not dst:
        raise UsageError(f"--remap {text!r}: expected FROM=TO, e.g. hqm=replay")
    bus.key_expr(dst, "--remap")
    return src, dst


def remap_key(topic: str, rules: Iterable[tuple[str, str]]) -> str:
    """``topic`` with the first matching leading prefix replaced (whole chunks only)."""
    for src, dst in rules:
        if topic == src or topic.startswith(src + "/"):
            return dst + topic[len(src) :]
    return topic


def publish(
    session: Any,
    path: str | Path,
    *,
    rate: float | None = 1.0,
    start_offset_s: float = 0.0,
    topics: Iterable[str] = (),
    wait_subscribers_s: float = 5.0,
    loop: bool = False,
    remap: Iterable[tuple[str, str]] = (),
    stop: Any = None,
    from_t: int | None = None,
) -> dict[str, Any]:
    """Put the recorded samples back on ``session``, paced by simulated time.

    ``rate`` is simulated seconds per wall second (1: as the simulation ran in real time;
    None: as fast as the bus takes it). A message's simulated time is its ``t · dt_s``; one
    without a step goes out with the message before it. ``start_offset_s`` skips the first
    simulated seconds. ``loop`` starts again at the end until ``stop`` (a
    :class:`threading.Event`) is set or Ctrl-C. ``remap`` rewrites leading key prefixes
    (``[("hqm", "replay")]``: ``replay/<section>/<kind>``), so a recording can be replayed
    beside a live twin without mixing. ``from_t``: from each section's last snapshot at or
    before that step (its state first), on every pass."""
    import zenoh

    rec = open_recording(path)
    pats = list(topics)
    rules = list(remap)
    pubs: dict[str, Any] = {}
    sent = passes = 0
    gate = CreditGate(session) if rate is None else None  # at max: paced by consumers' acks
    t0 = time.perf_counter()
    first_sim: float | None = None
    while True:
        passes += 1
        pass_start = time.perf_counter()
        sim = None
        for m in messages_from(rec, from_t):
            if not _matches(m.topic, pats):
                continue
            st = sim_time_s(m.data)
            if st is not None:
                sim = st
            if sim is None:
                sim_rel = 0.0
            else:
                if first_sim is None:
                    first_sim = sim
                sim_rel = sim - first_sim
            if sim_rel < start_offset_s:
                continue
            key = remap_key(m.topic, rules)
            pub = pubs.get(key)
            if pub is None:
                waited_from = time.perf_counter()
                pub = session.declare_publisher(
                    key,
                    reliability=zenoh.Reliability.RELIABLE,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                pubs[key] = pub
                matched = bus.wait_matching(pub, wait_subscribers_s)
                if gate is not None and matched and len(pubs) == 1:
                    gate.wait_consumers(min(1.0, wait_subscribers_s))
                # the wait for subscribers is not simulated time: the schedule starts after it
                # (else the first samples go out in a burst, as many as the wait was long)
                pass_start += time.perf_counter() - waited_from
            if rate is not None:
                lag = (sim_rel - start_offset_s) / rate - (time.perf_counter() - pass_start)
                if lag > 0:
                    if stop is not None:
                        if stop.wait(lag):
                            break
                    else:
                        time.sleep(lag)
            if stop is not None and stop.is_set():
                break
            if gate is not None:
                gate.acquire()
            pub.put(m.data)
            sent += 1
        if not loop or (stop is not None and stop.is_set()) or sent == 0:
            break
    flow: dict[str, Any] = {"paced": False}
    if gate is not None:
        gate.drain(timeout_s=60.0)
        flow = gate.summary()
        gate.close()
    for p in pubs.values():
        p.undeclare()
    return {
        "sent": sent,
        "topics": len(pubs),
        "passes": passes,
        "wall_s": time.perf_counter() - t0,
        "recovery": rec.recovery.describe(),
        "skipped": rec.describe_skipped(),
        "skipped_messages": rec.skipped_messages,
        "flow": flow,
    }


def parse_rate(text: str) -> float | None:
    """``--rate``: a speed factor > 0, or ``max`` (None: as fast as the bus takes it)."""
    if text.strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = float("nan")
    if not (rate > 0 and math.isfinite(rate)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a factor > 0 or 'max'")
    return rate


def _step(text: str) -> int:
    try:
        t = int(text)
    except ValueError:
        t = -1
    if t < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a step t >= 0")
    return t


def add_arguments(parser: argparse.ArgumentParser) -> None:

    parser.add_argument("file", metavar="FILE.mcap", help="the recording")
    g = parser.add_mutually_exclusive_group(required=True)
    g.add_argument(
        "--verify",
        action="store_true",
        help="re-run the twin and compare every pred/params/policy byte for byte",
    )
    g.add_argument("--out", metavar="NEW.mcap", help="what-if re-run into a new recording")
    g.add_argument("--publish", action="store_true", help="put the recording back on zenoh")
    g.add_argument("--info", action="store_true", help="what the file holds (as hqm info FILE)")
    parser.add_argument(
        "--force", action="store_true", help="with --out: overwrite an existing output"
    )
    parser.add_argument(
        "--config",
        metavar="NAME|FILE",
        help="trainer config with --out: a shipped one by name (default, paper) or a TOML file",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one trainer knob (with --out; repeatable)",
    )
    parser.add_argument("--seed", type=twin_seed, default=None, help="twin seed override")
    pub = parser.add_argument_group("--publish")
    pub.add_argument(
        "--rate",
        type=parse_rate,
        default=1.0,
        help="simulated seconds per wall second (1: the simulation's own pace), or 'max'",
    )
    pub.add_argument(
        "--start-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S simulated seconds",
    )
    pub.add_argument(
        "--key",
        nargs="+",
        action="extend",
        default=[],
        metavar="KEYEXPR",
        help="only these key expressions (default: everything recorded)",
    )
    pub.add_argument("--topics", nargs="+", action="extend", dest="key", help=argparse.SUPPRESS)
    pub.add_argument(
        "--loop",
        action="store_true",
        help="start again at the end, until Ctrl-C (the same payloads: a viewer shows them "
        "again, a twin rejects the repeated steps as out of order)",
    )
    pub.add_argument(
        "--remap",
        action="append",
        default=[],
        metavar="FROM=TO",
        help="rewrite a leading key prefix, e.g. hqm=replay (repeatable)",
    )
    pub.add_argument(
        "--prefix",
        default=None,
        metavar="P",
        help="publish on P/<section>/<kind> instead of hqm/...: beside a live twin "
        "without mixing (same as --remap hqm=P)",
    )
    parser.add_argument(
        "--from",
        dest="from_t",
        type=_step,
        default=None,
        metavar="T",
        help="start at each section's last snapshot at or before step T (seconds at 1-s "
        "steps), seeking through the chunk index (with --verify, --out, --publish)",
    )
    bus.add_zenoh_args(parser)


def _config_for(args: argparse.Namespace, rec_path: str) -> TwinConfig:

    try:
        base = twin_config_of(open_recording(rec_path))
    except ReplayError:
        if not (args.config or args.set or args.seed is not None):
            raise
        base = TwinConfig()
    tr = base.trainer
    if args.config:
        tr = load_trainer_config(args.config, None)
    if args.set:
        try:
            tr = tr.with_set(args.set)
        except ValueError as e:
            raise ReplayError(f"--set: {e}") from None
    seed = base.seed if args.seed is None else args.seed
    return TwinConfig(
        trainer=tr,
        seed=seed,
        close_loop=base.close_loop,
        max_gap_s=base.max_gap_s,
        prefix=base.prefix,
        max_sections=base.max_sections,
        idle_rounds=base.idle_rounds,
        snapshot_s=base.snapshot_s,
        snapshot_phase=base.snapshot_phase,
    )


def main(args: argparse.Namespace) -> int:
    if args.info:  # the same as `hqm info FILE`
        info = inspect(args.file)
        print(render(info))
        return 1 if info["state"] == "damaged" else 0
    if args.verify:
        cfg = (
            _config_for(args, args.file)
            if (args.config or args.set or args.seed is not None)
            else None
        )
        if args.from_t is not None:
            r = verify_from(args.file, args.from_t, cfg)
            assert r.plan is not None
            print(f"{args.file}: {r.plan.describe()}", file=sys.stderr)
        else:
            r = verify(args.file, cfg)
        if not r.complete:
            print(f"{args.file}: {r.recovery}; verifying what was recovered", file=sys.stderr)
        for line in r.skipped + r.coverage + r.drops[1:]:
            print(f"{args.file}: {line}", file=sys.stderr)
        dropped = f"; {r.drops[0]}" if r.drops else ""
        if r.identical:
            what = "identical" if not r.skipped else "identical where readable"
            print(f"{what}: {r.compared} messages ({r.wall_s:.2f} s){dropped}")
            return 0 if not r.skipped else 1
        assert r.difference is not None
        print(f"differs: {r.difference.describe()} (after {r.compared} identical){dropped}")
        return 1
    if args.out and args.from_t is not None:
        cfg = _config_for(args, args.file)
        s, plan = what_if_from(args.file, args.out, cfg, args.from_t, force=args.force)
        print(f"{args.file}: {plan.describe()}", file=sys.stderr)
        e = s["error"]["whole_run"]
        print(
            f"what-if from t={args.from_t} written to {args.out}: "
            f"{s['messages'].get('pred', 0)} predictions, error "
            f"{'—' if e is None else f'{100 * e:.2f} %'}"
        )
        return 0
    if args.out:
        cfg = _config_for(args, args.file)
        s = what_if(args.file, args.out, cfg, force=args.force)
        e = s["error"]
        wr = e["whole_run"]
        for line in s["skipped_chunks"]:
            print(f"{args.file}: {line}", file=sys.stderr)
        print(
            f"what-if written to {args.out}: {s['messages'].get('pred', 0)} predictions, "
            f"error whole run {'—' if wr is None else f'{100 * wr:.2f} %'}"
        )
        return 0
    if args.publish:
        topics = [bus.key_expr(k, "--key") for k in args.key]
        rules = [parse_remap(r) for r in args.remap]
        if args.prefix:
            rules.append(parse_remap(f"hqm={args.prefix}"))
        if args.start_offset < 0 or not math.isfinite(args.start_offset):
            raise UsageError(f"--start-offset {args.start_offset}: expected seconds >= 0")
        open_recording(args.file)  # a bad file fails before zenoh starts
        with bus.open_session(bus.options_from_args(args)) as session:
            try:
                s = publish(
                    session,
                    args.file,
                    rate=args.rate,
                    start_offset_s=args.start_offset,
                    topics=topics,
                    loop=args.loop,
                    remap=rules,
                    from_t=args.from_t,
                )
            except KeyboardInterrupt:
                print("hqm replay: interrupted", file=sys.stderr)
                return 130
            bus.linger()
        loops = f", {s['passes']} passes" if args.loop else ""
        for line in s["skipped"]:
            print(f"{args.file}: {line}", file=sys.stderr)
        print(
            f"published {s['sent']} messages on {s['topics']} keys in "
            f"{s['wall_s']:.2f} s{loops} ({s['recovery']})"
        )
        fl = s["flow"]
        lost = fl.get("paced") and (
            fl["outstanding"] > 0 or fl["consumers_lost"] or fl["consumer_dropped"]
        )
        if fl.get("paced"):
            print(
                f"paced by {fl['consumers']} consumers (window {fl['window']}): outstanding "
                f"{fl['outstanding']}, consumers lost {fl['consumers_lost']}, dropped by "
                f"consumers {fl['consumer_dropped']}"
            )
        return 1 if s["skipped"] or lost else 0
    raise UsageError("give one of --verify, --out, --publish, --info")


def decode_all(payloads: Iterable[bytes]) -> int:  # used by the benchmark
    n = 0
    for p in payloads:
        try:
            decode(p)
            n += 1
        except MessageError:
            pass
    return n
