"""The one command on top: ``hqm <verb>``. Wires the roles together; holds no logic.

Each verb lives in its own module with ``add_arguments(parser)`` and ``main(args) -> int``
(rosbag2's shape): ``main`` turns arguments into an options object and calls the library.
Verb modules are imported by name (``importlib``) when their verb runs, so ``hqm --help``
stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from hqm_twin import __version__
from hqm_twin.twin.errors import HqmError

VERBS: dict[str, tuple[str, str]] = {
    "run": ("hqm_twin.run", "the main job: publisher + twin + recorder (+ viewer) on zenoh"),
    "publish": (
        "hqm_twin.publishers.verb",
        "run the SUMO testbed (or a synthetic corridor) and publish obs",
    ),
    "twin": (
        "hqm_twin.twin_verb",
        "subscribe to obs, train the HQM online, publish pred/params/policy",
    ),
    "record": ("hqm_twin.recorder.verb", "record every hqm/** sample to MCAP"),
    "replay": ("hqm_twin.replay.verb", "verify, re-run or re-publish a recording"),
    "view": ("hqm_twin.viewer.view", "show a recording or a live bus in rerun"),
    "info": ("hqm_twin.replay.info", "what a recording holds: time range, channels, metadata"),
    "recover": (
        "hqm_twin.recorder.recover",
        "write a complete, indexed copy of a recording cut short (like mcap recover)",
    ),
    "sweep": ("hqm_twin.sweep", "headway sweep in SUMO: average delay against Delta"),
    "report": ("hqm_twin.report", "reproduce the paper: errors, theta, sweep, figures"),
    "router": ("hqm_twin.router", "a zenoh router for runs across machines"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hqm",
        description="hqm-twin: streaming digital twin of a mixed-autonomy highway bottleneck",
    )
    p.add_argument("--version", action="version", version=f"hqm {__version__}")
    sub = p.add_subparsers(dest="verb", metavar="VERB")
    for verb, (_mod, help_) in VERBS.items():
        sub.add_parser(verb, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one verb. The one place that turns an error into a line and an exit status:
    an :class:`HqmError` prints ``hqm VERB: message`` on stderr and exits with its
    ``exit_status`` (2 usage, 1 failure); argparse exits 2 on a bad flag; a closed pipe
    (``| head``) ends quietly; Ctrl-C exits 130."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = build_parser()
    if argv and argv[0] == "--version":
        print(f"hqm {__version__}")
        return 0
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in VERBS:
        if argv and argv[0] not in ("-h", "--help"):
            top.print_usage(sys.stderr)
            print(f"hqm: unknown verb {argv[0]!r}; verbs: {', '.join(VERBS)}", file=sys.stderr)
            return 2
        top.print_help()
        return 0
    verb = argv[0]
    mod_name, help_ = VERBS[verb]
    mod = importlib.import_module(mod_name)
    parser = argparse.ArgumentParser(prog=f"hqm {verb}", description=help_)
    mod.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        status = int(mod.main(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return status
    except HqmError as e:
        print(f"hqm {verb}: {' '.join(str(e).split())}", file=sys.stderr)  # one line
        return e.exit_status
    except BrokenPipeError:
        # the reader went away (`hqm replay --info | head`): no traceback, and no second
        # error when Python flushes stdout at exit
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by it
    except KeyboardInterrupt:
        print(f"hqm {verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
