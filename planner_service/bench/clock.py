"""Clocks and ceilings of the latency harness: device names, statistics, and the hardware ceilings measured in
the same run (a matmul peak in the weight dtype, a copy bandwidth) that each stage is held against.

The stage clock itself is the planner's (`planner_service.clock`), re-exported here, so a benchmark reads time
exactly as the service does. What it does not know: the model, the paths, the report.
"""

from __future__ import annotations

import math
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch

from planner_service.clock import StageClock, sync, time_ms  # noqa: F401  (the one clock, re-exported)


def device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_model()} ({torch.get_num_threads()} threads)"


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ('AMD EPYC ...'), else the platform's word for it."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_slug(device: torch.device | str) -> str:
    """Short file-name form: 'cpu', 'h100', 'h200', ..."""
    device = torch.device(device)
    if device.type != "cuda":
        return "cpu"
    name = torch.cuda.get_device_name(device).lower()
    for tag in ("h200", "h100", "h800", "h20", "a100", "l40s", "l4"):
        if tag in name:
            return tag
    return name.replace(" ", "-")


def stats(samples: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(samples), "std": statistics.pstdev(samples) if len(samples) > 1 else 0.0,
            "median": statistics.median(samples), "min": min(samples), "n": len(samples)}


def _best_ms(fn: Callable[[], Any], device: torch.device, iters: int) -> float:
    fn()
    fn()
    best = math.inf
    for _ in range(iters):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        best = min(best, (time.perf_counter() - t0) * 1e3)
    return best


@torch.no_grad()
def matmul_peak_flops(device: torch.device | str, dtype: torch.dtype, n: int | None = None, iters: int = 5) -> float:
    """Best achieved FLOP/s of a square matmul in `dtype`: the ceiling of compute-bound stages."""
    device = torch.device(device)
    n = n or (8192 if device.type == "cuda" else 2048)
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n**3 / (_best_ms(lambda: a @ b, device, iters) / 1e3)


@torch.no_grad()
def memory_bandwidth(device: torch.device | str, mbytes: int | None = None, iters: int = 5) -> float:
    """Best achieved bytes/s of a large copy (read + write counted): the ceiling of weight-bound stages."""
    device = torch.device(device)
    mbytes = mbytes or (2048 if device.type == "cuda" else 512)
    src = torch.ones(mbytes * 2**20, dtype=torch.uint8, device=device)
    dst = torch.empty_like(src)
    return 2 * src.numel() / (_best_ms(lambda: dst.copy_(src), device, iters) / 1e3)

