"""``hqm router``: a zenoh router for runs across machines (there is no ``zenohd`` here).

A zenoh session in router mode, listening on ``tcp/127.0.0.1:7447`` unless
``--listen``/``--connect``/``--zenoh-config`` say otherwise. Clients (``--mode client
--connect tcp/HOST:PORT``) and peers meet through it. It prints its id and endpoints, then
runs until SIGINT or SIGTERM and ends with a one-line summary.
"""

from __future__ import annotations

import argparse
import re
import signal
import threading
import time
from typing import Any

from hqm_twin.bus.session import (
    DEFAULT_ENDPOINT,
    BusError,
    BusOptions,
    add_zenoh_args,
    open_session,
    port_free,
)
from hqm_twin.twin.errors import UsageError

PROG = "hqm router"
_TCP = re.compile(r"^(tcp|udp)/(\d+\.\d+\.\d+\.\d+):(\d+)$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_args(parser)


def router_options(args: argparse.Namespace) -> BusOptions:
    if args.mode not in (None, "router"):
        raise UsageError(f"--mode {args.mode}: a router runs in router mode")
    listen = tuple(args.listen or ())
    if not listen and not args.zenoh_config:
        listen = (DEFAULT_ENDPOINT,)
    return BusOptions("router", tuple(args.connect or ()), listen, args.zenoh_config)


def _busy(listen: tuple[str, ...]) -> str | None:

    for ep in listen:
        m = _TCP.match(ep)
        if (
            m
            and m.group(1) == "tcp"
            and int(m.group(3))
            and not port_free(m.group(2), int(m.group(3)))
        ):
            return ep
    return None


def main(args: argparse.Namespace) -> int:
    opts = router_options(args)
    busy = _busy(opts.listen)
    if busy:
        raise BusError(f"cannot listen on {busy}: the port is in use")
    stop = threading.Event()
    got: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        got.append(signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.monotonic()
    try:
        session = open_session(opts)
        try:
            zid = session.info.zid()
            where = ", ".join(opts.listen) or "(from the zenoh config)"
            print(f"{PROG}: zid {zid} listening on {where}", flush=True)
            if opts.connect:
                print(f"{PROG}: connecting to {', '.join(opts.connect)}", flush=True)
            while not stop.wait(1.0):
                pass
            links = len(session.info.transports())
        finally:
            session.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print(
        f"{PROG}: stopped by {got[0] if got else 'exit'} after {time.monotonic() - t0:.1f} s "
        f"({links} sessions connected at the end)",
        flush=True,
    )
    return 0
