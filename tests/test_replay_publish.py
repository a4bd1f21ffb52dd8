"""``hqm replay --publish`` paced by simulated time, with --loop and a key prefix."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh
from hqm_twin.bus import session as bus
from hqm_twin.replay.verb import publish, remap_key
from zenoh_util import loopback_pair

GOLDEN = Path(__file__).parent / "golden" / "run.mcap"  # 180 simulated s, 0.5 s of log time


class Stamped:
    def __init__(self, session, key_expr: str) -> None:
        self.got: list[tuple[str, float]] = []
        self.cv = threading.Condition()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, s) -> None:
        with self.cv:
            self.got.append((str(s.key_expr), time.monotonic()))
            self.cv.notify_all()

    def wait(self, n: int, timeout: float = 30.0) -> bool:
        with self.cv:
            return self.cv.wait_for(lambda: len(self.got) >= n, timeout)


def test_rate_is_simulated_seconds_per_second_and_prefix_keeps_apart() -> None:
    listen, connect = loopback_pair()
    with zenoh.open(bus.make_config(listen)) as s_sub, zenoh.open(bus.make_config(connect)) as s:
        replayed = Stamped(s_sub, "replay/**")
        live = Stamped(s_sub, "hqm/**")
        # 180 simulated seconds at 60 simulated s per s: about 3 s (the recording's own log
        # times span 0.5 s: pacing by them would take 0.05 s)
        r = publish(s, GOLDEN, rate=60.0, topics=["hqm/*/obs"], remap=[("hqm", "replay")])
        assert r["sent"] == 180
        assert replayed.wait(180)
        obs = [t for k, t in replayed.got if k == "replay/stationary/obs"]
        assert len(obs) == 180
        span = obs[-1] - obs[0]
        assert 179 / 60 * 0.9 < span < 179 / 60 + 1.5, span
        assert not live.got  # nothing on hqm/**: a live twin beside it sees nothing


def test_the_wait_for_a_late_subscriber_does_not_burst_the_first_samples() -> None:
    # the subscriber comes 1 s after the replay starts: the schedule starts when it matches, so
    # the first simulated second (60 samples at rate 60) is not put out in one burst
    listen, connect = loopback_pair()
    with zenoh.open(bus.make_config(listen)) as s_sub, zenoh.open(bus.make_config(connect)) as s:
        holder: list[Stamped] = []
        timer = threading.Timer(1.0, lambda: holder.append(Stamped(s_sub, "hqm/*/obs")))
        timer.start()
        r = publish(s, GOLDEN, rate=60.0, topics=["hqm/*/obs"])
        timer.join()
        assert r["sent"] == 180
        assert holder[0].wait(180)
        obs = [t for _, t in holder[0].got]
        assert len(obs) == 180
        span = obs[-1] - obs[0]
        assert 179 / 60 * 0.9 < span < 179 / 60 + 1.5, span
        first_second = obs[59] - obs[0]
        assert first_second > 59 / 60 * 0.8, first_second


def test_loop_starts_again_until_stopped() -> None:
    listen, connect = loopback_pair()
    with zenoh.open(bus.make_config(listen)) as s_sub, zenoh.open(bus.make_config(connect)) as s:
        got = Stamped(s_sub, "hqm/*/obs")
        stop = threading.Event()

        def stopper() -> None:
            got.wait(400, timeout=60)
            stop.set()

        th = threading.Thread(target=stopper)
        th.start()
        r = publish(s, GOLDEN, rate=None, topics=["hqm/*/obs"], loop=True, stop=stop)
        th.join()
        assert r["passes"] >= 3 and r["sent"] >= 400


def test_remap_rewrites_whole_leading_chunks_only() -> None:
    rules = [("hqm", "replay")]
    assert remap_key("hqm/s1/obs", rules) == "replay/s1/obs"
    assert remap_key("hqmx/s1/obs", rules) == "hqmx/s1/obs"
    assert remap_key("hqm/s1/obs", [("hqm/s1", "hqm/s1-replay")]) == "hqm/s1-replay/obs"


def test_recorder_can_give_mcap_tools_the_simulated_timeline(tmp_path: Path) -> None:
    from hqm_twin.recorder.service import Recorder
    from hqm_twin.replay.reader import open_recording

    listen, connect = loopback_pair()
    out = tmp_path / "sim.mcap"
    with zenoh.open(bus.make_config(listen)) as s_rec, zenoh.open(bus.make_config(connect)) as s:
        rec = Recorder(s_rec, out, sim_publish_time=True).start()
        publish(s, GOLDEN, rate=None, topics=["hqm/*/obs"])
        assert rec.wait_for({"hqm/stationary/obs": 180}, timeout=30)
        rec.stop()
    msgs = list(open_recording(out).messages())
    assert [m.publish_time_ns for m in msgs] == [t * 1_000_000_000 for t in range(180)]
    assert all(m.log_time_ns > 1e18 for m in msgs)  # log time stays the wall clock
