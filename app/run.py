"""``hqm run``: the main job — publisher + twin + recorder (+ viewer) on zenoh over loopback.

Embedded peer mode, no router, no network: one zenoh session in this process listens on a
private loopback port (a free one, never the shared default 7447, so a stray ``hqm publish``
or a second run cannot join) and carries the recorder, the twin and the viewer; the SUMO
publisher runs as a subprocess (``hqm publish``), so SUMO and the twin do not share one GIL,
and connects to that session. Its single link brings it every subscriber's declaration before
its first step, so nothing is published into the void at start-up. Every message goes
through zenoh and the recorder; the run writes ``run.mcap``, ``run.rrd`` (unless
``--no-rrd``) and ``summary.json`` to ``--out``, then checks the recording: every simulated
step once, one pred, one params and one policy per obs, seq continuous.

Nothing is lost or mixed: a folder that holds files is refused unless ``--force``; the run
writes into a hidden folder beside ``--out`` and moves its files in only when it succeeded.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hqm_twin.bus import session as bus
from hqm_twin.bus.flow import DEFAULT_WINDOW
from hqm_twin.bus.twin_service import TwinService, add_trainer_args
from hqm_twin.publishers import sumo_files
from hqm_twin.publishers.scenario import add_scenario_args, load_scenario
from hqm_twin.recorder import mcap_format
from hqm_twin.recorder.service import Recorder
from hqm_twin.recorder.writer import versions
from hqm_twin.replay.reader import open_recording
from hqm_twin.replay.summary import Summarizer, dumps, summarize
from hqm_twin.twin.config_file import load_trainer_config
from hqm_twin.twin.core import DECISIONS, TwinConfig, TwinCore
from hqm_twin.twin.errors import HqmError
from hqm_twin.twin.messages import Obs, key_of
from hqm_twin.twin.outputs import check_output, replacing_dir
from hqm_twin.twin.trainer import TrainerConfig
from hqm_twin.viewer.view import LiveFeed, LiveView

log = logging.getLogger("hqm.run")
SERVING: list[Any] = []  # web viewers kept up after the run (hqm run --viewer serve-web)


@dataclass
class RunOptions:
    scenario: str = "stationary"
    duration_s: float | None = None
    seed: int | None = None
    out: Path = Path("runs/default")
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    twin_seed: int = 1
    close_loop: bool = False
    decision: str = "model"  # TwinConfig.decision: "guarded", "closed_form" or "model"
    headway_s: float | None = None
    upstream_m: float | None = None  # road.upstream_m override (--upstream)
    rrd: bool = True
    viewer: str | None = None  # None, "spawn", "serve-web" or "connect"
    realtime: float | None = None
    progress: bool = True
    bus: bus.BusOptions = field(default_factory=bus.BusOptions)
    run_id: str | None = None
    force: bool = False  # replace the files of a run already in ``out``
    fcd: bool = False  # SUMO's fcd.xml into the run folder
    tripinfo: bool = False  # SUMO's tripinfo.xml into the run folder
    sim_publish_time: bool = False  # MCAP publish_time = simulated time (hqm record --help)
    # at full speed the publisher stays at most this many obs ahead of the twin and the
    # recorder (their acks, bus/flow.py); 0 = unpaced (benchmarks/bench_run.py compares)
    flow_window: int = DEFAULT_WINDOW


# what a run writes into its folder; with --force, those of an older run that this one did
# not write are removed, so that old and new files never sit side by side
RUN_FILES = ("run.mcap", "run.rrd", "summary.json", *sumo_files.FILES)
# SUMO's files of the run that go into the recording as attachments too
ATTACHED = (sumo_files.CONFIG, sumo_files.NET, sumo_files.ROUTES, sumo_files.LOG)


# run.rrd gets a chunk per series every this many messages (~8.5 simulated min of one
# section): the conversion is spread over the run, where this process has time to spare,
# instead of all of it (up to 30 s of wall's worth, FILE_FLUSH_S) at the end; ~5 % larger
RRD_FLUSH_ROWS = 2048


class LiveRerun:
    """The viewer role inside ``hqm run``: hqm/** from zenoh into
    :class:`hqm_twin.viewer.view.LiveView` (``run.rrd``, and a spawned viewer with
    ``--viewer``) through the same :class:`~hqm_twin.viewer.view.LiveFeed` as
    ``hqm view --live``, in a thread of its own."""

    def __init__(
        self, session: Any, rrd: Path | None, mode: str | None, recording_name: str
    ) -> None:
        self.view = LiveView(
            mode or "save",
            save=rrd,
            file_flush_rows=RRD_FLUSH_ROWS,
            recording_id=recording_name,
            recording_name=recording_name,
        )
        self.feed = LiveFeed(session, self.view, queue_size=1 << 16)
        self._stopping = threading.Event()
        self.thread = threading.Thread(
            target=self.feed.run, args=(self._stopping.is_set,), name="hqm-viewer", daemon=True
        )
        self.thread.start()

    @property
    def serving(self) -> bool:
        return bool(self.view.streams) and self.view.streams[0].mode == "serve-web"

    def stop_receiving(self) -> dict[str, Any]:
        """Stop the subscription and send what is buffered; the viewer stays up."""
        self._stopping.set()
        self.feed.wake()
        self.thread.join(timeout=30)
        counts = self.feed.close()
        for sink in self.view.sinks:
            sink.flush()
        return self.view.stats() | counts

    def close(self, wait: bool = False) -> dict[str, Any]:
        if not self._stopping.is_set():
            self.stop_receiving()
        if wait and self.serving:
            web = self.view.streams[0]
            print(f"hqm run: web viewer at {web.web_url} — Ctrl-C to stop serving", flush=True)
            web.wait()
        self.view.close()
        return self.view.stats() | self.feed.close()

    @property
    def where(self) -> str:
        return self.view.where


MAIN_KINDS = ("obs", "pred", "params", "policy")


class LiveSummary:
    """summary.json's figures, computed while the run goes on: the section's obs, pred,
    params and policy from the session (the same samples the recorder gets) into a
    :class:`~hqm_twin.replay.summary.Summarizer` in a thread of its own (decoding them all
    at the end took ~0.2 s of the run's tail), with a SHA-256 of each kind's payloads in
    order. It is used only if the recording read back holds, kind by kind, the very same
    payloads in the same order (:meth:`matches`), which is all a one-section summary
    depends on; else summary.json is computed from the read-back as before."""

    def __init__(self, session: Any, section: str) -> None:
        self.acc = Summarizer()
        self.seen = dict.fromkeys(MAIN_KINDS, 0)
        self._hash = {k: hashlib.sha256() for k in MAIN_KINDS}
        self._q: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._cv = threading.Condition()
        self._subs = [
            session.declare_subscriber(key_of(section, k), self._on_sample(k)) for k in MAIN_KINDS
        ]
        self._thread = threading.Thread(target=self._loop, name="hqm-summary", daemon=True)
        self._thread.start()

    def _on_sample(self, kind: str) -> Any:
        put = self._q.put
        return lambda sample: put((kind, sample.payload.to_bytes()))

    def _loop(self) -> None:
        while (item := self._q.get()) is not None:
            kind, payload = item
            _digest_add(self._hash[kind], payload)
            self.acc.add(kind, payload)
            with self._cv:
                self.seen[kind] += 1
                self._cv.notify_all()

    def wait_for(self, counts: dict[str, int], timeout: float) -> bool:
        """Until it has taken ``counts`` of each kind (bounded); False if not."""
        with self._cv:
            return self._cv.wait_for(
                lambda: all(self.seen[k] >= n for k, n in counts.items()), timeout=timeout
            )

    def close(self) -> None:
        """Undeclare (before the session closes) and finish what was received. Idempotent."""
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()

    def matches(self, messages: list[tuple[str, bytes]]) -> bool:
        """The recording's ``messages`` hold, kind by kind, what this summed up, in order."""
        h = {k: hashlib.sha256() for k in MAIN_KINDS}
        n = dict.fromkeys(MAIN_KINDS, 0)
        for kind, data in messages:
            if kind in h:
                _digest_add(h[kind], data)
                n[kind] += 1
        return (
            n == self.seen
            and len(self.acc.secs) <= 1  # several sections: the order across kinds counts
            and all(h[k].digest() == self._hash[k].digest() for k in MAIN_KINDS)
        )


def _digest_add(h: Any, payload: bytes) -> None:
    h.update(len(payload).to_bytes(8, "little"))
    h.update(payload)


class RunError(HqmError):
    """The run could not be completed (a role failed); nothing in ``--out`` was changed."""


_ERROR_RE = re.compile(rb'"error"\s*:\s*([0-9.eE+-]+)')


class RunProgress:
    """The run's progress bar on stderr, only on a terminal: simulated time, steps per second
    and the running whole-run error (from the twin's ``pred`` messages)."""

    def __init__(self, session: Any, section: str, steps: int, dt_s: float) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.enabled = self.console.is_terminal
        self.steps, self.dt_s = steps, dt_s
        self._sum = 0.0
        self._n = 0
        self._sub: Any = None
        self._t0 = time.monotonic()
        if not self.enabled:
            return
        self._sub = session.declare_subscriber(key_of(section, "pred"), self._on_pred)
        self._p = Progress(
            TextColumn("[bold]hqm run[/bold] " + section),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=self.console,
            transient=True,
        )
        self._task = self._p.add_task("run", total=steps, info="starting SUMO")
        self._p.start()

    def _on_pred(self, sample: Any) -> None:
        m = _ERROR_RE.search(sample.payload.to_bytes())
        if m is not None:
            try:
                self._sum += float(m.group(1))
                self._n += 1
            except ValueError:
                pass

    @staticmethod
    def _hms(s: float) -> str:
        s = round(s)
        return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"

    def update(self, done: int) -> None:
        if not self.enabled or done == 0:
            return
        wall = time.monotonic() - self._t0
        err = f"{100 * self._sum / self._n:5.2f} %" if self._n else "—"
        info = (
            f"sim {self._hms(done * self.dt_s)} / {self._hms(self.steps * self.dt_s)}  "
            f"{done / wall:,.0f} steps/s  error {err}"
        )
        self._p.update(self._task, completed=done, info=info)

    def close(self) -> None:
        if not self.enabled:
            return
        self._p.stop()
        if self._sub is not None:
            self._sub.undeclare()


WARM_STEPS = 40  # obs through a throwaway twin: every compiled kernel the twin reaches


def _warm_up(cfg: TwinConfig, section: str) -> threading.Thread:
    """Load the twin's compiled kernels (numba's cache, ~0.6 s of CPU at the first obs) and
    the read-back's (:func:`mcap_format.warm_up`) in a thread of this process while the
    publisher imports and starts SUMO, so that neither the live twin's first obs nor the
    read-back for summary.json pays it after the publisher's first put. A throwaway
    :class:`TwinCore` on made-up obs of another run id: the kernels are pure, nothing of it
    reaches the bus or the live twin's state."""

    def warm() -> None:
        core = TwinCore(cfg)
        key = key_of(section, "obs")
        for t in range(WARM_STEPS):
            o = Obs(
                run_id="hqm-run-warm-up",
                section=section,
                seq=t,
                t=t,
                dt_s=1.0,
                a=1 + t % 3,
                b=5 * (t % 7 == 0),
                m=10 + t % 5,
                n=t % 4,
                l=5,
                v_free_kmh=100.0,
                L_m=1000.0,
                up_eta_bin_s=5.0,
                up_eta_a=(1, 0, 2, 1),
                up_eta_b=(0, 5, 0, 0),
            )
            core.handle(key, o.encode())
        mcap_format.warm_up()

    th = threading.Thread(target=warm, name="hqm-warm-up", daemon=True)
    th.start()
    return th


def _bus_flags(o: bus.BusOptions) -> list[str]:
    """The command-line flags of a role that connects as ``o`` says."""
    out = ["--mode", o.mode]
    for ep in o.connect:
        out += ["--connect", ep]
    for ep in o.listen:
        out += ["--listen", ep]
    if o.config_file:
        out += ["--zenoh-config", o.config_file]
    return out


def _bus_for_run(opts: bus.BusOptions) -> tuple[bus.BusOptions, bus.BusOptions]:
    """(options for the recorder's session, options for every other role's session).

    No flags: the recorder listens on a private loopback port (a free one, never the shared
    default 7447) and the others connect to it. ``--listen``: the recorder listens there, the
    others connect to its first endpoint. ``--connect`` (e.g. a router): everybody connects.
    ``--zenoh-config``: every role uses the file, with its listen endpoints cleared for all
    but the recorder.
    """
    if opts.config_file:
        return opts, bus.BusOptions(
            opts.mode, opts.connect, (), opts.config_file, {"listen/endpoints": []}
        )
    if opts.listen:
        first = opts.listen[0].replace("0.0.0.0", "127.0.0.1")
        return opts, bus.BusOptions(opts.mode, (first, *opts.connect), ())
    if opts.connect:
        return opts, opts
    # a private port, never the shared default: a stray hqm publish/twin started in another
    # terminal (they meet on 7447) cannot join this run, and two runs never meet
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    return (
        bus.BusOptions(mode="peer", listen=(ep,)),
        bus.BusOptions(mode="peer", connect=(ep,)),
    )


def run(opts: RunOptions, stop_event: threading.Event | None = None) -> dict[str, Any]:
    """Run the main job; returns the summary (also written to ``out/summary.json``)."""

    t_start = time.monotonic()
    scen = load_scenario(opts.scenario).with_overrides(
        duration_s=opts.duration_s,
        seed=opts.seed,
        headway_s=opts.headway_s,
        upstream_m=opts.upstream_m,
    )
    out = check_output(opts.out, force=opts.force)
    # everything is written to a hidden folder beside ``out`` and moved in only when the run
    # succeeded: a run that fails leaves the previous run's files as they were
    with replacing_dir(out, stale=RUN_FILES) as work:
        return _run(opts, scen, out, work, t_start, stop_event)


def _run(
    opts: RunOptions,
    scen: Any,
    out: Path,
    work: Path,
    t_start: float,
    stop_event: threading.Event | None,
) -> dict[str, Any]:
    mcap_path, rrd_path, summary_path = work / "run.mcap", work / "run.rrd", work / "summary.json"
    twin_cfg = TwinConfig(
        trainer=opts.trainer,
        seed=opts.twin_seed,
        close_loop=opts.close_loop,
        decision=opts.decision,
    )
    steps = round(scen.duration_s / scen.dt_s)
    run_id = opts.run_id or f"{scen.name}-s{scen.seed}"
    section = scen.section
    metadata = {
        "hqm.run": {
            "scenario": scen.name,
            "seed": scen.seed,
            "duration_s": scen.duration_s,
            "run_id": run_id,
            "section": section,
            "steps": steps,
            "close_loop": opts.close_loop,
            "command": " ".join(sys.argv),
            "scenario_config": json.dumps(scen.to_dict(), sort_keys=True),
        },
        "hqm.twin": {
            "config": json.dumps(twin_cfg.to_dict(), sort_keys=True),
            "seed": str(twin_cfg.seed),
        },
        "hqm.versions": versions(),
    }
    attachments = [(f"scenario/{scen.name}.toml", scen.source_text.encode())]

    listen, connect = _bus_for_run(opts.bus)
    # recorder, twin and viewer share one session: the publisher (a subprocess, so that SUMO
    # does not share a GIL with the twin) connects to it and, on that one link, learns every
    # subscriber before its first step
    marks: dict[str, float] = {"start": t_start}  # the summary's timeline
    s_rec = bus.open_session(listen)
    marks["session"] = time.monotonic()
    viewer: LiveRerun | None = None
    pub_proc: subprocess.Popen[bytes] | None = None
    tmp = Path(tempfile.mkdtemp(prefix="hqm-run-"))
    ready_key = f"hqm-ready/{uuid.uuid4().hex}"
    err = open(tmp / "publisher.err", "wb")  # shown when it fails
    bar: RunProgress | None = None
    live: LiveSummary | None = None
    try:
        scen_file = tmp / f"{scen.name}.toml"
        scen_file.write_text(scen.source_text)
        pub_json = tmp / "publisher.json"
        cmd = [
            sys.executable, "-m", "hqm_twin.cli", "publish",
            "--scenario", str(scen_file),
            "--duration", repr(float(scen.duration_s)),
            "--seed", str(scen.seed),
            "--headway", repr(float(scen.headway_s)),
            "--upstream", repr(float(scen.road.upstream_m)),
            "--run-id", run_id,
            "--wait-subscribers", "60",
            "--ready-key", ready_key,
            "--summary-json", str(pub_json), "--no-summary",
            *(["--realtime", repr(opts.realtime)] if opts.realtime else []),
            "--flow-window", str(opts.flow_window),
            # the twin and the recorder below acknowledge (bus/flow.py)
            *(["--expect-consumers", "2"] if opts.flow_window > 0 else []),
            *([] if opts.close_loop else ["--no-control"]),
            "--no-progress",  # the run shows its own
            "--sumo-dir", str(work),
            *(["--fcd"] if opts.fcd else []),
            *(["--tripinfo"] if opts.tripinfo else []),
            *_bus_flags(connect),
        ]  # fmt: skip
        # started first: it imports and starts SUMO while the roles here come up
        pub_proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        marks["publisher_spawned"] = time.monotonic()
        recorder = Recorder(
            s_rec,
            mcap_path,
            metadata=metadata,
            attachments=attachments,
            sim_publish_time=opts.sim_publish_time,
        ).start()
        twin = TwinService(s_rec, twin_cfg).start()
        if opts.rrd or opts.viewer:
            viewer = LiveRerun(s_rec, rrd_path if opts.rrd else None, opts.viewer, f"{run_id}-live")
            if opts.viewer and opts.progress:
                print(f"hqm run: viewer {viewer.where}", flush=True)
        live = LiveSummary(s_rec, section)
        ready = s_rec.declare_subscriber(ready_key, lambda _s: None)  # last: the barrier
        marks["roles_up"] = time.monotonic()
        warm = _warm_up(twin_cfg, section)  # while the publisher starts SUMO
        if opts.progress:
            bar = RunProgress(s_rec, section, steps, scen.dt_s)
        obs_key = key_of(section, "obs")
        # until the publisher's summary is there (written just before it closes its
        # session and exits: the rest of its exit overlaps what follows) or it exited
        while pub_proc.poll() is None and not pub_json.exists():
            if stop_event is not None and stop_event.wait(0.01):
                pub_proc.send_signal(signal.SIGINT)
                pub_proc.wait()
            elif stop_event is None:
                time.sleep(0.01)
            if bar is not None:
                bar.update(recorder.counts().get(obs_key, 0))
        marks["publisher_done"] = time.monotonic()
        warm.join()  # long done (it takes well under a second)
        ready.undeclare()
        if not pub_json.exists():
            tail = " ".join((tmp / "publisher.err").read_text()[-2000:].split())
            raise RunError(f"the publisher exited with {pub_proc.returncode}: {tail}")
        pub_summary = json.loads(pub_json.read_text())
        n_obs = int(pub_summary.get("steps", steps))
        keys = {key_of(section, k): n_obs for k in ("obs", "pred", "params", "policy")}
        complete = recorder.wait_for(keys, timeout=60.0)
        marks["recorded"] = time.monotonic()
        # it takes the same samples as the recorder: done about when the recorder is (a
        # run that is not complete falls back to the read-back below anyway)
        live.wait_for({k: n_obs for k in MAIN_KINDS}, timeout=10.0 if complete else 0.5)
        live.close()
        for name in ATTACHED:  # written by the publisher: in the recording too
            if (work / name).is_file():
                recorder.writer.add_attachment(f"sumo/{name}", (work / name).read_bytes())
        marks["attached"] = time.monotonic()
        twin_summary = twin.stop()
        marks["twin_stopped"] = time.monotonic()
        viewer_stats = None
        if viewer is not None:
            viewer_stats = viewer.stop_receiving()
            if viewer.serving:
                SERVING.append(viewer)  # main() shows the summary, then serves until Ctrl-C
            else:
                viewer.close()
            viewer = None
            marks["viewer_stopped"] = time.monotonic()
        rec_summary = recorder.stop()
        marks["stopped"] = time.monotonic()
    finally:
        if pub_proc is not None and pub_proc.poll() is None:
            try:  # it wrote its summary and is closing: let it (bounded)
                if pub_json.exists():
                    pub_proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            if pub_proc.poll() is None:
                pub_proc.kill()
                pub_proc.wait()
        if bar is not None:
            bar.close()
        err.close()
        if viewer is not None:
            viewer.close()
        if live is not None:
            live.close()
        s_rec.close()
        shutil.rmtree(tmp, ignore_errors=True)
    marks["closed"] = time.monotonic()

    rec = open_recording(mcap_path)
    msgs = [(m.kind or "", m.data) for m in rec.messages()]
    marks["read_back"] = time.monotonic()
    if live is not None and live.matches(msgs):  # the same bytes: the same figures
        counts: dict[str, int] = {}
        for kind, _ in msgs:
            counts[kind] = counts.get(kind, 0) + 1
        summary = live.acc.result(
            scenario=scen.name, duration_s=scen.duration_s, seed=scen.seed, counts=counts
        )
        marks["summary_verified"] = time.monotonic()  # live, checked against the file
    else:
        summary = summarize(msgs, scenario=scen.name, duration_s=scen.duration_s, seed=scen.seed)
    marks["summarized"] = time.monotonic()
    summary["wall_s"] = time.monotonic() - t_start
    # each phase's end, s since the run started; publisher.* from its own summary (the same
    # machine clock)
    pub_marks = {f"publisher.{k}": v for k, v in (pub_summary.pop("timeline", None) or {}).items()}
    summary["timeline_s"] = {
        k: round(v - t_start, 3)
        for k, v in sorted({**marks, **pub_marks}.items(), key=lambda kv: kv[1])
    }
    summary["run_id"] = run_id
    summary["steps"] = n_obs
    summary["complete"] = complete
    # the road SUMO drove: its upstream_m is the roadside unit's reach (obs.up_eta_*)
    summary["road"] = dataclasses.asdict(scen.road)
    summary["publisher"] = pub_summary
    summary["twin"] = twin_summary
    summary["recorder"] = {
        k: rec_summary.get(k)
        for k in (
            "messages",
            "bytes",
            "gaps",
            "missing",
            "duplicates",
            "reorders",
            "file_bytes",
            "overflow",
            "error",
        )
    }
    summary["viewer"] = viewer_stats
    summary["files"] = {
        "mcap": str(out / mcap_path.name),
        "rrd": str(out / rrd_path.name) if opts.rrd else None,
        "summary": str(out / summary_path.name),
        "sumocfg": str(out / sumo_files.CONFIG),
        **{
            k: str(out / f)
            for k, f in (("fcd", sumo_files.FCD), ("tripinfo", sumo_files.TRIPINFO))
            if getattr(opts, k)
        },
        "sumo_log": str(out / sumo_files.LOG),
    }
    summary["checks"] = _checks(summary, n_obs, rec_summary)
    summary_path.write_text(dumps(summary))
    return summary


def _checks(summary: dict[str, Any], n_obs: int, rec: dict[str, Any]) -> dict[str, Any]:
    m = summary["messages"]
    flow = (summary.get("publisher") or {}).get("flow") or {}
    return {
        # the publisher was paced by the twin's and the recorder's acks (bus/flow.py) and
        # nobody dropped: not the twin's inbox, not the recorder's, no consumer went away
        "nothing_dropped": not (summary.get("twin") or {}).get("dropped")
        and not rec.get("overflow")
        and not flow.get("consumer_dropped")
        and not flow.get("consumers_lost")
        and not flow.get("outstanding"),
        "every_step_once": m.get("obs") == n_obs,
        "one_pred_params_policy_per_obs": m.get("pred")
        == m.get("params")
        == m.get("policy")
        == n_obs,
        "seq_continuous": rec.get("gaps", 1) == 0
        and rec.get("duplicates", 1) == 0
        and rec.get("reorders", 1) == 0,
    }


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.2f} %"


def _counts(d: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v:,}" for k, v in d.items() if v) or "none"


def summary_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The summary table's rows: readable figures, units in the labels."""
    rows: list[tuple[str, str]] = []
    e = s["error"]
    rows.append(("error, whole run (nowcast)", _pct(e["whole_run"])))
    rows.append((f"error after the {e['warmup_s']:.0f}-s warm-up", _pct(e["after_warmup"])))
    for h in sorted(int(k[9:-1]) for k in e if k.startswith("forecast_")):
        fc, pers = e.get(f"forecast_{h}s"), e.get(f"persistence_{h}s")
        txt = f"{_pct(fc)} / {_pct(pers)}"
        if fc is not None and pers:
            txt += f" ({100 * (1 - fc / pers):+.1f} % vs persistence)"
        if e.get(f"recent_mean_{h}s") is not None:
            txt += f"; recent mean {_pct(e[f'recent_mean_{h}s'])}"
        cov, width = e.get(f"coverage_{h}s"), e.get(f"width_{h}s")
        if cov is not None and width is not None:
            txt += f"; 90 % interval covers {100 * cov:.1f} %, mean width {width:.0f} veh"
        rows.append((f"{h}-s forecast (published) / persistence", txt))
    th = s["theta"]
    if th["T_s"] is not None:
        nominal = s.get("nominal_T_s")
        rows.append(
            (
                "θ (last): T / ρ / F / γ",
                f"{th['T_s']:.0f} s / {th['rho']:.2f} / {th['F_veh_per_h']:,.0f} veh/h / "
                f"{th['gamma']:.2f}" + (f"  (L/v = {nominal:.0f} s)" if nominal else ""),
            )
        )
    d = s["delta_star_s"]
    spread = s.get("delta_star_second_half")
    txt = "no finite headway" if d is None else f"{d:.2f} s"
    if spread:
        txt += (
            f"; 2nd half median {spread['median']:.2f} s "
            f"(p10–p90 {spread['p10']:.2f}–{spread['p90']:.2f} s)"
        )
    rows.append(("Δ* (last)", txt))
    p = s.get("publisher") or {}
    ctl = p.get("control") or {}
    if ctl.get("enabled"):
        rows.append(
            (
                "control (closed loop)",
                f"{s['messages'].get('control', 0):,} sent by the twin, {ctl.get('accepted', 0):,} "
                f"accepted by the publisher, rejected {_counts(ctl.get('rejected') or {})}; "
                f"last headway {p.get('headway_s', 0.0):.2f} s",
            )
        )
    m = s["messages"]
    main = " / ".join(f"{m.get(k, 0):,}" for k in ("obs", "pred", "params", "policy"))
    other = {k: v for k, v in m.items() if k not in ("obs", "pred", "params", "policy")}
    rows.append(
        (
            "messages obs / pred / params / policy",
            main + (f"  (+ {_counts(other)})" if other else ""),
        )
    )
    rows.append(("rejected by the twin", _counts((s.get("twin") or {}).get("rejected") or {})))
    f = p.get("flow") or {}
    rows.append(
        (
            "flow (publisher paced / consumers / lost)",
            f"paced by {f.get('consumers', 0)} consumers (window {f.get('window')}, waited "
            f"{f.get('waits', 0):,} times), consumers lost {f.get('consumers_lost', 0)}, "
            f"dropped {f.get('consumer_dropped', 0):,}"
            if f.get("paced")
            else "not paced (real time, or no acknowledging consumer)",
        )
    )
    vin, vout = p.get("vehicles_in"), p.get("vehicles_out")
    if isinstance(vin, dict) and isinstance(vout, dict):
        rows.append(
            (
                "vehicles in / out (human, CAV)",
                f"{vin.get('human', 0):,} + {vin.get('cav', 0):,} / "
                f"{vout.get('human', 0):,} + {vout.get('cav', 0):,}",
            )
        )
    if "collisions" in p:
        rows.append(("collisions / teleports", f"{p['collisions']} / {p.get('teleports', 0)}"))
    rows.append(
        (
            "checks",
            ", ".join(
                f"{k.replace('_', ' ')} {'ok' if v else 'FAIL'}" for k, v in s["checks"].items()
            ),
        )
    )
    wall = s["wall_s"]
    sim = float((s.get("publisher") or {}).get("simulated_s") or s.get("steps", 0))
    speed = f" ({sim / wall:,.0f}× real time)" if wall > 0 and sim else ""
    rows.append(("wall time", f"{wall:.1f} s{speed}"))
    return rows


def print_summary(s: dict[str, Any]) -> None:
    """The table (figures) and then the files, whole paths, on stdout."""
    from rich.console import Console
    from rich.table import Table

    console = Console() if sys.stdout.isatty() else Console(width=120)
    t = Table(
        title=f"hqm run — {s['scenario']}, seed {s['seed']}, {s['duration_s']:,.0f} simulated s"
        + (f", {road['upstream_m']:,.0f} m before the section" if (road := s.get("road")) else ""),
        title_justify="left",
        show_header=False,
    )
    t.add_column("figure", no_wrap=True)
    t.add_column("value", overflow="fold")
    for k, v in summary_rows(s):
        t.add_row(k, v)
    console.print(t)
    for k, v in s["files"].items():  # plain lines: a path is never cut
        if v:
            print(f"  {k + ':':<10} {Path(v).absolute()}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_args(parser)
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="output folder (default runs/<scenario>-s<seed>)"
    )
    add_trainer_args(parser, seed_flag="--twin-seed")
    parser.add_argument(
        "--close-loop",
        action="store_true",
        help="the twin's decision drives the publisher's headway controller",
    )
    parser.add_argument(
        "--decision",
        choices=DECISIONS,
        default="model",
        help="model (default): the learned HQM tests headways 0..12 s on the recent window "
        "and the least predicted delay is applied when its gain is clear and the twin is "
        "sure, else 0; guarded: the closed form Δ* applied only when the twin is sure; "
        "closed_form: Δ* as computed (the first build's). policy says which and why",
    )
    parser.add_argument(
        "--realtime",
        type=float,
        default=None,
        metavar="FACTOR",
        help="pace the simulation at FACTOR × real time (default: max speed)",
    )
    parser.add_argument(
        "--viewer",
        nargs="?",
        const="spawn",
        choices=["spawn", "serve-web"],
        default=None,
        help="show the run live: spawn a native rerun viewer (default) or serve the web "
        "viewer on 127.0.0.1 (serve-web)",
    )
    parser.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    parser.add_argument("--fcd", action="store_true", help="also write SUMO's fcd.xml (large)")
    parser.add_argument("--tripinfo", action="store_true", help="also write SUMO's tripinfo.xml")
    parser.add_argument(
        "--publish-time",
        choices=["bus", "sim"],
        default="bus",
        help="MCAP publish_time: zenoh's timestamp (bus) or the simulated time t*dt_s (sim)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace the run already in --out (default: refuse)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    bus.add_zenoh_args(parser)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    scen = load_scenario(args.scenario)
    seed = args.seed if args.seed is not None else scen.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scen.name}-s{seed}"
    opts = RunOptions(
        scenario=args.scenario,
        duration_s=args.duration,
        seed=args.seed,
        out=out,
        trainer=load_trainer_config(args.config, args.set),
        twin_seed=args.twin_seed,
        close_loop=args.close_loop,
        decision=args.decision,
        headway_s=args.headway,
        upstream_m=args.upstream,
        rrd=not args.no_rrd,
        viewer=args.viewer,
        realtime=args.realtime,
        progress=not args.quiet,
        bus=bus.options_from_args(args),
        force=args.force,
        fcd=args.fcd,
        tripinfo=args.tripinfo,
        sim_publish_time=args.publish_time == "sim",
    )
    check_output(out, force=args.force)  # before anything starts
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    s = run(opts, stop_event=stop)
    print_summary(s)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    while SERVING:
        SERVING.pop().close(wait=True)
    return 0 if all(s["checks"].values()) else 1
