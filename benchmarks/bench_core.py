"""Core benchmark: online training speed (fast vs exact cost) and memory per section.

    .venv/bin/python benchmarks/bench_core.py                 # 7200 steps, 1000 sections x 600
    .venv/bin/python benchmarks/bench_core.py --steps 1800 --sections 100 --section-steps 300
    .venv/bin/python benchmarks/bench_core.py --skip-exact    # the exact cost grows as t^2

The series is the HQM itself (θ = 31 s, 0.9, 4000 veh/h, 3; Poisson non-CAVs 3000 veh/h and
platoons of 10 CAVs at 1270 veh/h, 1-s steps, noise on m), so a queue builds and clears and the
trainer has something to learn from its start at the paper's nominal θ.

Speed: one section, ``Trainer.update`` per step (and ``TwinCore.handle`` on encoded obs, which
adds decoding, the checks and encoding three messages). Reported: wall and CPU time, the
real-time factor (simulated seconds per second), the mean per-step cost over the first and the
last 10 % of the run and their ratio, and the candidate evaluations per step (the search does
more work while θ still moves, so the per-evaluation cost is shown too).
Targets (one core): fast mode >= 1000x real time; last-10 % / first-10 % per-step cost <= 1.5.

Memory: each part runs in its own child process so that its peak RSS is its own. 1 section
(fast and exact, the whole run, under tracemalloc) and N sections of one TwinCore fed
round-robin (without tracemalloc, which makes every allocation ~5x slower). Sampled at four
points after a full garbage collection: the traced heap, the bytes of the arrays the sections
hold, and the RSS growth, each per section. Flat means under 8 B per section per step between
the first and the last sample (the exact mode's full history costs 96 B/step). RSS grows while
the calloc'ed ring pages are first written (its 2048 slots fill over the first 2048 steps),
which is not an allocation: the held and traced figures are the ones to judge flatness by.
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hqm_twin.twin.core import TwinConfig, TwinCore  # noqa: E402
from hqm_twin.twin.hqm import NOMINAL, PAPER_LEARNED, simulate  # noqa: E402
from hqm_twin.twin.messages import Obs  # noqa: E402
from hqm_twin.twin.trainer import Trainer, TrainerConfig  # noqa: E402

TRUE = PAPER_LEARNED
START = NOMINAL.as_tuple()
L = 10


def series(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    a = rng.poisson(3000 / 3600, n).astype(np.float64)
    b = (rng.random(n) < 1270 / L / 3600).astype(np.int64) * L
    mh, nh = simulate(TRUE, a, b, l=L, rule="work_conserving")
    m = np.maximum(0.0, np.round(mh + rng.normal(0.0, 1.0, n)))
    return a, b, m, nh


def obs_payloads(n: int, section: str, seed: int = 0) -> list[bytes]:
    a, b, m, nn = series(n, seed)
    return [
        Obs(
            run_id="bench",
            section=section,
            seq=i,
            t=i,
            dt_s=1.0,
            a=int(a[i]),
            b=int(b[i]),
            m=int(m[i]),
            n=int(nn[i]),
            l=L,
            v_free_kmh=100.0,
            L_m=860.0,
        ).encode()
        for i in range(n)
    ]


def warm_up() -> None:
    """Compile (or load the cache of) the numba kernels outside the timed part."""
    a, b, m, n = series(50)
    for mode in ("fast", "exact"):
        tr = Trainer(TrainerConfig(mode=mode), np.random.default_rng(0), l=L)
        for i in range(50):
            tr.update(a[i], int(b[i]), m[i], n[i])


# --------------------------------------------------------------------------- speed


def speed(mode: str, objective: str, n: int, via_core: bool) -> dict:
    cfg = TrainerConfig(mode=mode, objective=objective, theta0=START)
    per_step = np.empty(n)
    evals = np.zeros(n)
    total = np.full(n, np.nan)
    a, b, m, nn = series(n)
    if via_core:
        core = TwinCore(TwinConfig(trainer=cfg))
        payloads = obs_payloads(n, "s0")
        c0, w0 = time.process_time(), time.perf_counter()
        for i, p in enumerate(payloads):
            s = time.process_time_ns()
            core.handle("hqm/s0/obs", p)
            per_step[i] = time.process_time_ns() - s
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        theta = core.sections["s0"].trainer.theta
    else:
        tr = Trainer(cfg, np.random.default_rng(1), l=L)
        c0, w0 = time.process_time(), time.perf_counter()
        for i in range(n):
            s = time.process_time_ns()
            r = tr.update(a[i], int(b[i]), m[i], nn[i])
            per_step[i] = time.process_time_ns() - s
            evals[i] = r.evaluations
            total[i] = r.m_hat + r.n_hat
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        theta = tr.theta
    k = max(1, n // 10)
    first, last = per_step[:k].mean() / 1e3, per_step[-k:].mean() / 1e3
    out = {
        "what": f"{'TwinCore' if via_core else 'Trainer'} {mode} {objective}",
        "steps": n,
        "wall_s": wall,
        "cpu_s": cpu,
        "rtf_wall": n / wall,
        "rtf_cpu": n / cpu,
        "first10_us": first,
        "last10_us": last,
        "ratio": last / first,
        "theta": [round(x, 3) for x in theta.as_tuple()],
        "decile_us": [float(x.mean() / 1e3) for x in np.array_split(per_step, 10)],
    }
    if not via_core:
        obs = m + nn
        ok = obs > 0
        out["nowcast_error"] = float(np.mean(np.abs(total - obs)[ok] / obs[ok]))
    if not via_core:
        out["evals_first10"] = float(evals[:k].mean())
        out["evals_last10"] = float(evals[-k:].mean())
        out["us_per_eval_first10"] = first / out["evals_first10"]
        out["us_per_eval_last10"] = last / out["evals_last10"]
    return out


# --------------------------------------------------------------------------- memory


def _rss_kib() -> int:
    """Current resident set size [KiB] (Linux /proc; 0 elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _held_bytes(core: TwinCore) -> int:
    """Bytes of the arrays the sections hold (the trainers' history rings and buffers)."""
    total = 0
    for sec in core.sections.values():
        tr = sec.trainer
        total += sum(v.nbytes for v in tr.ring.cols.values())
        total += sum(v.nbytes for v in vars(tr).values() if isinstance(v, np.ndarray))
    return total


def memory(sections: int, steps: int, mode: str, traced: bool, samples: int = 4) -> dict:
    """Child-process part: ``sections`` sections of one TwinCore, ``steps`` each, fed
    round-robin. Sampled at ``samples`` points after a full garbage collection: the arrays the
    sections hold, the current RSS over the process's RSS before the first section, and (when
    ``traced``; tracemalloc makes every allocation ~5x slower) the traced Python heap."""
    cfg = TwinConfig(trainer=TrainerConfig(mode=mode, theta0=START))
    payloads = obs_payloads(steps, "sX")
    # the same obs for every section, only the section name differs
    names = [(f"hqm/s{j}/obs", b'"section":"s%d"' % j) for j in range(sections)]
    gc.collect()
    rss0 = _rss_kib()
    if traced:
        tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0] if traced else 0
    core = TwinCore(cfg)
    marks = sorted({max(1, steps * (q + 1) // samples) for q in range(samples)})
    trace = []
    c0, w0 = time.process_time(), time.perf_counter()
    for i in range(steps):
        p = payloads[i]
        for key, field in names:
            core.handle(key, p.replace(b'"section":"sX"', field, 1))
        if i + 1 in marks:
            gc.collect()  # numba calls leave some cyclic garbage; count live memory only
            row = {
                "steps": i + 1,
                "held_kib": _held_bytes(core) / sections / 1024,
                "rss_kib": (_rss_kib() - rss0) / sections,
            }
            if traced:
                row["traced_kib"] = (tracemalloc.get_traced_memory()[0] - base) / sections / 1024
            trace.append(row)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    if traced:
        tracemalloc.stop()
    key = "traced_kib" if traced else "held_kib"
    return {
        "what": f"{sections} section(s) x {steps} steps, {mode}",
        "sections": sections,
        "steps": steps,
        "measure": key,
        "trace": trace,
        "growth_first_to_last": trace[-1][key] / trace[0][key],
        # bytes per section per step between the first and the last sample (the exact mode's
        # full history costs 12 columns x 8 B = 96 B/step)
        "growth_B_per_step": (trace[-1][key] - trace[0][key])
        * 1024
        / max(1, trace[-1]["steps"] - trace[0]["steps"]),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "wall_s": wall,
        "cpu_s": cpu,
        "us_per_message": cpu / (sections * steps) * 1e6,
    }


def run_child(*args: str) -> dict:
    r = subprocess.run(
        [sys.executable, __file__, "--part", *args],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=7200, help="speed run length [steps]")
    ap.add_argument("--sections", type=int, default=1000, help="sections in the memory run")
    ap.add_argument("--section-steps", type=int, default=600, help="steps per section")
    ap.add_argument("--skip-exact", action="store_true", help="no exact-mode speed run")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--part", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.part:
        kind, sections, steps, mode, traced = args.part
        assert kind == "memory"
        warm_up()
        print(json.dumps(memory(int(sections), int(steps), mode, traced == "traced")))
        return 0

    warm_up()
    rows = []
    for mode, objective, via_core in (
        ("fast", "J2", False),
        ("fast", "J1", False),
        ("fast", "J2", True),
        ("exact", "J2", False),
        ("exact", "J1", False),
    ):
        if mode == "exact" and args.skip_exact:
            continue
        r = speed(mode, objective, args.steps, via_core)
        rows.append(r)
        print(json.dumps(r), file=sys.stderr)

    print(f"\nOnline training, {args.steps} steps of 1 s, one section")
    print(
        f"{'run':<24}{'wall s':>8}{'cpu s':>8}{'RTF(cpu)':>10}{'RTF(wall)':>10}"
        f"{'first10% us':>13}{'last10% us':>12}{'last/first':>11}{'evals f/l':>12}"
    )
    for r in rows:
        ev = f"{r['evals_first10']:.0f}/{r['evals_last10']:.0f}" if "evals_first10" in r else "-"
        print(
            f"{r['what']:<24}{r['wall_s']:>8.2f}{r['cpu_s']:>8.2f}{r['rtf_cpu']:>10.0f}"
            f"{r['rtf_wall']:>10.0f}{r['first10_us']:>13.0f}{r['last10_us']:>12.0f}"
            f"{r['ratio']:>11.2f}{ev:>12}"
        )
    for r in rows:
        if "us_per_eval_first10" in r:
            print(
                f"  {r['what']}: {r['us_per_eval_first10']:.1f} us/candidate-eval first 10 %, "
                f"{r['us_per_eval_last10']:.1f} last 10 %; final theta {r['theta']}"
            )
    for r in rows:
        dec = " ".join(f"{x:.0f}" for x in r["decile_us"])
        err = f"; nowcast error {r['nowcast_error']:.4f}" if "nowcast_error" in r else ""
        print(f"  {r['what']}: per-step us by decile of the run: {dec}{err}")
    fast = [r for r in rows if r["what"].startswith("Trainer fast")]
    ok_rtf = all(r["rtf_cpu"] >= 1000 for r in fast)
    ok_ratio = all(r["ratio"] <= 1.5 for r in fast)
    print(f"target fast >= 1000x real time (cpu): {'OK' if ok_rtf else 'MISSED'}")
    print(f"target fast last/first 10 % <= 1.5: {'OK' if ok_ratio else 'MISSED'}")

    if args.skip_memory:
        return 0
    mem = []
    for sections, steps, mode, traced in (
        (1, args.steps, "fast", True),
        (1, args.steps, "exact", True),
        (args.sections, args.section_steps, "fast", False),
    ):
        r = run_child("memory", str(sections), str(steps), mode, "traced" if traced else "-")
        mem.append(r)
        print(json.dumps(r), file=sys.stderr)
    print(
        "\nMemory per section over the run (each row its own process, sampled after gc): "
        "traced = tracemalloc heap, held = arrays the section holds, rss = RSS growth"
    )
    print(
        f"{'run':<34}{'at steps':>24}{'KiB/section':>34}{'growth':>8}{'peak RSS MiB':>13}"
        f"{'us/msg':>8}"
    )
    for r in mem:
        at = " ".join(str(x["steps"]) for x in r["trace"])
        for i, key in enumerate(
            k for k in ("traced_kib", "held_kib", "rss_kib") if k in r["trace"][0]
        ):
            vals = " ".join(f"{x[key]:.0f}" for x in r["trace"])
            head = f"{r['what']:<34}{at:>24}" if i == 0 else " " * 58
            tail = (
                (
                    f"{r['growth_first_to_last']:>8.2f}{r['peak_rss_mib']:>13.0f}"
                    f"{r['us_per_message']:>8.0f}"
                )
                if i == 0
                else ""
            )
            print(f"{head}{key[:-4] + ' ' + vals:>34}{tail}")
    for r in mem:
        print(f"  {r['what']}: {r['growth_B_per_step']:.1f} B/section/step ({r['measure']})")
    flat = all(r["growth_B_per_step"] < 8 for r in mem if r["what"].endswith("fast"))
    print(f"target memory per section flat in run length (fast): {'OK' if flat else 'MISSED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
