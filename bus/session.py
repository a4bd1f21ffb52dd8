"""Zenoh wiring shared by every verb: flags, config, and the embedded default.

The embedded default (DESIGN.md): peer mode, multicast scouting off, explicit loopback
endpoints. Without flags, the first hqm process on the machine listens on
``tcp/127.0.0.1:7447`` and every later one connects to it (gossip scouting lets the peers
that connect find each other), so ``hqm publish``, ``hqm twin``, ``hqm record`` and
``hqm view --live`` started in four terminals meet with no router and no network.
``--connect/--listen/--mode/--zenoh-config`` override it; a zenoh JSON5 file is how TLS
and access control are configured.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any

from hqm_twin.twin.errors import HqmError, UsageError

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"


@dataclass(frozen=True)
class BusOptions:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["peer", "client", "router"], default=None, help="zenoh mode")
    g.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect"
    )
    g.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on"
    )
    g.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")


def add_wall_duration_args(parser: Any, what: str) -> None:
    """``--for S`` (wall-clock seconds) for the verbs that run until stopped; the old
    ``--duration`` spelling stays as a hidden alias (it means simulated seconds elsewhere)."""
    parser.add_argument(
        "--for",
        dest="duration",
        type=float,
        default=None,
        metavar="S",
        help=f"stop {what} after S wall-clock seconds (default: until Ctrl-C / SIGTERM)",
    )
    parser.add_argument("--duration", dest="duration", type=float, help=argparse.SUPPRESS)


def options_from_args(args: argparse.Namespace, default_mode: str = "peer") -> BusOptions:
    return BusOptions(
        mode=args.mode or default_mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        config_file=args.zenoh_config,
    )


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def resolve(opts: BusOptions) -> BusOptions:
    """Fill in the embedded default when no endpoint was given."""
    if opts.config_file or opts.connect or opts.listen:
        return opts
    if opts.mode == "client":
        return BusOptions(opts.mode, (DEFAULT_ENDPOINT,), (), None, opts.extra)
    if port_free("127.0.0.1", DEFAULT_PORT):
        return BusOptions(opts.mode, (), (DEFAULT_ENDPOINT,), None, opts.extra)
    return BusOptions(opts.mode, (DEFAULT_ENDPOINT,), (), None, opts.extra)


_SECURE = ("tls/", "quic/")


def _file_json(conf: Any, key: str) -> Any:
    """A value of a config as JSON; None if unset or unknown to this zenoh build."""
    import zenoh

    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def make_config(opts: BusOptions) -> Any:
    """The zenoh config for ``opts``: loopback unless told otherwise, also with a file.

    Without a file: the embedded default (:func:`resolve`). With a file (``--zenoh-config``),
    what the file names wins, and what it does not name gets our default, never zenoh's:

    - multicast scouting stays off unless the file sets ``scouting/multicast/enabled``;
    - a file that names no listen endpoints listens on loopback: ``tcp/127.0.0.1:7447`` for a
      router, the embedded default for a peer that names nothing (listen on 7447 or connect to
      it), ``tcp/127.0.0.1:0`` for a peer that only connects; a client listens nowhere;
    - a secure file (its connect endpoints all ``tls/``/``quic/``, or ``transport/link/
      protocols`` without ``tcp``) never gets a plain-TCP listener: it listens on
      ``tls/127.0.0.1:…`` if it has a listen certificate, else nowhere.
    """
    import zenoh

    file_conf = None
    if opts.config_file:
        try:
            file_conf = zenoh.Config.from_file(opts.config_file)
        except (zenoh.ZError, OSError, ValueError) as e:
            raise BusError(f"zenoh config {opts.config_file}: {str(e).split(' at /')[0]}") from None
    if file_conf is None:
        opts = resolve(opts)
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(opts.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        listen = list(opts.listen)
        if not listen and opts.mode != "client":
            # zenoh's default for a peer is to listen on tcp/[::]:0 — every interface. Ours
            # listen on loopback (a random port: gossip tells the other peers where).
            listen = ["tcp/127.0.0.1:0"]
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    else:
        conf = file_conf
        file_mode = _file_json(conf, "mode")
        mode = opts.mode if (opts.mode != "peer" or not file_mode) else file_mode
        if opts.mode != "peer" or not file_mode:
            conf.insert_json5("mode", json.dumps(mode))
        if _file_json(conf, "scouting/multicast/enabled") is None:
            conf.insert_json5("scouting/multicast/enabled", "false")
        file_connect = _file_json(conf, "connect/endpoints")
        file_connect = file_connect if isinstance(file_connect, list) else []
        file_listen = _file_json(conf, "listen/endpoints")
        named_listen = isinstance(file_listen, list)  # unset: zenoh's per-mode default dict
        protocols = _file_json(conf, "transport/link/protocols")
        secure = bool(file_connect) and all(str(e).startswith(_SECURE) for e in file_connect)
        if isinstance(protocols, list) and "tcp" not in protocols:
            secure = True
        cert = _file_json(conf, "transport/link/tls/listen_certificate") or _file_json(
            conf, "transport/link/tls/listen_certificate_base64"
        )
        scheme = "tls" if secure else "tcp"
        connect = list(opts.connect)
        listen = list(opts.listen)
        if not listen and not named_listen and mode != "client":
            if secure and not cert:
                listen = []
            elif mode == "router":
                listen = [f"{scheme}/127.0.0.1:{DEFAULT_PORT}"]
            elif not file_connect and not connect:
                if port_free("127.0.0.1", DEFAULT_PORT):
                    listen = [f"{scheme}/127.0.0.1:{DEFAULT_PORT}"]
                else:
                    connect = [f"{scheme}/127.0.0.1:{DEFAULT_PORT}"]
                    listen = [f"{scheme}/127.0.0.1:0"]
            else:
                listen = [f"{scheme}/127.0.0.1:0"]
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        elif listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if not file_connect and not connect and mode == "client":
            connect = [f"{scheme}/127.0.0.1:{DEFAULT_PORT}"]
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
    for k, v in opts.extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


class BusError(HqmError):
    """Zenoh could not be set up as asked (a port in use, a bad endpoint or config file)."""


_LOG_ON = False


def zenoh_logging() -> None:
    """Zenoh's own warnings and errors on stderr (``RUST_LOG`` overrides the level): a link
    zenoh closes ("Unable to push non droppable network message ... Closing transport") must
    show in our logs. Once per process."""
    global _LOG_ON
    import zenoh

    if not _LOG_ON:
        _LOG_ON = True
        zenoh.init_log_from_env_or("warn")


def open_session(opts: BusOptions) -> Any:
    import zenoh

    zenoh_logging()
    try:
        return zenoh.open(make_config(opts))
    except zenoh.ZError as e:
        raise BusError(
            f"zenoh: cannot open a session ({describe(opts)}): {zenoh_message(e)}"
        ) from None


def zenoh_message(e: BaseException) -> str:
    """A zenoh error as one line for the user: no source location, no line breaks."""
    return " ".join(str(e).split(" at /")[0].split())


def key_expr(text: str, flag: str) -> str:
    """``text`` if zenoh accepts it as a key expression; else a :class:`UsageError` naming
    the flag, the value and the rule it breaks."""
    import zenoh

    try:
        zenoh.KeyExpr(text)
    except zenoh.ZError as e:
        raise UsageError(
            f"{flag} {text!r} is not a zenoh key expression: {zenoh_message(e)} "
            "(example: 'hqm/*/obs')"
        ) from None
    return text


def wait_matching(entity: Any, timeout_s: float, poll_s: float = 0.005) -> bool:
    """Wait (bounded) until a publisher or subscriber has a match on the other side."""
    deadline = time.monotonic() + max(0.0, timeout_s)
    while not entity.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def describe(opts: BusOptions) -> str:
    o = resolve(opts)
    parts = [o.mode]
    if o.listen:
        parts.append("listen " + ",".join(o.listen))
    if o.connect:
        parts.append("connect " + ",".join(o.connect))
    if o.config_file:
        parts.append("config " + o.config_file)
    return "; ".join(parts)


LINGER_S = 0.5


def linger(seconds: float = LINGER_S) -> None:
    """Before a publishing session closes: zenoh has no flush, and closing right after the last
    put drops what is still queued under back-pressure. Give it ``seconds`` to leave."""
    import time

    time.sleep(seconds)


_TRIM: Any = None  # glibc's malloc_trim once looked up (False: there is none)


def release_free_heap() -> bool:
    """Give the whole free pages inside the C allocator's heaps back to the OS (glibc's
    ``malloc_trim(0)``; elsewhere a no-op, False). A twin frees and reallocates its snapshots'
    bytes (a section's latest ``state``, 100-300 kB, replaced every snapshot period and a
    little larger each time until its windows are full); glibc keeps the holes resident, and
    returns only the top of a heap by itself. Trimming touches no live allocation: the same
    bytes, the RSS without the free pages (benchmarks/bench_section_mem.py: ~25 kB per
    section at 10 min; ~1 ms per 200 MB of heap). Returns whether it trimmed."""
    global _TRIM
    if _TRIM is None:
        try:
            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
            _TRIM.argtypes = [ctypes.c_size_t]
            _TRIM.restype = ctypes.c_int
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM is False:
        return False
    _TRIM(0)
    return True


def batch_tx_threads() -> int:
    """Put this process's zenoh transmission threads (``tx-N``) under SCHED_BATCH (Linux;
    elsewhere a no-op): woken by a put, such a thread no longer preempts the thread that put
    (it runs when that one blocks, or at the scheduler's next tick, a few ms at most), so the
    puts of a run go out together in one batch instead of one write and two context switches
    each. On one core, three puts after each ~150 µs step cost ~45 µs of CPU (both threads)
    instead of ~145 in a micro-benchmark; benchmarks/bench_bus.py measures the live twin.
    Policy only: the same CPU share, the same bytes. Threads zenoh starts later are caught by
    the next call (the twin calls it at start and every status interval). Returns how many
    threads it set now."""
    setsched = getattr(os, "sched_setscheduler", None)
    batch = getattr(os, "SCHED_BATCH", None)
    if setsched is None or batch is None:
        return 0
    n = 0
    try:
        tasks = list(os.scandir("/proc/self/task"))
    except OSError:
        return 0
    for t in tasks:
        tid = int(t.name)
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if not f.read().startswith("tx-"):
                    continue
            if os.sched_getscheduler(tid) == batch:
                continue
            setsched(tid, batch, os.sched_param(0))
        except OSError:  # gone, or not allowed: it stays as it was
            continue
        n += 1
    return n
