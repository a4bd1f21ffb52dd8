"""Recorder throughput: the highest rate it records with zero loss (target >= 50k msg/s).

A publisher subprocess (its own interpreter, so its GIL is not ours) connects to the
recorder's peer session on loopback and puts realistic ~300-byte obs/pred payloads
(RELIABLE, CongestionControl.BLOCK) at increasing paced rates, then as fast as it can. The
recorder runs in this process, exactly as ``hqm record`` runs it, writing a real MCAP file.
For each stage it prints the rate asked for, the rate the publisher achieved, the
recorder's receive rate, the lag to drain, and the loss (sent - recorded, checked per key).
The recorder's zenoh callback never blocks (a bounded inbox of 2^18 samples): a publisher
that is not credit-paced (this one is not, on purpose) and outruns it by more than that
loses samples, which the recorder counts as ``overflow``.

A paced stage is "sustained" when the publisher achieved >= 95 % of the asked rate, the
recorder recorded at >= 95 % of it (sent / (send time + time to drain the backlog)), and
nothing was lost.

Then the reader: the whole recording read back through ``replay.reader`` and through
mcap's own reader; and the writer: recorder.mcap_file against mcap's own Writer; both in
the same command, with the ratio.

    .venv/bin/python benchmarks/bench_recorder.py [--seconds 3] [--rates 10000,25000,...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def template(kind: str) -> bytes:
    """A realistic payload with ``%d`` in place of seq (pred: ~330 bytes, obs: ~180)."""
    from hqm_twin.twin.messages import Obs, Pred

    if kind == "obs":
        m = Obs("run-20261212-7f3a", "s1", 999_999_999, 3600, 1.0, 2, 4, 37, 24, 4, 101.3, 1200.0)
    else:
        m = Pred(
            "run-20261212-7f3a", "s1", 999_999_999, 3600, 1.0, 3599, 36.84, 23.55, 37, 24,
            0.0123456, 1.2345678, (60, 300, 900), (61.234, 64.875, 70.5), (60.12, 58.5, 59.25)
        )  # fmt: skip
    return m.encode().replace(b'"seq":999999999', b'"seq":%d')


# --------------------------------------------------------------------------- publisher


def publisher(endpoint: str, key_prefix: str, rate: float, n: int) -> None:
    import zenoh
    from hqm_twin.bus.session import BusOptions, open_session

    session = open_session(BusOptions("peer", (endpoint,), ()))
    pubs = {
        k: session.declare_publisher(
            f"{key_prefix}/{k}",
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        for k in ("obs", "pred")
    }
    ready = threading.Event()
    deadline = time.monotonic() + 20
    while not all(p.matching_status.matching for p in pubs.values()):
        if time.monotonic() > deadline:
            sys.exit("publisher: no subscriber matched")
        ready.wait(0.01)
    tpl = {k: template(k) for k in pubs}
    obs_put, pred_put = pubs["obs"].put, pubs["pred"].put
    obs_t, pred_t = tpl["obs"], tpl["pred"]
    batch = 100
    t0 = time.perf_counter()
    for start in range(0, n, batch):
        for i in range(start, min(n, start + batch)):
            if i & 1:
                pred_put(pred_t % (i >> 1))
            else:
                obs_put(obs_t % (i >> 1))
        if rate > 0:
            ahead = t0 + (start + batch) / rate - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
    elapsed = time.perf_counter() - t0
    print(json.dumps({"sent": n, "seconds": elapsed}), flush=True)
    # put() returns once a sample is queued; closing the session now would drop what is
    # still queued under backpressure. Stay until the driver has counted everything.
    sys.stdin.readline()
    session.close()


# --------------------------------------------------------------------------- driver


def run_stage(rec, endpoint: str, stage: int, rate: float, n: int) -> dict:
    prefix = f"hqm/bench{stage}"
    proc = subprocess.Popen(
        [sys.executable, __file__, "--publisher", endpoint, prefix, str(rate), str(n)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout is not None and proc.stdin is not None
    line = proc.stdout.readline()  # the publisher's last put() returned
    t_end = time.monotonic()
    if not line:
        proc.wait(10)
        raise SystemExit(f"publisher failed (rc={proc.returncode})")
    pub = json.loads(line)
    want = {f"{prefix}/obs": (n + 1) // 2, f"{prefix}/pred": n // 2}
    drained = rec.wait_for(want, timeout=30)
    lag = time.monotonic() - t_end
    proc.communicate("done\n", timeout=30)
    counts = rec.counts()
    got = sum(counts.get(k, 0) for k in want)
    achieved = pub["sent"] / pub["seconds"]
    received_rate = got / (pub["seconds"] + lag)
    sustained = (
        drained
        and got == n
        and rate > 0
        and achieved >= 0.95 * rate
        and received_rate >= 0.95 * rate
    )
    return {
        "asked": rate,
        "sent": pub["sent"],
        "achieved": achieved,
        "received": got,
        "received_rate": received_rate,
        "lag_s": lag,
        "loss": n - got,
        "sustained": sustained,
    }


def bench_writer(tmp: Path, n: int = 300_000) -> tuple[float, float]:
    """Seconds to write n pred payloads: recorder.mcap_file vs mcap's own Writer."""
    import io

    from hqm_twin.recorder.mcap_format import McapFile
    from mcap.writer import CompressionType, Writer

    tpl = template("pred")
    payloads = [tpl % i for i in range(n)]
    t_ns = 1_800_000_000_000_000_000
    chunk = 1 << 20

    t0 = time.perf_counter()
    ours = McapFile(io.BytesIO())
    cid = ours.register_channel("hqm/s1/pred", "json", ours.register_schema("s", "x", b""), {})
    for i, p in enumerate(payloads):
        ours.add_message(cid, t_ns + i, p, t_ns + i, i + 1)
        if ours.chunk_bytes >= chunk:
            ours.end_chunk()
    ours.finish()
    t_ours = time.perf_counter() - t0

    t0 = time.perf_counter()
    lib = Writer(io.BytesIO(), chunk_size=chunk, compression=CompressionType.ZSTD)
    lib.start()
    cid = lib.register_channel("hqm/s1/pred", "json", lib.register_schema("s", "x", b""))
    for i, p in enumerate(payloads):
        lib.add_message(cid, t_ns + i, p, t_ns + i, i + 1)
    lib.finish()
    t_lib = time.perf_counter() - t0
    return t_ours / n, t_lib / n


def bench_reader(path: Path) -> tuple[int, float, float]:
    from hqm_twin.replay.reader import open_recording
    from mcap.reader import make_reader

    t0 = time.perf_counter()
    rec = open_recording(path)
    n_ours = sum(1 for _ in rec.messages())
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open(path, "rb") as f:
        n_lib = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    lib = time.perf_counter() - t0
    assert n_ours == n_lib, (n_ours, n_lib)
    return n_ours, ours, lib


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each paced stage")
    ap.add_argument("--rates", default="10000,25000,50000,75000,100000,150000")
    ap.add_argument("--max-messages", type=int, default=500_000, help="as-fast-as-possible stage")
    ap.add_argument("--publisher", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publisher:
        endpoint, prefix, rate, n = args.publisher
        publisher(endpoint, prefix, float(rate), int(n))
        return 0

    from hqm_twin.bus.session import BusOptions, free_port, open_session
    from hqm_twin.recorder.service import Recorder

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusOptions("peer", (), (endpoint,)))
    rates = [float(r) for r in args.rates.split(",") if r]
    print(
        f"payloads: obs {len(template('obs') % 0)} B, pred {len(template('pred') % 0)} B; "
        f"{args.seconds:g} s per paced stage"
    )
    print(
        f"{'asked msg/s':>12} {'achieved':>10} {'recorded':>10} {'rec msg/s':>10} "
        f"{'lag s':>6} {'loss':>5}  sustained"
    )
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = Recorder(session, path).start()
        try:
            stages = [(r, int(r * args.seconds)) for r in rates] + [(0.0, args.max_messages)]
            for i, (rate, n) in enumerate(stages):
                r = run_stage(rec, endpoint, i, rate, n)
                results.append(r)
                asked = f"{rate:,.0f}" if rate > 0 else "max"
                print(
                    f"{asked:>12} {r['achieved']:>10,.0f} {r['received']:>10,} "
                    f"{r['received_rate']:>10,.0f} {r['lag_s']:>6.2f} {r['loss']:>5}  "
                    f"{'yes' if r['sustained'] else 'no'}",
                    flush=True,
                )
        finally:
            summary = rec.stop()
            session.close()
        size = path.stat().st_size
        n, ours, lib = bench_reader(path)
        w_ours, w_lib = bench_writer(Path(tmp))
    best = max((r["asked"] for r in results if r["sustained"] and r["asked"] > 0), default=0)
    peak = results[-1]
    total_loss = sum(r["loss"] for r in results)
    print(
        f"recorder: highest sustained paced rate {best:,.0f} msg/s with zero loss; "
        f"as fast as possible: {peak['received_rate']:,.0f} msg/s recorded, loss {peak['loss']}"
    )
    print(
        f"recording: {summary['messages']:,} messages, {size / 1e6:.1f} MB on disk, "
        f"{summary['chunks']} chunks, gaps {summary['gaps']}, duplicates {summary['duplicates']}, "
        f"total loss {total_loss}"
    )
    print(
        f"reader: {n:,} messages, replay.reader {n / ours:,.0f} msg/s ({ours:.2f} s), "
        f"mcap iter_messages {n / lib:,.0f} msg/s ({lib:.2f} s), ratio {lib / ours:.1f}x"
    )
    print(
        f"writer: recorder.mcap_file {w_ours * 1e6:.2f} us/msg, mcap Writer "
        f"{w_lib * 1e6:.2f} us/msg, ratio {w_lib / w_ours:.1f}x"
    )
    return 0 if best >= 50_000 and total_loss == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
