"""Writing outputs without losing or mixing data: the rules every verb follows.

- :func:`check_output` refuses an output that is one of the verb's inputs, and one that
  exists unless ``--force`` was given (an empty folder counts as free).
- :func:`replacing_file` and :func:`replacing_dir` hand out a temporary name beside the
  output and rename it into place only when the block ends without an exception, so a verb
  that fails leaves what was there before, untouched (a new run folder is written in place,
  and removed again if the run fails).

Standard library only (it sits in the core so that every adapter may use it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from hqm_twin.twin.errors import UsageError


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """True when ``a`` and ``b`` name the same file (links and ``..`` included)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def check_output(
    out: str | os.PathLike[str],
    *,
    inputs: Iterable[str | os.PathLike[str]] = (),
    force: bool = False,
    flag: str = "--out",
    also: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """``out`` if a verb may write it; else a :class:`UsageError` naming the flag.

    ``also``: further files the verb writes beside ``out`` (a summary), checked the same way.
    """
    p = Path(out)
    for i in inputs:
        if same_file(p, i):
            raise UsageError(f"{flag} {p}: is the input {i}; write to another file")
    if not force:
        for q in (p, *map(Path, also)):
            if q.is_dir():
                if any(q.iterdir()):
                    raise UsageError(
                        f"{flag} {p}: {q} exists and is not empty (use --force to replace)"
                    )
            elif q.exists() or q.is_symlink():
                raise UsageError(f"{flag} {p}: {q} exists (use --force to overwrite)")
    return p


def partial_name(path: Path) -> Path:
    """A fresh hidden name beside ``path`` for its in-progress version."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)  # mkstemp makes it 0600; the output gets what a plain open() gives
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)
    return Path(name)


@contextlib.contextmanager
def replacing_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it becomes ``path`` (atomically)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_name(p)
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    os.replace(tmp, p)


@contextlib.contextmanager
def replacing_dir(path: str | os.PathLike[str], *, stale: Iterable[str] = ()) -> Iterator[Path]:
    """The folder to write a run into, such that a failure never costs what was there.

    A new or empty ``path`` is written in place (so a run killed with ``kill -9`` leaves its
    recording where the user looks for it); if the block raises, what it wrote is removed.
    A ``path`` that holds files (``--force``) gets an empty hidden folder beside it instead;
    on success its files move into ``path`` and those named in ``stale`` that this run did
    not write are removed, so an old run's outputs never sit beside a new run's (other files
    are left alone); on failure the hidden folder is removed and ``path`` is as it was."""
    p = Path(path).absolute()
    if not p.exists() or (p.is_dir() and not any(p.iterdir())):
        created = not p.exists()
        p.mkdir(parents=True, exist_ok=True)
        try:
            yield p
        except BaseException:
            if created:
                shutil.rmtree(p, ignore_errors=True)
            else:
                for q in p.iterdir():
                    if q.is_dir() and not q.is_symlink():
                        shutil.rmtree(q, ignore_errors=True)
                    else:
                        q.unlink(missing_ok=True)
            raise
        return
    tmp = Path(tempfile.mkdtemp(prefix=f".{p.name}.", suffix=".partial", dir=p.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    written = {q.name for q in tmp.iterdir()}
    for name in stale:
        old = p / name
        if name not in written and (old.is_file() or old.is_symlink()):
            old.unlink()
    for q in tmp.iterdir():
        dest = p / q.name
        if dest.is_dir() and not dest.is_symlink():
            shutil.rmtree(dest)
        os.replace(q, dest)
    tmp.rmdir()
