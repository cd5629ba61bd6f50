"""Builds and loads the hand-written AVX2 kernels (`cpu_kernels.c`): compiled once per machine with the system C
compiler, loaded with ctypes.

The library lands in PLANNER_KERNEL_DIR (default `$XDG_CACHE_HOME/planner_service`, else `~/.cache/planner_service`),
named by a digest of the source and the flags, so a changed kernel is rebuilt and a built one is loaded in
milliseconds, with no compiler needed then. `python -m planner_service.kernels` builds it ahead (the Docker
image does, then drops the compiler). Where the CPU is not AVX2 (`supported`: on AVX512 and AMX CPUs, where the
kernels were never measured, oneDNN and torch's attention stay), there is no C compiler, the build fails or the cache
folder cannot be written, `library()` is None (logged once) and the model keeps torch's ops: the same results to
float32 rounding."""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("cpu_kernels.c")
# Loops and functions aligned to cache lines: the GEMM's inner loops otherwise land where the rest of the file puts
# them, and an unrelated edit elsewhere moved a step's GEMMs by up to 1.1x (benchmarks/results/levers-cpu.md).
FLAGS = ("-O3", "-mavx2", "-mfma", "-falign-functions=64", "-falign-loops=64", "-fopenmp", "-fPIC", "-shared")
BUILD_TIMEOUT_S = 120


def cache_dir() -> Path:
    if os.environ.get("PLANNER_KERNEL_DIR"):
        return Path(os.environ["PLANNER_KERNEL_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "planner_service"


def supported() -> bool:
    """An x86-64 CPU whose best kernels torch runs are AVX2 (AVX2 + FMA, no AVX512)."""
    return platform.machine() in ("x86_64", "AMD64") and torch.backends.cpu.get_cpu_capability() == "AVX2"


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def library_path() -> Path:
    """Where the kernel built from this source with these flags lives (or will)."""
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(FLAGS).encode()).hexdigest()[:16]
    return cache_dir() / f"cpu_kernels-{digest}.so"


def build(cc: str, path: Path) -> None:
    """Compile the kernel to path, atomically: a half-written library is never loaded, and two processes building
    at once each write their own file before the rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp], check=True, capture_output=True, text=True,
                       timeout=BUILD_TIMEOUT_S)
        os.chmod(tmp, 0o755)  # readable by every user: an image builds it as root and serves as another
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.cache
def library() -> ctypes.CDLL | None:
    """The kernel, built here on first use where it is not yet, or None where it cannot run (why is logged once)."""
    if not supported():
        return None
    path = library_path()
    try:
        if not path.exists():
            cc = compiler()
            if cc is None:
                log.warning("no C compiler (cc, gcc or $CC) to build %s: the action steps stay on torch's kernels",
                            SOURCE.name)
                return None
            build(cc, path)
        lib = ctypes.CDLL(str(path))
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", None) or e
        log.warning("building or loading %s failed, the action steps stay on torch's kernels: %s", path, detail)
        return None
    ptr, long = ctypes.c_void_p, ctypes.c_long
    lib.cpu_gemm_small_m.argtypes = [ptr, long, ptr, ptr, ptr, long, long, long, ctypes.c_int]
    lib.cpu_gemm_small_m.restype = None
    lib.cpu_gemm_small_m_bf16.argtypes = lib.cpu_gemm_small_m.argtypes
    lib.cpu_gemm_small_m_bf16.restype = None
    lib.cpu_attention_few_queries.argtypes = [*[ptr, long, long, long] * 4, ptr, *[long] * 5, ctypes.c_float,
                                              ctypes.c_int]
    lib.cpu_attention_few_queries.restype = ctypes.c_int
    cache_strides = [ptr, long, long, long]
    lib.cpu_block_step.argtypes = [ptr, ctypes.c_int, long, long, long, ctypes.c_float, ptr, long, long, ptr, long,
                                   *cache_strides * 2, long, *cache_strides * 2, ptr, long, ctypes.c_int]
    lib.cpu_block_step.restype = ctypes.c_int
    lib.cpu_rms_norm_rows.argtypes = [ptr, ptr, long, long, ptr, ctypes.c_int, ctypes.c_int]
    lib.cpu_rms_norm_rows.restype = None
    return lib


def available() -> bool:
    """Whether the kernels run here (built or loaded for this CPU)."""
    return library() is not None
