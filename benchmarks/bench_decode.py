"""CPU µs per ``decode`` of one obs payload: the fast path against the general path.

    .venv/bin/python benchmarks/bench_decode.py
    .venv/bin/python benchmarks/bench_decode.py --mcap RUN.mcap   # also a recording's obs

``messages.decode`` takes an obs as ``Obs.encode`` writes it with one regular expression over
the bytes (messages._obs_fast) and hands anything else to the general path
(``messages._decode``: json, then the field checks), which is the decode of before. Timed on
synthetic obs (publishers/synthetic.py), SUMO-shaped obs (the roadside unit's 64 bins of
counts, as the SUMO publisher writes them) and, with ``--mcap``, the obs of a recording. Both
paths run interleaved in one process (``--block`` payloads each in turn, CPU time), so that a
shared machine's load falls on both alike; reported: the least µs per payload over the rounds
and the mean, for each path, and the ratio.
"""

from __future__ import annotations

import argparse
import random
import time

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.replay.reader import open_recording
from hqm_twin.twin.messages import MAX_UP_BINS, Obs, _decode, decode


def synthetic(n: int) -> list[bytes]:
    corridor = make_corridor(20, 3000, seed=11)
    out = [s.obs(t, "r1").encode() for t in range(500, 3000) for s in corridor]
    return out[:n]


def sumo_shaped(n: int, seed: int = 3) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    for t in range(n):
        bins = [rng.choice((0, 0, 0, 1, 2, 3, 5, 15)) for _ in range(MAX_UP_BINS)]
        cavs = [rng.choice((0, 0, 0, 0, 0, 0, 3, 7)) for _ in range(MAX_UP_BINS)]
        o = Obs(
            run_id="stationary-s1",
            section="stationary",
            seq=t,
            t=t,
            dt_s=1.0,
            a=rng.randrange(3),
            b=10 * rng.randrange(2),
            m=rng.randrange(90),
            n=10 * rng.randrange(5),
            l=10,
            v_free_kmh=100.0,
            L_m=1028.21,
            headway_s=0.0,
            up_eta_bin_s=5.0,
            up_eta_a=tuple(bins),
            up_eta_b=tuple(cavs),
        )
        out.append(o.encode())
    return out


def recorded(path: str) -> list[bytes]:
    rec = open_recording(path)
    return [bytes(m.data) for m in rec.messages() if m.kind == "obs"]


def compare(payloads: list[bytes], rounds: int, block: int) -> dict[str, tuple[float, float]]:
    """(least, mean) CPU µs per payload of each path, interleaved block by block."""
    for p in payloads:  # the same answer, so the figures compare like with like
        assert decode(p, "obs") == _decode(p, "obs")
    paths = {"general": _decode, "fast": decode}
    took = dict.fromkeys(paths, 0.0)
    best = dict.fromkeys(paths, float("inf"))
    n = 0
    for _ in range(rounds):
        for i in range(0, len(payloads), block):
            chunk = payloads[i : i + block]
            for name, fn in paths.items():
                c0 = time.process_time()
                for p in chunk:
                    fn(p, "obs")
                dt = time.process_time() - c0
                took[name] += dt
                best[name] = min(best[name], dt / len(chunk))
            n += len(chunk)
    return {k: (best[k] * 1e6, took[k] / n * 1e6) for k in paths}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="payloads of each kind")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--block", type=int, default=200, help="payloads per timed block")
    ap.add_argument("--mcap", help="a recording whose obs are timed too")
    args = ap.parse_args()
    sets = {"synthetic": synthetic(args.n), "sumo-shaped (64 bins)": sumo_shaped(args.n)}
    if args.mcap:
        sets[f"recorded ({args.mcap})"] = recorded(args.mcap)
    print("CPU µs per decode of one obs, least block / mean (interleaved):")
    for name, payloads in sets.items():
        r = compare(payloads, args.rounds, args.block)
        (gb, gm), (fb, fm) = r["general"], r["fast"]
        print(
            f"  {name}: {len(payloads)} payloads, {len(payloads[0])} bytes: "
            f"general {gb:.2f} / {gm:.2f}, fast {fb:.2f} / {fm:.2f} "
            f"(x{gb / fb:.2f} / x{gm / fm:.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
