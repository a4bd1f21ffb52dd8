"""``hqm twin``: the live twin service (hqm_twin.bus.twin_service) plus ``--resume FILE.mcap``,
which needs the recording reader and so lives in the application layer."""

from __future__ import annotations

import argparse
from pathlib import Path

from hqm_twin.bus import twin_service
from hqm_twin.replay.resume import BusCatchup, Catchup
from hqm_twin.twin.errors import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    twin_service.add_arguments(parser)
    parser.add_argument(
        "--resume",
        metavar="FILE.mcap",
        default=None,
        help="continue every section from its latest snapshot in this recording (the one a "
        "running hqm record writes), re-reading the obs after it",
    )
    parser.add_argument(
        "--resume-bus",
        action="store_true",
        help="the same from the bus: the running hqm record answers with each section's "
        "latest snapshot and what it recorded after it",
    )


def main(args: argparse.Namespace) -> int:
    catch_up: Catchup | None = None
    if args.resume is not None and args.resume_bus:
        raise UsageError("give --resume FILE.mcap or --resume-bus, not both")
    if getattr(args, "shard", False) and (args.resume is not None or args.resume_bus):
        raise UsageError("--shard takes its sections over from the other twins: no --resume")
    if args.resume_bus:
        catch_up = BusCatchup()
    if args.resume is not None:
        if not Path(args.resume).is_file():
            raise UsageError(f"--resume: no such file {args.resume}")
        catch_up = Catchup(args.resume)
        catch_up.check(twin_service.config_from_args(args))  # refuse before going on the bus
    return twin_service.main(args, catch_up)
