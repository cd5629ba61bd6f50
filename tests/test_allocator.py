"""The host allocator setting: freed large blocks stay in the process for reuse, and the switch turns it off."""

import os
import subprocess
import sys

import pytest

PROBE = """
import numpy as np
from planner_service.allocator import retain_freed_memory
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
took = retain_freed_memory()
assert retain_freed_memory() == took  # once per process
x = np.ones(256 * 2**20, np.uint8)  # a block glibc would otherwise mmap and unmap
peak = rss()
del x
released = (peak - rss()) // 2**20
import resource, threading
def plan_like(faults):  # the service plans on a worker thread: the same blocks allocated and freed per plan
    sizes = [int(m * 2**20) for m in (1, 3, 7, 12, 20, 29, 29, 5, 2, 16)]
    for _ in range(3):
        before, live = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt, []
        for size in sizes:
            live.append(np.ones(size, np.uint8))
            if len(live) > 3:
                live.pop(0)
        del live
        faults.append(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before)
faults = []
t = threading.Thread(target=plan_like, args=(faults,))
t.start()
t.join()
print(int(took), released, max(faults[1:]))
"""


def _probe(retain: str) -> tuple[int, int, int]:
    env = {**os.environ, "PLANNER_MALLOC_RETAIN": retain}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    took, released_mib, thread_faults = map(int, out.stdout.split())
    return took, released_mib, thread_faults


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_large_blocks_stay_resident_for_reuse_unless_switched_off():
    took, released, thread_faults = _probe("1")
    assert took == 1 and released < 16  # kept in the heap: the next plan reuses it without page faults
    assert thread_faults < 100  # and on a worker thread too (one arena for all threads: no heap to unmap)
    took, released, thread_faults = _probe("0")
    assert took == 0 and released > 200 and thread_faults > 1000  # glibc's default: unmapped at once
