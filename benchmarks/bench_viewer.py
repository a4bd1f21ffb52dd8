"""Benchmark the viewer: convert a 2-hour recording to .rrd, against merely reading it.

    .venv/bin/python benchmarks/bench_viewer.py [--mcap FILE] [--steps 7200] [--sections 1]
                                                [--repeat 3] [--keep-rrd OUT.rrd]

Without ``--mcap`` it writes a synthetic recording (``twin.viewer_synth``: obs, pred,
params, policy per step and section, plus control/status and a few malformed payloads) to a
temp dir. Figures (best of ``--repeat`` rounds, the four measurements interleaved in each
round, all in this one command, so the ratio compares like with like on a shared machine):

- read: iterate every message of the file (``replay.reader``);
- read+decode: the same and decode every payload with ``twin.messages.decode``;
- convert: ``mcap_to_rrd`` (read, decode, columns, ``send_columns``, write the .rrd);
- ratio convert / (read+decode): the viewer's own cost on top of decoding;
- live path: the same payloads through ``RerunSink.log_payload`` one at a time, with the
  live flush policy (every 0.5 s), into a .rrd: messages per second.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("CI", "1")  # rerun: no analytics from this process or its children
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test fixture

from hqm_twin.twin import messages as M
from hqm_twin.viewer.sink import RerunSink
from hqm_twin.viewer.view import mcap_to_rrd, open_stream, read_mcap
from synth_mcap import write_synthetic


def interleaved(fns: dict[str, Callable[[], Any]], repeat: int) -> dict[str, tuple[float, Any]]:
    """Best wall time of each function over ``repeat`` rounds, the functions interleaved in
    every round, so a shared machine's load hits them alike."""
    best: dict[str, tuple[float, Any]] = {}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            out = fn()
            dt = time.perf_counter() - t0
            if name not in best or dt < best[name][0]:
                best[name] = (dt, out)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mcap", default=None, help="a recording to convert (default: synthetic)")
    ap.add_argument("--steps", type=int, default=7200, help="synthetic: steps (1 s each)")
    ap.add_argument("--sections", type=int, default=1, help="synthetic: sections")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keep-rrd", default=None, help="keep the converted .rrd here")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        if args.mcap:
            mcap = Path(args.mcap)
            what = str(mcap)
        else:
            mcap = Path(tmp) / "synthetic.mcap"
            t0 = time.perf_counter()
            secs = tuple(f"s{i + 1}" for i in range(args.sections))
            write_synthetic(mcap, steps=args.steps, sections=secs, keep=False)
            what = (
                f"synthetic {args.steps} steps x {args.sections} section(s), "
                f"written in {time.perf_counter() - t0:.2f} s"
            )
        rrd = Path(args.keep_rrd) if args.keep_rrd else Path(tmp) / "out.rrd"

        def read() -> int:
            return sum(1 for _ in read_mcap(mcap).messages())

        def read_decode() -> int:
            n = 0
            for m in read_mcap(mcap).messages():
                try:
                    M.decode(m.data, expected=m.kind)
                    n += 1
                except M.MessageError:
                    pass
            return n

        def convert() -> dict:
            return mcap_to_rrd(mcap, rrd)

        payloads = [(m.topic, m.data, m.log_time_ns) for m in read_mcap(mcap).messages()]

        def live() -> int:
            stream = open_stream("save", recording_id="bench-live", path=Path(tmp) / "live.rrd")
            sink = RerunSink(stream.rec, flush_interval_s=0.5)
            for key, data, t in payloads:
                sink.log_payload(key, data, t)
            sink.close()
            stream.close()
            return sink.rows

        res = interleaved(
            {"read": read, "decode": read_decode, "convert": convert, "live": live}, args.repeat
        )
        (t_read, n_msgs), (t_dec, n_ok) = res["read"], res["decode"]
        (t_conv, stats), (t_live, _) = res["convert"], res["live"]

    assert isinstance(stats, dict)
    print(f"recording      {what}")
    print(f"messages       {n_msgs} ({n_ok} decode, {n_msgs - n_ok} malformed)")
    print(f"rows logged    {stats['rows']} in {len(stats['sections'])} section(s)")
    print(f"read           {t_read * 1e3:8.1f} ms")
    print(f"read+decode    {t_dec * 1e3:8.1f} ms")
    print(f"convert .rrd   {t_conv * 1e3:8.1f} ms   ({n_msgs / t_conv:,.0f} msg/s)")
    print(f"ratio          {t_conv / t_dec:8.2f}   convert / (read+decode)")
    print(
        f"live path      {t_live * 1e3:8.1f} ms   ({n_msgs / t_live:,.0f} msg/s, "
        "log_payload one by one, flush every 0.5 s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
