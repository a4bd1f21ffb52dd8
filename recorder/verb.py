"""``hqm record --out FILE.mcap``: record every ``hqm/**`` sample until stopped.

SIGINT and SIGTERM (and ``--for S`` wall seconds) end the recording properly: the last chunk, the
indexes, the summary and the footer are written, then a summary table is printed. A
``kill -9`` loses at most the last ~``--flush-interval`` seconds (see recorder/writer.py).

Its job is to record everything, so it exits 1 when it lost anything: samples dropped at its
full inbox (``--inbox``, ``overflow``), samples on keys beyond the channel limit (``refused``),
samples it could not write (a write error, ``unwritten``); the summary says how many.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hqm_twin.bus.session import (
    BusOptions,
    add_wall_duration_args,
    add_zenoh_args,
    describe,
    key_expr,
    open_session,
    options_from_args,
)
from hqm_twin.recorder.mcap_format import count_messages
from hqm_twin.recorder.service import INBOX_CAPACITY, Recorder
from hqm_twin.twin.errors import UsageError
from hqm_twin.twin.outputs import partial_name

PROG = "hqm record"


@dataclass(frozen=True)
class RecordOptions:
    out: Path
    key_expr: str
    duration_s: float | None
    run_meta: dict[str, str]
    attachments: list[tuple[str, bytes]]
    bus: BusOptions
    flush_interval_s: float
    summary_json: Path | None
    quiet: bool
    sim_publish_time: bool = False
    inbox: int = INBOX_CAPACITY


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="FILE.mcap", help="recording to write")
    parser.add_argument("--key", default="hqm/**", metavar="KEYEXPR", help="what to record")
    parser.add_argument("--key-expr", dest="key", help=argparse.SUPPRESS)
    add_wall_duration_args(parser, "recording")
    parser.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="add to the hqm.run metadata record (repeatable)",
    )
    parser.add_argument(
        "--attach", action="append", default=[], metavar="FILE", help="attach a file (repeatable)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="close a chunk at least this often; bounds what kill -9 loses (default 1 s)",
    )
    parser.add_argument(
        "--summary-json", default=None, metavar="FILE", help="also write the summary as JSON"
    )
    parser.add_argument(
        "--publish-time",
        choices=["bus", "sim"],
        default="bus",
        help="each message's MCAP publish_time: zenoh's timestamp (bus, default) or its "
        "simulated time t*dt_s from the start (sim: MCAP tools then show the simulated timeline)",
    )
    parser.add_argument(
        "--inbox",
        type=int,
        default=INBOX_CAPACITY,
        metavar="N",
        help="samples queued for writing; beyond, dropped, counted and the exit status is 1 "
        f"(default {INBOX_CAPACITY})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    add_zenoh_args(parser)


def options(args: argparse.Namespace) -> RecordOptions:
    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory")
    if out.exists() and not args.force:
        raise UsageError(f"--out {out}: exists (use --force to overwrite)")
    if not out.parent.exists():
        raise UsageError(f"--out {out}: directory {out.parent} does not exist")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--for must be positive, got {args.duration}")
    if not args.flush_interval > 0:
        raise UsageError(f"--flush-interval must be positive, got {args.flush_interval}")
    key_expr(args.key, "--key")
    if not 1 <= args.inbox <= 1 << 24:
        raise UsageError(f"--inbox: expected 1..{1 << 24}, got {args.inbox}")
    meta: dict[str, str] = {}
    for item in args.meta:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--meta {item!r}: expected KEY=VALUE")
        meta[key.strip()] = value
    attachments: list[tuple[str, bytes]] = []
    for name in args.attach:
        p = Path(name)
        try:
            attachments.append((p.name, p.read_bytes()))
        except OSError as e:
            raise UsageError(f"--attach {name}: {e.strerror or e}") from None
    return RecordOptions(
        out=out,
        key_expr=args.key,
        duration_s=args.duration,
        run_meta=meta,
        attachments=attachments,
        bus=options_from_args(args),
        flush_interval_s=args.flush_interval,
        summary_json=Path(args.summary_json) if args.summary_json else None,
        quiet=args.quiet,
        sim_publish_time=args.publish_time == "sim",
        inbox=args.inbox,
    )


def main(args: argparse.Namespace) -> int:
    return record(options(args))


def record(opts: RecordOptions) -> int:
    """Run one recording to the end; 0 on success."""
    from rich.console import Console
    from rich.logging import RichHandler

    err = Console(stderr=True)
    out = Console() if sys.stdout.isatty() else Console(width=120)  # a log keeps all columns
    handler = RichHandler(console=err, show_time=False, show_path=False, markup=False)
    logging.getLogger("hqm").addHandler(handler)
    logging.getLogger("hqm").setLevel(logging.INFO)

    stop = threading.Event()
    reason = ["duration"]

    def on_signal(signum: int, _frame: Any) -> None:
        reason[0] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    # --force over an existing recording: write beside it and replace it only at the end, so
    # a recording that fails (or is killed) leaves the old file as it was
    path = partial_name(opts.out) if opts.out.exists() else opts.out
    try:
        session = open_session(opts.bus)
        try:
            run_meta = {"key_expr": opts.key_expr, **opts.run_meta}
            if opts.duration_s is not None:
                run_meta.setdefault("duration", f"{opts.duration_s:g}")
            rec = Recorder(
                session,
                path,
                key_expr=opts.key_expr,
                metadata={"hqm.run": run_meta},
                attachments=opts.attachments,
                flush_interval_s=opts.flush_interval_s,
                sim_publish_time=opts.sim_publish_time,
                inbox=opts.inbox,
            )
            rec.start()
            err.print(
                f"{PROG}: recording {opts.key_expr} -> {opts.out} ({describe(opts.bus)})",
                highlight=False,
                soft_wrap=True,
            )
            _wait(rec, opts, stop, err)
            # a second signal must not interrupt the close: the file would lose its footer
            for s in old:
                signal.signal(s, signal.SIG_IGN)
            summary = rec.stop()
        finally:
            session.close()
        if path != opts.out:
            if summary.get("error"):
                print(f"{PROG}: {opts.out} left as it was; written: {path}", file=sys.stderr)
            else:
                os.replace(path, opts.out)
                summary["path"] = str(opts.out)
    except BaseException:
        if path != opts.out:
            path.unlink(missing_ok=True)
        raise
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        logging.getLogger("hqm").removeHandler(handler)
    summary["stopped_by"] = (
        "error"
        if summary.get("error")
        and not summary.get("refused")
        and not summary.get("overflow")
        and reason[0] == "duration"
        else reason[0]
    )
    if summary.get("error"):
        summary["messages_in_file"] = _readable_count(
            Path(summary["path"]), summary["messages_in_file"]
        )
    _print_summary(out, summary)
    if opts.summary_json is not None:
        opts.summary_json.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    if summary.get("error"):
        print(f"{PROG}: {summary['error']}", file=sys.stderr)
        return 1
    return 0


def _wait(rec: Any, opts: RecordOptions, stop: threading.Event, err: Any) -> None:
    from rich.live import Live
    from rich.text import Text

    t0 = time.monotonic()
    deadline = None if opts.duration_s is None else t0 + opts.duration_s

    history: deque[tuple[float, int]] = deque(maxlen=5)  # ~1 s of (time, count) at 4 Hz

    def line() -> Text:
        counts = rec.counts()
        n = sum(counts.values())
        now = time.monotonic()
        history.append((now, n))
        t_old, n_old = history[0]
        rate = (n - n_old) / (now - t_old) if now > t_old else 0.0
        keys = f"{len(counts)} key" + ("" if len(counts) == 1 else "s")
        return Text(
            f"recording {opts.out.name}: {n:,} messages on {keys}, "
            f"{now - t0:,.1f} s, {rate:,.0f} msg/s now"
        )

    live = None
    if not opts.quiet and err.is_terminal:
        live = Live(line(), console=err, refresh_per_second=4, transient=True)
        live.start()
    try:
        while not stop.is_set():
            timeout = 0.25
            if deadline is not None:
                timeout = min(timeout, deadline - time.monotonic())
                if timeout <= 0:
                    break
            stop.wait(timeout)
            if rec.error:
                break
            if live is not None:
                live.update(line())
    finally:
        if live is not None:
            live.stop()


def _readable_count(path: Path, lower_bound: int) -> int:
    """After a write error, what a reader actually recovers (a chunk may have made it)."""
    n = count_messages(path)
    return lower_bound if n is None else n


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    return str(n)  # pragma: no cover


def _print_summary(console: Any, summary: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"hqm record: {Path(summary['path']).name}", title_justify="left")
    cols = ("messages", "bytes", "gaps", "missing", "duplicates", "reorders", "restarts")
    heads = ("msgs", "bytes", "gaps", "missing", "dups", "reorders", "restarts")
    width = max([len("total"), *map(len, summary["keys"])])
    table.add_column("key", min_width=min(width, 40), overflow="fold")
    for h in heads:
        table.add_column(h, justify="right", no_wrap=True)
    for key, k in summary["keys"].items():
        table.add_row(key, *(f"{k[c]:,}" for c in cols))
    table.add_row("total", *(f"{summary[c]:,}" for c in cols), style="bold")
    console.print(table)
    wall = summary["wall_s"] or 0.0
    rate = summary["messages"] / wall if wall > 0 else 0.0
    in_file = summary["messages_in_file"]
    if in_file < summary["messages"]:
        console.print(
            f"NOT in the file: {summary['messages'] - in_file} of {summary['messages']} "
            f"messages received ({summary.get('error')})",
            highlight=False,
            soft_wrap=True,
        )
    console.print(
        f"wrote {summary['path']}: {in_file} messages, "
        f"{_fmt_bytes(summary['file_bytes'])} in {summary['chunks']} chunks, "
        f"{wall:.1f} s ({rate:,.0f} msg/s), stopped by {summary['stopped_by']}",
        highlight=False,
        soft_wrap=True,
    )
    if summary.get("overflow"):
        console.print(
            f"DROPPED: {summary['overflow']:,} samples found the recorder's inbox "
            f"({summary['inbox']:,}) full and were not recorded (overflow)",
            highlight=False,
            soft_wrap=True,
        )
    if summary["gaps"] or summary["duplicates"] or summary["reorders"]:
        console.print(
            f"stream problems: {summary['gaps']} gaps ({summary['missing']} missing), "
            f"{summary['duplicates']} duplicates, {summary['reorders']} reorders",
            highlight=False,
        )
