"""What one section of the twin holds in memory, and its RSS per section as it runs.

    .venv/bin/python benchmarks/bench_section_mem.py --n 200 --steps 600
    .venv/bin/python benchmarks/bench_section_mem.py --n 200 --steps 600 --tracemalloc

A TwinCore in this process, N synthetic sections (those of ``bench_twin.py sections``) fed
step by step at full speed, with 60-s snapshots (the twin's default) whose latest bytes are
held per section as the live twin holds them (``TwinService._latest_state``). Reported:

- the RSS above the core's own before the first section's obs (the compiled kernels warmed
  on one section first, so their code is not counted) per section, every ``--every`` steps;
- a table of the pieces one section holds after the last step: each array (allocated, and
  the bytes written so far: numpy's zeros are calloc'ed, so the pages of a ring come into
  the RSS as the ring fills), the decision's θ window (Python objects), the held snapshot's
  bytes, in kB per section (averaged over the sections);
- with ``--tracemalloc``: the top allocation sites between the first step and the last,
  per section (what Python allocated; the arrays' untouched pages are not in it).
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of


def rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


class _Mallinfo2(ctypes.Structure):
    _fields_ = [
        (f, ctypes.c_size_t)
        for f in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def malloc_kb() -> tuple[float, float, float]:
    """glibc's mallinfo2 over all arenas: (in use, free in the heaps, mmapped) in kB; the
    free part is what fragmentation holds (malloc_trim gives its whole pages back)."""
    try:
        f = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return (-1.0, -1.0, -1.0)
    f.restype = _Mallinfo2
    m = f()
    return (m.uordblks / 1024, m.fordblks / 1024, m.hblkhd / 1024)


def _deep_py(obj: object, seen: set[int]) -> int:
    """Bytes of a Python container and what it holds (no numpy buffers), counted once."""
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    n = sys.getsizeof(obj)
    if isinstance(obj, dict):
        n += sum(_deep_py(k, seen) + _deep_py(v, seen) for k, v in obj.items())
    elif isinstance(obj, (list, tuple, set, frozenset)) or type(obj).__name__ == "deque":
        n += sum(_deep_py(x, seen) for x in obj)  # type: ignore[union-attr]
    return n


def _arrays(prefix: str, obj: object, out: dict[str, np.ndarray], depth: int = 0) -> None:
    """Every ndarray reachable from ``obj``'s attributes (dataclasses, lists, tuples)."""
    if depth > 4:
        return
    if isinstance(obj, np.ndarray):
        out[prefix] = obj
        return
    if isinstance(obj, (list, tuple)):
        for i, x in enumerate(obj):
            _arrays(f"{prefix}[{i}]", x, out, depth + 1)
        return
    d = getattr(obj, "__dict__", None)
    if d is None and hasattr(obj, "__slots__"):
        d = {k: getattr(obj, k) for k in obj.__slots__ if hasattr(obj, k)}  # type: ignore[attr-defined]
    if not d:
        return
    for k, v in d.items():
        _arrays(f"{prefix}.{k}", v, out, depth + 1)


def _written(a: np.ndarray) -> int:
    """Bytes of the array's buffer that hold anything but zeros, rounded up to 4-kB pages
    (an estimate of the pages a calloc'ed array has touched; zeros written are missed)."""
    base = a if a.base is None else a.base
    if not isinstance(base, np.ndarray) or base.nbytes < 4096:
        return a.nbytes
    raw = np.frombuffer(base.tobytes(), np.uint8)
    pages = raw[: raw.size // 4096 * 4096].reshape(-1, 4096)
    return int(pages.any(axis=1).sum()) * 4096 + raw.size % 4096


_PAGE = 4096
_libc = None


def _resident(a: np.ndarray) -> int:
    """Bytes of the array's buffer in resident pages (mincore(2)): what of it the RSS holds,
    written or not (a calloc that reuses freed heap memory zeroes it, and so touches it)."""
    global _libc
    base = a if a.base is None else a.base
    if not isinstance(base, np.ndarray) or base.nbytes < _PAGE:
        return a.nbytes
    if _libc is None:
        _libc = ctypes.CDLL("libc.so.6", use_errno=True)
    addr = base.ctypes.data
    start = addr // _PAGE * _PAGE
    end = addr + base.nbytes
    npages = (end - start + _PAGE - 1) // _PAGE
    vec = (ctypes.c_ubyte * npages)()
    if _libc.mincore(ctypes.c_void_p(start), ctypes.c_size_t(end - start), vec) != 0:
        return -1
    res = np.frombuffer(vec, np.uint8) & 1
    # the first and last pages only count for the part of them the array holds
    b = res.astype(np.float64) * _PAGE
    b[0] *= (min(end, start + _PAGE) - addr) / _PAGE
    if npages > 1:
        b[-1] *= (end - (start + (npages - 1) * _PAGE)) / _PAGE
    return int(b.sum())


def table(core: TwinCore, held: dict[str, bytes]) -> list[tuple[str, float, float, float]]:
    """(piece, kB allocated, kB written, kB resident) per section, averaged over them."""
    rows: dict[str, list[float]] = {}
    n = len(core.sections)
    seen_bufs: set[int] = set()
    for st in core.sections.values():
        arrs: dict[str, np.ndarray] = {}
        _arrays("trainer", st.trainer, arrs)
        for name, a in arrs.items():
            # the ring's columns are views of its rows: count a buffer once
            base = a if a.base is None else a.base
            if id(base) in seen_bufs:
                continue
            seen_bufs.add(id(base))
            key = _group(name)
            r = rows.setdefault(key, [0.0, 0.0, 0.0])
            nb = base.nbytes if isinstance(base, np.ndarray) else a.nbytes
            r[0] += nb / 1024
            # resident first: _written reads the whole buffer, which maps every untouched
            # page (to the kernel's zero page: not in the RSS, but "resident" to mincore)
            r[2] += _resident(a) / 1024
            r[1] += _written(a) / 1024
        key = "decision theta window (its entries and extremes' deques)"
        r = rows.setdefault(key, [0.0, 0.0, 0.0])
        seen: set[int] = set()
        w = st.theta_hist
        b = sum(_deep_py(getattr(w, q), seen) for q in w.__slots__ if not q.startswith("_h"))
        if hasattr(w, "hist"):  # the deque of tuples (before the arrays)
            b += _deep_py(w.hist, seen)
        r[0] += b / 1024
        r[1] += b / 1024
        r[2] += b / 1024
    r = rows.setdefault("held snapshot (latest state bytes)", [0.0, 0.0, 0.0])
    for v in held.values():
        r[0] += len(v) / 1024
        r[1] += len(v) / 1024
        r[2] += len(v) / 1024
    return sorted(((k, a / n, w / n, m / n) for k, (a, w, m) in rows.items()), key=lambda x: -x[1])


def _group(name: str) -> str:
    """trainer.fc_state.hs[1].Z -> forecast hs[*].Z (each horizon's summed)."""
    import re

    name = re.sub(r"\[\d+\]", "[*]", name)
    return name.replace("trainer.fc_state.", "forecast ").replace("trainer.", "trainer ")


def run(n: int, steps: int, every: int, trace: bool, snapshot_s: float, thread: bool) -> dict:
    """``thread``: in a thread of its own, as ``hqm twin``'s loop runs (bus/twin_service.py):
    glibc gives a second thread an arena of its own (64-MB heaps grown in place), whose fresh
    pages a calloc does not touch, where the main thread's heap reuses (and zeroes) freed
    memory: which pages are resident differs."""
    if not thread:
        return _run(n, steps, every, trace, snapshot_s)
    out: list[dict] = []
    th = threading.Thread(
        target=lambda: out.append(_run(n, steps, every, trace, snapshot_s)), name="hqm-twin"
    )
    th.start()
    th.join()
    return out[0]


def _run(n: int, steps: int, every: int, trace: bool, snapshot_s: float) -> dict:
    corridor = make_corridor(n + 1, steps, seed=11)
    core = TwinCore(TwinConfig(snapshot_s=snapshot_s))
    held: dict[str, bytes] = {}

    def feed(samples: Iterable[tuple[str, bytes]]) -> None:
        for key, payload in core.handle_batch(samples):
            if key.endswith("/state"):
                held[key] = payload

    # warm the compiled kernels (and numba's caches) on a section that is not counted
    warm = corridor[-1]
    feed((key_of(warm.name, "obs"), warm.obs(t, "mem").encode()) for t in range(120))
    del core.sections[warm.name]
    held.clear()
    gc.collect()
    base = rss_kb()
    m0 = malloc_kb()
    series: list[tuple[int, float]] = []
    heap: list[tuple[int, float, float, float]] = []  # (step, in use, free, mmapped) kB/section
    snap0 = None
    t0 = time.perf_counter()
    for t in range(steps):
        feed((key_of(s.name, "obs"), s.obs(t, "mem").encode()) for s in corridor[:n])
        if t == 0 and trace:
            gc.collect()
            tracemalloc.start(1)
            snap0 = tracemalloc.take_snapshot()
        if (t + 1) % every == 0 or t + 1 == steps:
            series.append((t + 1, (rss_kb() - base) / n))
            m = malloc_kb()
            heap.append((t + 1, *((x - x0) / n for x, x0 in zip(m, m0, strict=True))))
    wall = time.perf_counter() - t0
    gc.collect()
    trimmed = None
    try:  # what of it is memory freed but kept by the C allocator (glibc's malloc_trim)
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        trimmed = (rss_kb() - base) / n
    except (OSError, AttributeError):
        pass
    out = {"n": n, "steps": steps, "base_mb": base / 1024, "series": series, "wall_s": wall}
    out["trimmed"] = trimmed
    out["heap"] = heap
    out["table"] = table(core, held)
    if trace and snap0 is not None:
        gc.collect()
        snap1 = tracemalloc.take_snapshot()
        stats = snap1.compare_to(snap0, "lineno")
        out["trace"] = [
            (s.size_diff / n / 1024, s.count_diff / n, s.traceback.format()[-2:])
            for s in stats[:12]
        ]
        tracemalloc.stop()
    return out


def _tree_of(rev: str, into: Path) -> Path:
    """REV's tree under ``into``, importable as hqm_twin (pyproject's folder mapping: app/ is
    the package, the other folders its subpackages) from ``into``/pkg on PYTHONPATH."""
    root = Path(__file__).resolve().parent.parent
    src = into / "src"
    src.mkdir()
    arch = subprocess.run(["git", "-C", str(root), "archive", rev], check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(src)], input=arch.stdout, check=True)
    for sub in ("twin", "bus", "publishers", "recorder", "replay", "viewer"):
        (src / "app" / sub).symlink_to(src / sub)
    (into / "pkg").mkdir()
    (into / "pkg" / "hqm_twin").symlink_to(src / "app")
    return into / "pkg"


def ab(a: argparse.Namespace) -> int:
    """The same measurement in two fresh interpreters: REV's code, then this tree's."""
    tmp = Path(tempfile.mkdtemp(prefix="hqm-mem-ab-"))
    try:
        pkg = _tree_of(a.before, tmp)
        args = ["--n", str(a.n), "--steps", str(a.steps), "--every", str(a.every)]
        args += ["--snapshot-s", repr(a.snapshot_s)]
        args += ["--thread"] if a.thread else []
        res = {}
        for name, env in (
            (a.before, dict(os.environ, PYTHONPATH=str(pkg))),
            ("this tree", dict(os.environ)),
        ):
            out = tmp / f"{len(res)}.json"
            subprocess.run(
                [sys.executable, __file__, *args, "--json", str(out)], env=env, check=True
            )
            res[name] = json.loads(out.read_text())
        print(
            f"{a.n} sections x {a.steps} steps in process, RSS above the warmed core per section:"
        )
        for name, r in res.items():
            print(
                f"  {name:>10s}: " + ", ".join(f"{t}: {v:.0f}" for t, v in r["series"]) + " kB"
                f"  (after malloc_trim {r['trimmed']:.0f} kB)"
            )
        (_b, rb), (_, ra) = res.items()
        d = ra["series"][-1][1] - rb["series"][-1][1]
        print(f"  difference at step {a.steps}: {d:+.1f} kB per section")
        for name, r in res.items():
            print(
                f"  {name}: " + "; ".join(f"{k} {m:.1f}" for k, _, _, m in r["table"] if m >= 0.5)
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--every", type=int, default=60)
    p.add_argument("--snapshot-s", type=float, default=60.0)
    p.add_argument("--tracemalloc", action="store_true")
    p.add_argument(
        "--thread", action="store_true", help="run the core in a thread, as hqm twin does"
    )
    p.add_argument(
        "--before",
        default=None,
        metavar="REV",
        help="also run this measurement on the code of git revision REV (a copy of its tree, "
        "imported first), before this tree's, and print both",
    )
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)  # (the A/B's children)
    a = p.parse_args()
    if a.before:
        return ab(a)
    r = run(a.n, a.steps, a.every, a.tracemalloc, a.snapshot_s, a.thread)
    if a.json:
        Path(a.json).write_text(json.dumps(r))
        return 0
    print(
        f"{a.n} sections x {a.steps} steps in process ({r['wall_s']:.0f} s), "
        f"RSS before the first obs {r['base_mb']:.0f} MB"
    )
    print(
        "RSS above it per section [kB] at step:", ", ".join(f"{t}: {v:.0f}" for t, v in r["series"])
    )
    if r["trimmed"] is not None:
        print(f"  after gc + malloc_trim(0): {r['trimmed']:.0f} kB per section")
    print(
        "malloc in use / free in its heaps / mmapped above the start, kB per section, at step:",
        ", ".join(f"{t}: {u:.0f}/{f:.0f}/{mm:.0f}" for t, u, f, mm in r["heap"]),
    )
    print(f"{'piece (per section)':58s} {'alloc kB':>9s} {'written kB':>10s} {'resident kB':>11s}")
    tot_a = tot_w = tot_m = 0.0
    for k, al, w, m in r["table"]:
        if al < 0.05:
            continue
        print(f"{k:58s} {al:9.1f} {w:10.1f} {m:11.1f}")
        tot_a += al
        tot_w += w
        tot_m += m
    print(f"{'total':58s} {tot_a:9.1f} {tot_w:10.1f} {tot_m:11.1f}")
    for kb, cnt, tb in r.get("trace", []):
        print(
            f"  tracemalloc {kb:+8.2f} kB {cnt:+8.1f} blocks per section:",
            " | ".join(x.strip() for x in tb),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
