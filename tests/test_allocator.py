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
print(int(took), (peak - rss()) // 2**20)
"""


def _probe(retain: str) -> tuple[int, int]:
    env = {**os.environ, "PLANNER_MALLOC_RETAIN": retain}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    took, released_mib = out.stdout.split()
    return int(took), int(released_mib)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_large_blocks_stay_resident_for_reuse_unless_switched_off():
    took, released = _probe("1")
    assert took == 1 and released < 16  # kept in the heap: the next plan reuses it without page faults
    took, released = _probe("0")
    assert took == 0 and released > 200  # glibc's default: unmapped at once
