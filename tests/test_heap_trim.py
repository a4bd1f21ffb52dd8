"""bus.session.release_free_heap: the C heap's free pages leave the RSS, live memory stays."""

from __future__ import annotations

from pathlib import Path

import pytest
from hqm_twin.bus import session as bus


def _rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    pytest.skip("no /proc/self/status")


def test_freed_heap_pages_leave_the_rss() -> None:
    if not bus.release_free_heap():
        pytest.skip("not glibc: release_free_heap is a no-op")
    # 600 x 100 kB, each under glibc's mmap threshold (128 kB): in the heap, zeroed (resident);
    # the last one kept, so that the free ones are a hole below it that free() never trims
    blocks = [bytearray(100_000) for _ in range(600)]
    keep = blocks[-1]
    del blocks
    before = _rss_kb()
    assert bus.release_free_heap()
    after = _rss_kb()
    assert before - after > 30_000, (before, after)  # most of the ~59 MB freed
    assert keep == bytearray(100_000)  # what is still allocated is untouched
