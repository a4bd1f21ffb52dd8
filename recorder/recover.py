"""``hqm recover FILE.mcap [--out NEW.mcap]``: a complete, indexed copy of a recording cut
short (the recorder was killed, the disk filled up, a copy was truncated), in the spirit of
``mcap recover``.

Every record the crash-tolerant scan can read (:func:`hqm_twin.recorder.mcap_format.recover`)
is copied: schemas, channels, metadata, attachments, and every message of every complete chunk
with its times and sequence, verbatim. The copy gets a summary, indexes and a footer, so
third-party readers (the mcap CLI and libraries, Foxglove, ``rerun mcap``) that refuse a file
without a summary read it; a ``hqm.recover`` metadata record says where it came from and what
was lost. The input is never modified; the output defaults to ``<stem>.recovered.mcap`` beside
it, is written under a temporary name, and an existing one is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hqm_twin.recorder.mcap_format import FormatError, RecoverResult, recover
from hqm_twin.twin.errors import HqmError, UsageError
from hqm_twin.twin.outputs import check_output, replacing_file


class RecoverError(HqmError):
    """A file that holds nothing recoverable (not even an MCAP header)."""


def default_out(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered.mcap")


def recover_file(
    src: str | os.PathLike[str], out: str | os.PathLike[str], *, force: bool = False
) -> RecoverResult:
    """Write the complete copy of ``src`` to ``out``; what was recovered."""
    src, out = Path(src), Path(out)
    if not src.is_file():
        raise UsageError(f"{src}: no such file")
    check_output(out, inputs=[src], force=force)
    try:
        with open(src, "rb") as f, replacing_file(out) as tmp, open(tmp, "wb") as g:
            size = os.fstat(f.fileno()).st_size
            return recover(f, size, g, {"source": str(src)})
    except FormatError as e:
        raise RecoverError(f"{src}: nothing to recover: {e}") from None
    except OSError as e:
        raise RecoverError(f"{src}: {e.strerror or e}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="the recording to recover (not changed)")
    parser.add_argument(
        "--out",
        "-o",
        default=None,
        metavar="NEW.mcap",
        help="the complete copy (default: FILE.recovered.mcap beside it)",
    )
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def main(args: argparse.Namespace) -> int:
    src = Path(args.file)
    out = Path(args.out) if args.out else default_out(src)
    r = recover_file(src, out, force=args.force)
    if r.complete_before and not r.reason:
        state = "the input was complete; re-indexed copy"
    else:
        state = f"{r.bytes_lost:,} bytes at the end unreadable ({r.reason or 'no footer'})"
    print(
        f"recovered {r.messages:,} messages in {r.chunks} chunks on {r.channels} channels, "
        f"{r.metadata} metadata records, {r.attachments} attachments -> {out}; {state}"
    )
    return 0
