"""The action steps' float32 GEMM on an AVX2 CPU: a few rows against a large weight, as one hand-written kernel
(`cpu_gemm.c`), built once per machine with the system C compiler and called through ctypes.

Why: at an action step's 12 rows, oneDNN's and MKL's float32 kernels reach ~45% of a 2-core AVX2 CPU's peak, so a
step ran at 2.6x its weight-read floor; this kernel runs the same GEMMs 1.3-1.9x faster (benchmarks/gemm_small_m.py).

Where it is used: `dit.linear` on CPU float32 inference, few rows, a large weight, and a CPU whose best kernels are
AVX2 (`torch.backends.cpu.get_cpu_capability()`; on AVX512 and AMX CPUs, where it was never measured, oneDNN stays).
Where there is no C compiler, the build fails or the cache folder cannot be written, `library()` is None (logged
once) and `linear` keeps oneDNN's GEMM: the same products to float32 rounding.

The library lands in PLANNER_KERNEL_DIR (default `$XDG_CACHE_HOME/planner_service`, else `~/.cache/planner_service`),
named by a digest of the source and the flags, so a changed kernel is rebuilt and a built one is loaded in
milliseconds, with no compiler needed then. `python -m planner_service.model.cpu_gemm` builds it ahead (the Docker
image does, then drops the compiler).
"""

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
from torch import Tensor

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("cpu_gemm.c")
FLAGS = ("-O3", "-mavx2", "-mfma", "-fopenmp", "-fPIC", "-shared")
BUILD_TIMEOUT_S = 120
# A switch for benchmarks (core.py --fusion-ab, gemm_small_m.py): False routes `dit.linear` back to oneDNN.
ENABLED = True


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
    return cache_dir() / f"cpu_gemm-{digest}.so"


def build(cc: str, path: Path) -> None:
    """Compile the kernel to path, atomically: a half-written library is never loaded, and two processes building
    at once each write their own file before the rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp], check=True, capture_output=True, text=True,
                       timeout=BUILD_TIMEOUT_S)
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
                log.warning("no C compiler (cc, gcc or $CC) to build %s: the action steps' GEMMs stay on oneDNN",
                            SOURCE.name)
                return None
            build(cc, path)
        lib = ctypes.CDLL(str(path))
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", None) or e
        log.warning("building or loading %s failed, the action steps' GEMMs stay on oneDNN: %s", path, detail)
        return None
    fn = lib.cpu_gemm_small_m
    fn.argtypes = [ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                   ctypes.c_long, ctypes.c_long, ctypes.c_long, ctypes.c_int]
    fn.restype = None
    return lib


def available() -> bool:
    return ENABLED and library() is not None


def linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """x @ weight.T + bias for float32 CPU tensors (x: (..., K), weight: (N, K)) with the kernel; `available()`
    must hold. No autograd."""
    n, k = weight.shape
    rows = x.reshape(-1, k)
    if rows.stride(-1) != 1:
        rows = rows.contiguous()
    w = weight if weight.is_contiguous() else weight.contiguous()
    b = None if bias is None else bias.contiguous()
    y = torch.empty(rows.shape[0], n, dtype=torch.float32)  # (M, N)
    library().cpu_gemm_small_m(rows.data_ptr(), rows.stride(0), w.data_ptr(), None if b is None else b.data_ptr(),
                               y.data_ptr(), rows.shape[0], n, k, torch.get_num_threads())
    return y.view(*x.shape[:-1], n)


if __name__ == "__main__":  # build ahead (whatever this CPU is: the library is checked where it is loaded)
    cc = compiler()
    if cc is None:
        raise SystemExit("no C compiler (cc, gcc or $CC)")
    path = library_path()
    build(cc, path)
    print(path)
