"""``hqm publish``: run the SUMO testbed and put one ``obs`` per step on zenoh.

The library entry is :func:`publish`; :func:`main` only turns flags into a scenario and a
session. ``hqm run`` starts this verb as a subprocess (SUMO then has a core and a GIL of its
own) with ``--ready-key`` (its barrier) and ``--summary-json``.

- Key: ``hqm/<section>/obs``, published reliably with congestion control BLOCK: the
  publisher waits rather than drops when zenoh's queue towards a subscriber is full (zenoh
  has no end-to-end flow control beyond that: the credit gate below adds it). Before step 0
  the publisher waits (bounded by ``wait_subscribers_s``) until a subscriber matches, so one
  started first sees step 0.
- As fast as possible by default, credit-paced (bus/flow.py): never more than ``window``
  obs ahead of the slowest consumer that acknowledges (``hqm twin``, ``hqm record``, the
  twin and recorder inside ``hqm run``); at the end it waits until they have taken all, and
  ``main`` exits 1 if one dropped, went away or still lagged. ``realtime=FACTOR`` paces one
  step per dt/FACTOR wall s instead (the clock's pace; no credit).
- Closed loop: with ``control=True`` it subscribes to ``hqm/<section>/control`` and applies
  every valid ``control`` message's ``headway_s`` to the platoon controller before the next
  step. A malformed control message (not JSON, wrong type, NaN, negative, above 600 s,
  another section ...) is rejected, counted by reason and logged; the run goes on.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from hqm_twin.bus.flow import DEFAULT_WINDOW, CreditGate
from hqm_twin.bus.session import (
    add_zenoh_args,
    describe,
    linger,
    open_session,
    options_from_args,
    wait_matching,
)
from hqm_twin.publishers.scenario import (
    HEADWAY_MAX_S,
    Scenario,
    add_scenario_args,
    check_realtime,
    load_scenario,
)
from hqm_twin.publishers.synthetic import flow_verdict
from hqm_twin.publishers.synthetic import main as synthetic_main
from hqm_twin.publishers.testbed import Testbed
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.messages import Control, MessageError, decode, key_of

log = logging.getLogger("hqm_twin.publishers.verb")
MAX_HEADWAY_S = HEADWAY_MAX_S  # the same bound as a scenario's headway_s


class ControlInbox:
    """Pull-style reader of ``control`` messages for one section (validates, counts)."""

    def __init__(self, session: Any, section: str) -> None:
        self.section = section
        self.key = key_of(section, "control")
        self.subscriber = session.declare_subscriber(self.key)
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    def poll(self) -> float | None:
        """Drain pending samples; the last valid headway [s], or None if none came."""
        latest: float | None = None
        while True:
            sample = self.subscriber.try_recv()
            if sample is None:
                return latest
            h = self.handle(bytes(sample.payload.to_bytes()))
            if h is not None:
                latest = h

    def handle(self, payload: bytes) -> float | None:
        try:
            msg = decode(payload, expected="control")
        except MessageError as e:
            self.rejected[e.code] += 1
            log.warning("rejected control message on %s: %s", self.key, e)
            return None
        assert isinstance(msg, Control)
        if msg.section != self.section:
            self.rejected["section"] += 1
            log.warning(
                "rejected control message on %s: section: %r is not %r",
                self.key,
                msg.section,
                self.section,
            )
            return None
        if msg.headway_s > MAX_HEADWAY_S:
            self.rejected["range"] += 1
            log.warning(
                "rejected control message on %s: headway_s: %r above the maximum %r s",
                self.key,
                msg.headway_s,
                MAX_HEADWAY_S,
            )
            return None
        self.accepted += 1
        return float(msg.headway_s)

    def close(self) -> None:
        self.subscriber.undeclare()


def unique_run_id(section: str, seed: int) -> str:
    """A run id no rerun of the same command repeats (scenario and seed stay readable in it;
    they are in every obs' section and in the recording's metadata as well)."""
    return f"{section}-s{seed}-{os.urandom(3).hex()}"


def wait_for_subscribers(publisher: Any, timeout_s: float) -> bool:
    """Wait (bounded) until the publisher has a matching subscriber."""
    return wait_matching(publisher, timeout_s, poll_s=0.01)


def publish(
    session: Any,
    scenario: Scenario,
    *,
    realtime: float | None = None,
    control: bool = True,
    progress: bool = True,
    run_id: str | None = None,
    stop_event: threading.Event | None = None,
    wait_subscribers_s: float = 3.0,
    ready_key: str | None = None,
    sumo_dir: str | Path | None = None,
    fcd: bool = False,
    tripinfo: bool = False,
    window: int = DEFAULT_WINDOW,
    expect_consumers: int | None = None,
) -> dict[str, Any]:
    """Run the testbed of ``scenario`` and publish every obs on ``session``; the summary.

    At full speed (``realtime`` None) and ``window`` > 0, each put waits for credit from the
    consumers' acks (bus/flow.py); the summary's ``flow`` says whether it was paced, by how
    many consumers, and what they lost. ``expect_consumers``: the caller knows how many
    acknowledging consumers there are (``hqm run``: the twin and the recorder): the first
    put waits until that many have acknowledged (bounded) instead of settling
    (:meth:`~hqm_twin.bus.flow.CreditGate.wait_consumers`); 0 = do not wait for any. The
    summary's ``timeline`` holds ``time.monotonic()`` at each phase (SUMO started, barrier,
    consumers heard, last put, drained)."""
    import zenoh

    if realtime is not None and not realtime > 0:
        raise ValueError(f"realtime: expected a factor > 0, got {realtime!r}")
    key = key_of(scenario.section, "obs")
    pub = session.declare_publisher(
        key,
        reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    inbox = ControlInbox(session, scenario.section) if control else None
    marks: dict[str, float] = {"publish": time.monotonic()}  # the summary's timeline
    # declared before SUMO starts: the consumers' acks (heartbeats) are heard meanwhile
    gate = CreditGate(session, window=window) if realtime is None and window > 0 else None
    matched = False
    flow: dict[str, Any] = {"paced": False}
    sent = 0
    interrupted = False
    wall0 = time.perf_counter()
    bar: _Progress | None = None
    try:
        # SUMO starts first: its start-up overlaps the consumers coming up (nothing is put
        # before the barrier, the match and the consumers' first acks below)
        with Testbed(scenario, run_id=run_id, files_dir=sumo_dir, fcd=fcd, tripinfo=tripinfo) as tb:
            marks["sumo_started"] = time.monotonic()
            if ready_key:
                # a barrier: the caller declares a subscriber on ready_key after all the
                # others on its session; declarations travel in order, so once this one
                # matches, all do
                barrier = session.declare_publisher(ready_key)
                if not wait_for_subscribers(barrier, wait_subscribers_s):
                    log.warning("nobody declared %s within %.1f s", ready_key, wait_subscribers_s)
                barrier.undeclare()
                marks["barrier"] = time.monotonic()
            matched = wait_for_subscribers(pub, wait_subscribers_s)
            if not matched:
                log.info(
                    "no subscriber on %s after %.1f s; publishing anyway", key, wait_subscribers_s
                )
            if gate is not None and matched:  # their first acks
                gate.wait_consumers(min(1.0, wait_subscribers_s), expect=expect_consumers)
            marks["consumers"] = time.monotonic()
            wall0 = time.perf_counter()
            bar = _Progress(scenario.steps, scenario.section) if progress else None
            t_start = time.monotonic()
            while not tb.done:
                if stop_event is not None and stop_event.is_set():
                    interrupted = True
                    break
                if inbox is not None:
                    h = inbox.poll()
                    if h is not None and h != tb.headway_s:
                        tb.set_headway(h)
                obs = tb.step()
                if gate is not None:
                    gate.acquire()
                pub.put(obs.encode())
                sent += 1
                if bar is not None:
                    bar.update(obs.t + 1, obs.m + obs.n, tb.headway_s)
                if realtime is not None:
                    due = t_start + (obs.t + 1) * scenario.dt_s / realtime
                    wait = due - time.monotonic()
                    if wait > 0:
                        if stop_event is not None:
                            stop_event.wait(wait)
                        else:
                            time.sleep(wait)
            marks["last_put"] = time.monotonic()
            summary = tb.summary()
            # the measured head-to-head gaps of the platoons at the lane drop come from these
            summary["platoon_passing_s"] = tb.platoon_passing_times()
    except KeyboardInterrupt:
        interrupted = True
        summary = {}
    finally:
        if bar is not None:
            bar.close()
        if gate is not None:
            t_drain = time.perf_counter()
            if not interrupted:
                gate.drain(timeout_s=60.0)  # every consumer has taken all of it (bounded)
            flow = gate.summary()
            flow["drain_s"] = round(time.perf_counter() - t_drain, 3)  # after the last put
            gate.close()
            marks["drained"] = time.monotonic()
        if inbox is not None:
            inbox.close()
        pub.undeclare()
    summary.update(
        {
            "key": key,
            "messages": {"obs": sent},
            "matched_subscriber": matched,
            "interrupted": interrupted,
            "control": {
                "enabled": control,
                "accepted": inbox.accepted if inbox else 0,
                "rejected": dict(sorted(inbox.rejected.items())) if inbox else {},
            },
            "wall_s": round(time.perf_counter() - wall0, 3),
            "flow": flow,
            # time.monotonic() (the machine's clock, shared by its processes) at each phase
            "timeline": marks,
        }
    )
    return summary


class _Progress:
    """A rich progress bar, refreshed at most every 0.2 s (cheap at full speed)."""

    def __init__(self, total: int, section: str) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        self._p = Progress(
            "[bold]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            "{task.fields[info]}",
            TimeElapsedColumn(),
            transient=False,
            console=Console(stderr=True),  # progress on stderr, results on stdout
        )
        self._task = self._p.add_task(f"publish {section}", total=total, info="")
        self._p.start()
        self._last = 0.0
        self._done, self._info = 0, (0, 0.0)

    def update(self, done: int, on_section: int, headway_s: float) -> None:
        now = time.monotonic()
        self._done, self._info = done, (on_section, headway_s)
        if now - self._last >= 0.2:
            self._last = now
            info = f"m+n={on_section:4d}  Δ={headway_s:.1f}s"
            self._p.update(self._task, completed=done, info=info)

    def close(self) -> None:
        on, h = self._info
        self._p.update(self._task, completed=self._done, info=f"m+n={on:4d}  Δ={h:.1f}s")
        self._p.stop()


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_args(parser)
    parser.add_argument(
        "--realtime",
        type=float,
        default=None,
        metavar="FACTOR",
        help="pace at FACTOR x real time (default: as fast as possible)",
    )
    parser.add_argument(
        "--run-id",
        default=None,
        help="run id (default <section>-s<seed>-<6 random hex>: a rerun is a new run)",
    )
    parser.add_argument(
        "--no-control", action="store_true", help="ignore control messages (open loop)"
    )
    parser.add_argument(
        "--wait-subscribers",
        type=float,
        default=3.0,
        metavar="S",
        help="wait up to S s for a subscriber before step 0 (default 3)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--sumo-dir",
        default=None,
        metavar="DIR",
        help="write the net, the routes, sumo.sumocfg and sumo.log (SUMO's warnings) to DIR",
    )
    parser.add_argument("--fcd", action="store_true", help="with --sumo-dir: SUMO's fcd.xml")
    parser.add_argument(
        "--tripinfo", action="store_true", help="with --sumo-dir: SUMO's tripinfo.xml"
    )
    parser.add_argument(
        "--flow-window",
        type=int,
        default=DEFAULT_WINDOW,
        metavar="N",
        help="at full speed: at most N samples ahead of the slowest acknowledging consumer "
        f"(bus/flow.py; default {DEFAULT_WINDOW}; 0 = unpaced)",
    )
    parser.add_argument(
        "--synthetic",
        type=int,
        default=None,
        metavar="N",
        help="publish N synthetic sections instead of SUMO (publishers.synthetic)",
    )
    parser.add_argument(
        "--ready-key",
        default=None,
        metavar="KEYEXPR",
        help="before step 0, wait until a subscriber on this key appears (hqm run's barrier)",
    )
    parser.add_argument(
        "--expect-consumers",
        type=int,
        default=None,
        metavar="N",
        help="N acknowledging consumers will come (hqm run: its twin and recorder): start "
        "as soon as N acknowledged instead of settling 0.5 s (bus/flow.py); and when they "
        "have acknowledged every obs at the end, close at once (no linger)",
    )
    parser.add_argument(
        "--no-summary", action="store_true", help="no closing summary table (hqm run has its own)"
    )
    parser.add_argument(
        "--summary-json",
        default=None,
        metavar="FILE",
        help="also write the closing summary as JSON (hqm run reads it)",
    )
    add_zenoh_args(parser)


def main(args: argparse.Namespace) -> int:
    check_realtime(args.realtime)
    if not 0 <= args.flow_window <= 1_000_000:
        raise UsageError(f"--flow-window: expected 0..1000000, got {args.flow_window}")
    if args.synthetic is not None:
        if getattr(args, "upstream", None) is not None:
            raise UsageError("--upstream: the synthetic corridor has no road (SUMO testbed only)")
        return int(synthetic_main(args) or 0)
    # hqm run's publisher (no summary, stderr a file): plain text, rich not imported (~40 ms
    # of its start-up, on the main job's critical path)
    console: Any = None
    if not (args.no_summary and not sys.stderr.isatty()):
        from rich.console import Console

        console = Console(stderr=True)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    scenario = load_scenario(args.scenario).with_args(args)
    if (args.fcd or args.tripinfo) and not args.sumo_dir:
        raise UsageError("--fcd and --tripinfo write into --sumo-dir DIR: give it")
    opts = options_from_args(args)
    what = f"({scenario.steps} steps, seed {scenario.seed}, Δ={scenario.headway_s} s)"
    if console is not None:
        console.print(f"publishing [bold]{scenario.section}[/bold] {what} on {describe(opts)}")
    else:
        print(f"publishing {scenario.section} {what} on {describe(opts)}", file=sys.stderr)
    with open_session(opts) as session:
        s = publish(
            session,
            scenario,
            realtime=args.realtime,
            control=not args.no_control,
            progress=not args.no_progress and console is not None and console.is_terminal,
            run_id=args.run_id or unique_run_id(scenario.section, scenario.seed),
            wait_subscribers_s=args.wait_subscribers,
            ready_key=args.ready_key,
            sumo_dir=args.sumo_dir,
            fcd=args.fcd,
            tripinfo=args.tripinfo,
            window=args.flow_window,
            expect_consumers=args.expect_consumers,
        )
        f = s["flow"]
        # every expected consumer acknowledged every obs: nothing of ours is still queued
        # (hqm run's subscribers all sit on the one session those consumers share)
        acked = (
            args.expect_consumers is not None
            and f.get("paced")
            and f.get("consumers", 0) >= args.expect_consumers
            and not f.get("outstanding")
            and not f.get("consumers_lost")
        )
        if not acked:
            linger()
        if args.summary_json:
            # before the session closes and the process exits: hqm run goes on as soon as
            # the file is there (written whole, then renamed: never seen half-written)
            out = Path(args.summary_json)
            part = out.with_name(out.name + ".part")
            part.write_text(json.dumps(s, indent=2, default=str) + "\n")
            part.replace(out)
    if not args.no_summary:
        _print_summary(Console(), s)  # the result, on stdout
    if s.get("interrupted"):
        return 130
    return flow_verdict(s["flow"])


def _flow_row(f: dict[str, Any]) -> str:
    if not f.get("paced"):
        return "not paced (real time, --flow-window 0 or no acknowledging consumer)"
    return (
        f"paced by {f['consumers']} consumers (window {f['window']}, waited {f['waits']}); "
        f"consumers lost {f['consumers_lost']}, dropped by them {f['consumer_dropped']}, "
        f"outstanding {f['outstanding']}"
    )


def _print_summary(console: Any, s: dict[str, Any]) -> None:
    from rich.table import Table

    t = Table(title="hqm publish: summary", show_header=False)
    vin, vout = s.get("vehicles_in", {}), s.get("vehicles_out", {})
    rows = [
        ("run", s.get("run_id", "")),
        ("steps", s.get("steps", 0)),
        ("vehicles in (human/cav)", f"{vin.get('human', 0)} / {vin.get('cav', 0)}"),
        ("vehicles out (human/cav)", f"{vout.get('human', 0)} / {vout.get('cav', 0)}"),
        ("messages (obs)", s["messages"]["obs"]),
        (
            "control accepted / rejected",
            f"{s['control']['accepted']} / "
            + (", ".join(f"{k} {v}" for k, v in s["control"]["rejected"].items()) or "0"),
        ),
        ("collisions", s.get("collisions", 0)),
        ("teleports", s.get("teleports", 0)),
        ("flow", _flow_row(s.get("flow") or {})),
        ("wall time", f"{s['wall_s']:.2f} s"),
    ]
    for k, v in rows:
        t.add_row(k, str(v))
    console.print(t)
