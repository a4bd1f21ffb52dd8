"""If the twin's processing loop itself dies (issue 16, point 2): one last status says
``loop_failed``, the status ticker stops (no frozen counters after it) and ``hqm twin`` exits 1.

A real ``hqm twin`` process and a real zenoh session on a private loopback port. FAULT
INJECTION: the process is started through a two-line wrapper that replaces
``TwinService._acked`` — which the loop calls after each batch of samples, outside the
per-sample ``try`` of ``TwinCore.handle`` — by one that raises once 5 samples are handled.
Nothing else is patched.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

from hqm_twin.bus.session import BusOptions, free_port, open_session
from hqm_twin.twin.messages import Obs, Status, decode
from zenoh_util import Collector

INJECT = """
import sys
from hqm_twin.bus import twin_service
from hqm_twin.cli import main

real = twin_service.TwinService._acked
calls = [0]

def acked(self, n=1):  # FAULT INJECTION: the loop itself dies once 5 samples are handled
    calls[0] += n
    if calls[0] >= 5:
        raise RuntimeError(f"injected: the loop's per-batch tick failed after {calls[0]} samples")
    real(self, n)

twin_service.TwinService._acked = acked
sys.exit(main(sys.argv[1:]))
"""


def _obs(seq: int) -> bytes:
    return Obs("death-run", "s1", seq, seq, 1.0, a=1, b=0, m=5, n=0, l=4, v_free_kmh=100.0,
               L_m=1000.0).encode()  # fmt: skip


def test_loop_death_says_so_once_stops_the_ticker_and_exits_1() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    twin = subprocess.Popen(
        [sys.executable, "-c", INJECT, "twin", "--listen", ep, "--status-interval", "0.1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "CI": "1"},
    )
    try:
        with open_session(BusOptions(connect=(ep,))) as s:
            status = Collector(s, "hqm/_twin/status")
            assert status.wait(lambda xs: len(xs) >= 2, timeout=30), "no status from the twin"
            for seq in range(20):
                s.put("hqm/s1/obs", _obs(seq))
            rc = twin.wait(timeout=30)
            time.sleep(0.5)  # anything the dead twin might still have said
            statuses = [decode(p, expected="status") for p in status.of("/status")]
            status.close()
    finally:
        if twin.poll() is None:
            twin.kill()
        out, err = twin.communicate(timeout=30)
    assert rc == 1, (out, err)
    assert all(isinstance(x, Status) for x in statuses)
    failed = [x for x in statuses if x.events.get("loop_failed")]
    assert len(failed) == 1, [(x.seq, x.events) for x in statuses]
    assert statuses[-1] is failed[0]  # the last one: the ticker stopped, no frozen counters
    m = re.search(r"tick failed after (\d+) samples", err)
    assert m is not None, err
    assert failed[0].accepted == int(m.group(1)) >= 5, failed[0]  # what was handled, counted
    assert failed[0].received >= failed[0].accepted, failed[0]
    assert "the processing loop failed: RuntimeError: injected" in err, err
    assert "twin loop failed" in err  # logged with its traceback
