"""The host allocator: keep freed memory for reuse, as a GPU caching allocator does.

Every VAE chunk allocates activation buffers of tens to hundreds of MB. glibc serves blocks that large with mmap
and gives them back to the OS on free, so every plan page-faults them in again; beside 10 GB of resident DiT
weights that cost the 5B encode 9.3 s against 6.0 s with freed memory kept (benchmarks/results/levers-cpu.md).
`retain_freed_memory()` turns it off once per process: no mmap for large blocks, no trimming of the heap's top,
and one arena for all threads. The last matters because the service plans on a worker thread: a thread's own
arena grows in 64 MiB heaps that glibc unmaps as soon as they are empty, whatever the trim threshold, so a
worker-thread plan of the demo faulted ~13,000 pages and took 1.34x a main-thread one on a 2-core AVX2 CPU; with
one arena, 0 faults and 1.00x (benchmarks/experiments/worker_thread.py, benchmarks/results/experiments/worker-thread-cpu-avx2-demo-float32*.md).
Call it before the process starts its threads (the app and the CLI do; the Planner does too, for library use).
Resident memory then stays at its peak after warm-up instead of rising and falling every plan.

It is the same as `MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=<large> MALLOC_ARENA_MAX=1` in the environment, set
from code so that every process that plans (the service, its Ray replicas, `planner-service bench`, the
benchmarks) runs on the same allocator. `PLANNER_MALLOC_RETAIN=0` keeps glibc's defaults; where libc is not glibc
it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8  # glibc's mallopt parameters (malloc.h)
_TRIM_NEVER = 2**31 - 1  # mallopt takes an int: bytes above the heap's top kept before trimming
_state: bool | None = None


def retain_freed_memory() -> bool:
    """Keep freed blocks in the heap for reuse (once per process). True when glibc took the setting."""
    global _state
    if _state is not None:
        return _state
    _state = False
    if os.environ.get("PLANNER_MALLOC_RETAIN", "1") == "0":
        return _state
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        libc = None
    if libc is None or not hasattr(libc, "gnu_get_libc_version"):  # musl, macOS: their own allocators
        return _state
    _state = (bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, _TRIM_NEVER))
              and bool(libc.mallopt(M_ARENA_MAX, 1)))
    log.debug("glibc keeps freed memory for reuse: %s", _state)
    return _state
