"""The live twin on real zenoh over loopback: latency, sections kept in real time, memory.

    .venv/bin/python benchmarks/bench_twin.py latency                 # obs -> pred p50/p99
    .venv/bin/python benchmarks/bench_twin.py sections --n 1000 --duration 600
    .venv/bin/python benchmarks/bench_twin.py sections --n 10000 --twins 2 --duration 600
    .venv/bin/python benchmarks/bench_twin.py memory --n 20 --steps 7200

``latency``: a twin in this process, obs for one section at 100 Hz from another session; the
time from put(obs) to the arrival of its pred (target p99 <= 5 ms).
``sections``: ``hqm twin`` as a subprocess pinned to one core (taskset -c 1), N synthetic
sections at 1 Hz from this process, ``hqm record`` as a second subprocess (core 0) recording
everything; from the recording, for each step the lag from publishing the step to the
recorder's receipt of its last pred, preds lost, and the twin's RSS over time (target:
N >= 1000 in real time, 0 lost over 10 minutes).
``memory``: the twin subprocess fed N sections × STEPS at full speed; its RSS at each tenth
of the run (target: flat).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.bus.twin_service import TwinService
from hqm_twin.publishers.synthetic import make_corridor, publish_corridor
from hqm_twin.twin.core import TwinConfig


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


RSS_EVERY_S = 5.0  # the RSS sampling period (s)


def rss_summary(
    t_s: list[float],
    mb: list[float],
    base_mb: float,
    n: int,
    run_s: float | None,
    snapshot_s: float | None,
) -> dict:
    """The twins' RSS per section: at the end, at each whole minute sampled (kB per section,
    all of it / n and above the RSS before the first obs / n), and its growth while the
    sections run past their first snapshot: the least-squares slope over the samples from
    ``snapshot_s`` + 30 s to the end of the run (``run_s``, the publishing time), in kB per
    section per minute, and the mean of its first minute against that of its last."""
    out: dict = {"n": n, "base_mb": round(base_mb, 1)}
    if not mb:
        return out
    out["end_kb_per_section"] = round(mb[-1] / n * 1024, 1)
    out["end_kb_per_section_above_base"] = round((mb[-1] - base_mb) / n * 1024, 1)
    t, y = np.asarray(t_s), np.asarray(mb)
    at = {}
    for m in range(1, int((run_s or t[-1]) // 60) + 1):
        i = int(np.argmin(np.abs(t - 60 * m)))
        if abs(t[i] - 60 * m) <= RSS_EVERY_S:
            at[str(m)] = [
                round(float(y[i]) / n * 1024, 1),
                round(float(y[i] - base_mb) / n * 1024, 1),
            ]
    out["kb_per_section_at_min"] = at  # minute -> [all / n, above base / n]
    if run_s is None:
        return out
    t_from = (snapshot_s if snapshot_s is not None else 60.0) + 30.0
    w = (t >= t_from) & (t <= run_s)
    out["slope_from_s"] = t_from
    out["slope_samples"] = int(w.sum())
    if w.sum() >= 3:
        slope = float(np.polyfit(t[w], y[w], 1)[0])  # MB/s
        out["slope_kb_per_section_per_min"] = round(slope * 1024 * 60 / n, 3)
        out["slope_mb_per_min"] = round(slope * 60, 3)
    first = w & (t < t_from + 60)
    last = w & (t > run_s - 60)
    if first.any() and last.any() and run_s - t_from >= 120:
        a, b = float(y[first].mean()), float(y[last].mean())
        out["first_min_mb"], out["last_min_mb"] = round(a, 1), round(b, 1)
        out["first_to_last_min_kb_per_section"] = round((b - a) / n * 1024, 2)
    return out


def latency(n: int, rate_hz: float) -> None:
    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    with (
        zenoh.open(bus.make_config(bus.BusOptions(listen=(ep,)))) as s_twin,
        zenoh.open(bus.make_config(bus.BusOptions(connect=(ep,)))) as s_io,
    ):
        svc = TwinService(s_twin, TwinConfig()).start()
        recv: dict[int, int] = {}
        done = threading.Event()

        def on_pred(s: zenoh.Sample) -> None:
            b = s.payload.to_bytes()
            i = b.index(b'"obs_seq":') + 10
            seq = int(b[i : b.index(b",", i)])
            recv[seq] = time.perf_counter_ns()
            if len(recv) == n:
                done.set()

        sub = s_io.declare_subscriber("hqm/lat/pred", on_pred)
        pub = s_io.declare_publisher(
            "hqm/lat/obs",
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        while not pub.matching_status.matching:
            time.sleep(0.01)
        s = make_corridor(1, n, seed=3)[0]
        sent: dict[int, int] = {}
        time.sleep(0.5)
        t0 = time.perf_counter()
        for t in range(n):
            due = t0 + t / rate_hz
            while time.perf_counter() < due:
                time.sleep(max(0.0, min(0.001, due - time.perf_counter())))
            o = replace(s.obs(t, "lat"), section="lat").encode()
            sent[t] = time.perf_counter_ns()
            pub.put(o)
        done.wait(30)
        sub.undeclare()
        svc.stop()
    lat = np.array([(recv[k] - sent[k]) / 1e6 for k in recv if k >= 50])  # skip JIT warm-up
    print(
        f"obs -> pred latency over loopback, {len(lat)} obs at {rate_hz:g} Hz "
        f"(lost {n - len(recv)}): p50 {np.percentile(lat, 50):.3f} ms, "
        f"p99 {np.percentile(lat, 99):.3f} ms, max {lat.max():.3f} ms  (target p99 <= 5 ms)"
    )


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/PID/stat)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _proc(args: list[str], core: int, python: str | None = None) -> subprocess.Popen:
    cmd = [python or sys.executable, "-m", "hqm_twin.cli", *args]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    return subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, NUMBA_NUM_THREADS="1"),
    )


def sections(
    n: int,
    duration: int,
    rate: float | None,
    label: str,
    twins: int = 1,
    snapshot_s: float | None = None,
    snapshot_phase: str | None = None,
    twin_args: tuple[str, ...] = (),
    verify: bool = False,
    twin_python: str | None = None,
    warm_s: int = 0,
    keep: Path | None = None,
) -> dict:
    """Twin subprocess(es) on core 1 (then 0, 1 ...); recorder and this publisher on core 0.

    With ``twins`` > 1 the sections are named ``g<k>-<i>`` (k = i mod twins) and twin k
    serves ``hqm/g<k>-$*/obs``: a key-expression split, one process per share.
    ``twin_args``: more ``hqm twin`` flags; ``verify``: ``hqm replay --verify`` the recording
    (its exit status and last line in ``verify``). The figures also hold the obs and preds in
    the recording and each twin's last ``status.load`` (lag, backlog, obs per shed level).
    ``twin_python``: the interpreter the twins run with (another checkout's venv: an A/B of
    its code against this one's, with the same publisher and recorder); ``warm_s``: also the
    twins' CPU from step ``warm_s`` on (past start-up: imports, the kernels' cache) per pred
    of those steps (``twin_cpu_us_per_pred_warm``); ``keep``: copy the recording there."""
    from hqm_twin.replay.reader import open_recording

    ep = f"tcp/127.0.0.1:{bus.free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="hqm-bench-"))
    rec_path = tmp / "load.mcap"
    recorder = _proc(["record", "--out", str(rec_path), "--listen", ep], 0)
    time.sleep(1.0)
    snap = [] if snapshot_s is None else ["--snapshot-s", repr(snapshot_s)]
    if snapshot_phase is not None:
        snap += ["--snapshot-phase", snapshot_phase]
    ncpu = os.cpu_count() or 1
    procs = []
    for k in range(twins):
        key = ["--key", f"hqm/g{k}-$*/obs"] if twins > 1 else []
        # verify: status every second, so that the announcement (config, seed) the recording
        # needs comes every 10 s (bus/twin_service.ANNOUNCE_EVERY) and is recorded
        every = "1" if verify else "5"
        args = ["twin", "--connect", ep, "--status-interval", every, "--name", f"_twin{k}"]
        procs.append(_proc([*args, *key, *snap, *twin_args], (1 + k) % ncpu, twin_python))
    rss: list[float] = []
    rss_all: list[list[float]] = [[] for _ in procs]
    rss_rec: list[float] = []  # the recorder's, at the same samples
    rss_t: list[float] = []  # monotonic time of each sample (s from the first put below)
    rss_base: list[float] = []  # the twins' RSS before the first obs
    try:
        corridor = make_corridor(n, duration, seed=11)
        if twins > 1:
            corridor = [replace(c, name=f"g{i % twins}-{i:05d}") for i, c in enumerate(corridor)]
        with zenoh.open(bus.make_config(bus.BusOptions(connect=(ep,)))) as s:
            ups = [threading.Event() for _ in procs]
            sts = [
                s.declare_subscriber(f"hqm/_twin{k}/status", lambda _s, e=e: e.set())
                for k, e in enumerate(ups)
            ]
            if not all(e.wait(60) for e in ups):
                raise RuntimeError("a twin did not come up")
            for st in sts:
                st.undeclare()
            time.sleep(0.5)
            stop = threading.Event()

            rss_base.extend(rss_mb(p.pid) for p in procs)
            t_mono: list[float] = []  # the first put's (set just below, before any sample)

            def sample_rss() -> None:
                while not stop.wait(RSS_EVERY_S):
                    for k, p in enumerate(procs):
                        rss_all[k].append(rss_mb(p.pid))
                    rss.append(sum(r[-1] for r in rss_all))
                    rss_rec.append(rss_mb(recorder.pid))
                    rss_t.append(time.monotonic() - t_mono[0])

            t_mono.append(time.monotonic())
            th = threading.Thread(target=sample_rss, daemon=True)
            th.start()
            cpu0 = [cpu_s(p.pid) for p in procs]
            rec0, pub0 = cpu_s(recorder.pid), time.process_time()
            t0_ns = time.time_ns()
            cpu_warm: list[float] = []
            if warm_s and rate:  # the twins' CPU as step warm_s goes out (1/rate s per step)

                def at_warm() -> None:
                    time.sleep(max(0.0, warm_s / rate - (time.time_ns() - t0_ns) / 1e9))
                    cpu_warm.extend(cpu_s(p.pid) for p in procs)

                threading.Thread(target=at_warm, daemon=True).start()
            summary = publish_corridor(s, corridor, run_id=f"load-{label}", realtime=rate)
            # wait until the recorder file stops growing (the twin has caught up); an idle
            # twin's status (every second with verify) still adds a few KB: not growth
            last, still = -1, 0
            while still < 4:
                time.sleep(0.5)
                size = rec_path.stat().st_size if rec_path.exists() else 0
                still = still + 1 if 0 <= size - last < 16384 else 0
                last = size
            stop.set()
            cpu1 = [cpu_s(p.pid) for p in procs]
            rec1, pub1 = cpu_s(recorder.pid), time.process_time()
            t1_ns = time.time_ns()
        recorder.send_signal(signal.SIGINT)
        # at 5,000+ sections its backlog of states takes > 60 s; exit 1: it lost samples
        recorder_rc = recorder.wait(600)
        for p in procs:  # their last status (with the obs per shed level) goes out at stop
            p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait(60)
        if keep is not None:
            shutil.copyfile(rec_path, keep)
        got = np.zeros(duration, dtype=np.int64)
        last_ns = np.zeros(duration, dtype=np.int64)
        n_obs = 0
        loads: dict[str, dict] = {}
        for m in open_recording(rec_path).messages():
            if m.kind == "obs":
                n_obs += 1
            elif m.kind == "status":
                load = json.loads(m.data).get("load")
                if load:
                    loads[m.section or "?"] = load
            if m.kind == "pred":
                b = m.data
                i = b.index(b'"t":') + 4
                t = int(b[i : b.index(b",", i)])
                got[t] += 1
                last_ns[t] = max(last_ns[t], m.log_time_ns)
        out = {
            "n": n,
            "duration": duration,
            "lost": int(n * duration - got.sum()),
            "publisher": summary,
            "rss_mb": [round(r, 1) for r in rss],
            "rss_mb_per_twin": [[round(r, 1) for r in x] for x in rss_all],
            "twins": twins,
            # each twin's CPU over the run (its bus work included) per obs it served: the
            # capacity figure a loaded machine distorts least (10^6 / µs = sections per core)
            "twin_cpu_s": [round(b - a, 2) for a, b in zip(cpu0, cpu1, strict=True)],
            # where the rest of the 2 cores went over the same span: the recorder's CPU and
            # this process's (the synthetic publisher, its zenoh threads, the RSS sampler)
            "recorder_cpu_s": round(rec1 - rec0, 2),
            "recorder_rc": recorder_rc,  # hqm record exits 1 when it lost any sample
            "publisher_cpu_s": round(pub1 - pub0, 2),
            "span_s": round((t1_ns - t0_ns) / 1e9, 1),
            "twin_cpu_us_per_obs": [
                round((b - a) / (n * duration / twins) * 1e6, 1)
                for a, b in zip(cpu0, cpu1, strict=True)
            ],
            # all twins' CPU per pred recorded: the figure to read when obs were lost (the one
            # above divides by the obs offered)
            "twin_cpu_us_per_answered": round(
                sum(b - a for a, b in zip(cpu0, cpu1, strict=True)) / max(1, int(got.sum())) * 1e6,
                1,
            ),
            "obs": n_obs,
            "preds": int(got.sum()),
            "twin_cpu_us_per_pred_warm": (
                round(
                    sum(b - a for a, b in zip(cpu_warm, cpu1, strict=True))
                    / max(1, int(got[warm_s:].sum()))
                    * 1e6,
                    1,
                )
                if cpu_warm
                else None
            ),
            "load": loads,
            # the RSS series: when each sample was taken (s from the first put), the
            # recorder's, the twins' before the first obs, and its per-section summary
            "rss_t_s": [round(x, 1) for x in rss_t],
            "rss_mb_recorder": [round(r, 1) for r in rss_rec],
            "rss_base_mb": round(sum(rss_base), 1),
            "rss_summary": rss_summary(
                rss_t, rss, sum(rss_base), n, duration / rate if rate else None, snapshot_s
            ),
        }
        if verify:
            v = subprocess.run(
                [sys.executable, "-m", "hqm_twin.cli", "replay", str(rec_path), "--verify"],
                capture_output=True,
                text=True,
            )
            lines = (v.stdout or v.stderr).strip().splitlines()
            out["verify"] = {"rc": v.returncode, "line": lines[-1] if lines else ""}
        if rate:
            step_ns = t0_ns + (np.arange(duration) / rate * 1e9).astype(np.int64)
            ok = got == n
            lag = (last_ns - step_ns)[ok] / 1e9
            out["lag_p50_s"] = float(np.percentile(lag, 50)) if ok.any() else None
            out["lag_p99_s"] = float(np.percentile(lag, 99)) if ok.any() else None
            out["lag_max_s"] = float(lag.max()) if ok.any() else None
            out["within_1s"] = float(np.mean(lag <= 1.0)) if ok.any() else None
            out["lag_by_minute_p99_s"] = [
                round(float(np.percentile(lag[i : i + 60], 99)), 3) for i in range(0, len(lag), 60)
            ]
        else:
            out["wall_s"] = (int(last_ns.max()) - t0_ns) / 1e9
            # when each step's last pred came [s from the first put]: the steady rate past
            # the start-up (the kernels compile on the first obs) is read from it
            out["step_done_s"] = [round((int(x) - t0_ns) / 1e9, 4) for x in last_ns]
        return out
    finally:
        for p in (*procs, recorder):
            if p.poll() is None:
                p.terminate()
                p.wait(30)
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=["latency", "sections", "memory"])
    p.add_argument("--n", type=int, default=None)
    p.add_argument("--duration", type=int, default=600)
    p.add_argument("--steps", type=int, default=7200)
    p.add_argument("--twins", type=int, default=1, help="sections: twin processes (key split)")
    p.add_argument("--snapshot-s", type=float, default=None, help="the twins' --snapshot-s")
    p.add_argument(
        "--snapshot-phase",
        default=None,
        choices=["section", "boundary"],
        help="the twins' --snapshot-phase (default: theirs, section)",
    )
    p.add_argument("--json", default=None, help="sections: write the figures to this file")
    p.add_argument(
        "--twin-python",
        default=None,
        metavar="PYTHON",
        help="sections: run the twins with this interpreter (another checkout's .venv/bin/python)",
    )
    p.add_argument(
        "--shed-lag",
        default=None,
        metavar="A,B,C,D",
        help="sections: the twins' --shed-lag (default: hqm twin's own)",
    )
    p.add_argument("--inbox", type=int, default=None, help="sections: the twins' --inbox (samples)")
    p.add_argument("--rate", type=float, default=100.0, help="latency: obs per second")
    p.add_argument(
        "--realtime",
        type=float,
        default=None,
        help="memory: pace the steps at this factor (default: full speed)",
    )
    a = p.parse_args()
    if a.what == "latency":
        latency(a.n or 2000, a.rate)
    elif a.what == "sections":
        n = a.n or 1000
        r = sections(
            n,
            a.duration,
            1.0,
            "rt",
            twins=a.twins,
            snapshot_s=a.snapshot_s,
            snapshot_phase=a.snapshot_phase,
            twin_python=a.twin_python,
            warm_s=min(10, a.duration // 2),
            twin_args=(() if a.shed_lag is None else ("--shed-lag", a.shed_lag))
            + (() if a.inbox is None else ("--inbox", str(a.inbox))),
        )
        rss = r["rss_mb"]
        if a.json:
            Path(a.json).write_text(json.dumps(r, default=str))
        where = "on one core" if a.twins == 1 else f"on {a.twins} twins"
        per = f"; RSS per section {rss[-1] / n * 1024:.0f} kB" if rss else ""
        print(
            f"{n} sections at 1 Hz for {a.duration} s {where}: lost {r['lost']} preds{per}; "
            f"lag step->last pred p50 {r['lag_p50_s']:.3f} s, p99 {r['lag_p99_s']:.3f} s, "
            f"max {r['lag_max_s']:.3f} s; twin RSS first {rss[0] if rss else '?'} MB, "
            f"last {rss[-1] if rss else '?'} MB"
        )
        print(
            "twin CPU per obs served (bus included):",
            ", ".join(f"{x:.0f} us" for x in r["twin_cpu_us_per_obs"]),
            "-> sections per core:",
            ", ".join(f"{1e6 / x:.0f}" for x in r["twin_cpu_us_per_obs"] if x > 0),
            f"(per pred recorded: {r['twin_cpu_us_per_answered']:.0f} us; "
            f"past the first {min(10, a.duration // 2)} s: {r['twin_cpu_us_per_pred_warm']} us)",
        )
        print(
            f"CPU s over the {r['span_s']} s from the first put until the recording stopped "
            f"growing: twins {r['twin_cpu_s']}, recorder {r['recorder_cpu_s']}, publisher "
            f"(this process) {r['publisher_cpu_s']}; recorder exit status {r['recorder_rc']} "
            "(1: it lost samples)"
        )
        print(
            f"steps answered within 1 s: {100 * r['within_1s']:.1f} %; p99 lag per minute:",
            r["lag_by_minute_p99_s"],
        )
        sm = r["rss_summary"]
        print(
            f"RSS per section (all / n; above the {sm['base_mb']} MB before the first obs / n) "
            f"at minute: {sm.get('kb_per_section_at_min')} kB; end "
            f"{sm.get('end_kb_per_section')} / {sm.get('end_kb_per_section_above_base')} kB; "
            f"growth from {sm.get('slope_from_s')} s on: "
            f"{sm.get('slope_kb_per_section_per_min')} kB/section/min (slope over "
            f"{sm.get('slope_samples')} samples), first -> last minute "
            f"{sm.get('first_to_last_min_kb_per_section')} kB/section; recorder RSS last "
            f"{r['rss_mb_recorder'][-1] if r['rss_mb_recorder'] else '?'} MB"
        )
        kept = r["lost"] == 0 and r["lag_p99_s"] < 1.0
        print("real time kept" if kept else "NOT kept in real time (p99 lag >= 1 s or losses)")
    else:
        n = a.n or 20
        r = sections(n, a.steps, a.realtime, "mem")
        pace = "full speed" if a.realtime is None else f"{a.realtime:g}x real time"
        print(f"twin memory, {n} sections × {a.steps} steps at {pace} (lost {r['lost']}):")
        print("  RSS MB every 5 s:", r["rss_mb"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
