"""Snapshots (``state`` messages): their size per section and what writing them costs, as
ratios against the same run without snapshots, in one command.

    .venv/bin/python benchmarks/bench_snapshot.py                 # 2 sections, 2 h, default config
    .venv/bin/python benchmarks/bench_snapshot.py --steps 3600 --sections 4 --snapshot-s 30

One core runs the synthetic corridor with ``snapshot_s`` and one without (same obs); both
output streams are written to MCAP (zstd chunks) as the recorder writes them. Reported: the
state payload size per section (raw JSON and in the zstd file), the core's time and the MCAP
writer's time and file size, each with/without.

``versions``: the same section states written the way a schema-5 build wrote them (state v4:
JSON numbers) and as this build writes them (v7: base64 of float64), interleaved on one core:
build (``core.snapshot``), encode, decode, restore (ms, the least of ``--repeat`` rounds),
payload bytes and zstd-compressed bytes, each v7 / v4 as a ratio; ``rss``: kB of RSS per
section of ``--held`` sections in the last state (restored clones) and of the latest snapshot
of each that a live twin holds for ``state`` queries, at v4 and at v7.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import zstandard
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.recorder.writer import McapRecorder
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import decode, key_of


def run_core(cfg: TwinConfig, stream: list[tuple[str, bytes]]) -> tuple[list, float]:
    core = TwinCore(cfg)
    out = []
    t0 = time.perf_counter()
    for i, (k, p) in enumerate(stream):
        out.append((k, p, i))
        for ko, po in core.handle(k, p):
            out.append((ko, po, i))
    return out, time.perf_counter() - t0


def write(path: Path, msgs: list) -> float:
    t0 = time.perf_counter()
    with McapRecorder(path, metadata={}) as w:
        for k, p, i in msgs:
            ns = 1_000_000_000 + i * 1_000_000
            w.write(k, p, ns, ns)
    return time.perf_counter() - t0


def compare_versions(core: TwinCore, repeat: int) -> dict:
    """Per snapshot of every section of ``core``: build, encode, decode and restore times
    (least of ``repeat`` interleaved rounds) and sizes, at state v4 and v7, and v7 / v4."""
    zc = zstandard.ZstdCompressor(level=3)
    best: dict[int, dict[str, float]] = {}
    size: dict[int, dict[str, float]] = {}
    secs = list(core.sections.values())
    for _ in range(repeat):
        for v in (4, 7):
            core.write_states_as(v)
            b = best.setdefault(v, dict.fromkeys(("build", "encode", "decode", "restore"), 1e9))
            t0 = time.perf_counter()
            msgs = [core.snapshot(st) for st in secs]
            t1 = time.perf_counter()
            pays = [m.encode() for m in msgs]
            t2 = time.perf_counter()
            back = [decode(p, "state") for p in pays]
            t3 = time.perf_counter()
            fresh = TwinCore(core.cfg)
            for m in back:
                fresh.restore(m)
            t4 = time.perf_counter()
            assert all(m.v == v for m in back)
            n = len(secs)
            for key, dt in zip(b, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                b[key] = min(b[key], dt / n * 1e3)
            size[v] = {
                "bytes": sum(map(len, pays)) / n,
                "zstd_bytes": sum(len(zc.compress(p)) for p in pays) / n,
            }
    core.write_states_as(7)
    out: dict = {}
    for v in (4, 7):
        out[f"v{v}"] = {f"{k}_ms": round(x, 3) for k, x in best[v].items()}
        out[f"v{v}"]["build_plus_encode_ms"] = round(best[v]["build"] + best[v]["encode"], 3)
        out[f"v{v}"].update({k: round(x) for k, x in size[v].items()})
    ratio = {f"{k}": round(best[7][k] / best[4][k], 3) for k in best[4]}
    be = [best[v]["build"] + best[v]["encode"] for v in (4, 7)]
    ratio["build_plus_encode"] = round(be[1] / be[0], 3)
    ratio.update({k: round(size[7][k] / size[4][k], 3) for k in size[4]})
    out["v7_over_v4"] = ratio
    return out


def rss_kb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return float(line.split()[1])
    return float("nan")


def held_rss(core: TwinCore, n: int) -> dict:
    """RSS per section of ``n`` sections in the state of ``core``'s first one (restored
    clones under other names), and of the latest snapshot a live twin holds for each (as
    bytes, bus/twin_service.py) at state v4 and v7: kB per section, measured as the growth of
    this process's RSS."""
    from dataclasses import replace

    st = next(iter(core.sections.values()))
    core.write_states_as(7)
    snap = core.snapshot(st)
    fresh = TwinCore(core.cfg)
    r0 = rss_kb()
    for i in range(n):
        fresh.restore(replace(snap, section=f"clone-{i:05d}"))
    r1 = rss_kb()
    out = {"sections": n, "state_kb_per_section": round((r1 - r0) / n, 1)}
    for v in (4, 7):
        fresh.write_states_as(v)
        before = rss_kb()
        held = {name: fresh.snapshot(sec).encode() for name, sec in fresh.sections.items()}
        out[f"held_v{v}_kb_per_section"] = round((rss_kb() - before) / n, 1)
        out[f"held_v{v}_payload_kb"] = round(sum(map(len, held.values())) / n / 1024, 1)
        del held
    core.write_states_as(7)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=7200)
    ap.add_argument("--sections", type=int, default=2)
    ap.add_argument("--snapshot-s", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument(
        "--held", type=int, default=200, help="sections cloned for the RSS figures (0: none)"
    )
    a = ap.parse_args()
    cor = make_corridor(a.sections, a.steps, 7)
    stream = [
        (key_of(s.name, "obs"), s.obs(t, "bench").encode()) for t in range(a.steps) for s in cor
    ]
    run_core(TwinConfig(snapshot_s=0.0), stream[: 50 * a.sections])  # numba warm-up
    t_off = t_on = float("inf")
    for _ in range(a.repeat):  # interleaved, best of: the machine is shared
        off, t = run_core(TwinConfig(snapshot_s=0.0), stream)
        t_off = min(t_off, t)
        on, t = run_core(TwinConfig(snapshot_s=a.snapshot_s), stream)
        t_on = min(t_on, t)
    core = TwinCore(TwinConfig(snapshot_s=a.snapshot_s))
    for k, p in stream:
        core.handle(k, p)
    t0 = time.perf_counter()
    n_enc = 0
    for _ in range(20):
        for st in core.sections.values():
            core.snapshot(st).encode()
            n_enc += 1
    enc_ms = (time.perf_counter() - t0) / n_enc * 1e3
    versions = compare_versions(core, max(a.repeat, 3))
    if a.held:
        versions["rss"] = held_rss(core, a.held)
    step_ms = t_off / len(stream) * 1e3
    states = [p for k, p, _ in on if k.endswith("/state")]
    assert [m for m in on if not m[0].endswith("/state")] == off, "snapshots changed outputs"
    sizes = [len(p) for p in states]
    with tempfile.TemporaryDirectory() as d:
        w_off = write(Path(d) / "off.mcap", off)
        w_on = write(Path(d) / "on.mcap", on)
        f_off = (Path(d) / "off.mcap").stat().st_size
        f_on = (Path(d) / "on.mcap").stat().st_size
        only = [m for m in on if m[0].endswith("/state")]
        write(Path(d) / "states.mcap", only)
        f_states = (Path(d) / "states.mcap").stat().st_size
    res = {
        "steps": a.steps,
        "sections": a.sections,
        "snapshot_s": a.snapshot_s,
        "snapshots": len(states),
        "state_bytes_json": {
            "mean": round(statistics.mean(sizes)),
            "max": max(sizes),
            "min": min(sizes),
        },
        "state_bytes_in_mcap_zstd_per_snapshot": round(f_states / len(states)),
        "core_s": {"without": round(t_off, 3), "with": round(t_on, 3)},
        "core_cost_ratio": round(t_on / t_off, 4),
        "snapshot_encode_ms": round(enc_ms, 3),
        "train_step_ms": round(step_ms, 3),
        "snapshot_cost_per_step_vs_training": round(
            enc_ms / (a.snapshot_s / cor[0].obs(0, "x").dt_s) / step_ms, 5
        ),
        "mcap_write_s": {"without": round(w_off, 3), "with": round(w_on, 3)},
        "core_plus_write_ratio": round((t_on + w_on) / (t_off + w_off), 4),
        "mcap_bytes": {"without": f_off, "with": f_on},
        "mcap_size_ratio": round(f_on / f_off, 4),
        "versions": versions,
    }
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
