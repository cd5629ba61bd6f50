"""Shared pieces of the benchmarks: device clocks, hardware ceilings measured in the same run, result files.

A benchmark compares its stages against ceilings it measures itself (a bf16/fp32 matmul peak, a memory
bandwidth), because these machines are shared and noisy: ratios measured in one run are what we report.
The device names, ceilings and statistics are the latency harness's own (`planner_service.bench`), so
every benchmark holds its stages against the same measurements. Results go to
`benchmarks/results/<name>.json` and `<name>.md`; the last line a benchmark prints is one JSON object.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import torch

from planner_service import bench

RESULTS = Path(__file__).resolve().parent / "results"


def _device(device: torch.device | str) -> torch.device:
    return torch.device(device)


def device_name(device: torch.device | str) -> str:
    return bench.device_name(_device(device))


def device_slug(device: torch.device | str) -> str:
    """Short file-name form: 'cpu', 'h100', 'h200', ..."""
    return bench.device_slug(_device(device))


def sync(device: torch.device | str) -> None:
    bench.sync(_device(device))


def time_ms(fn: Callable[[], Any], device: torch.device | str, warmup: int = 2, iters: int = 5) -> list[float]:
    """Wall-clock milliseconds of fn() per call, device synchronized before each clock read."""
    for _ in range(warmup):
        fn()
    sync(device)
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


stats = bench.stats
md_table = bench.md_table


def matmul_peak_flops(device: torch.device | str, dtype: torch.dtype, n: int | None = None, iters: int = 5) -> float:
    """Best achieved FLOP/s of a square matmul: the ceiling each compute-bound stage is held against."""
    return bench.matmul_peak_flops(_device(device), dtype, n, iters)


def memory_bandwidth(device: torch.device | str, mbytes: int | None = None, iters: int = 5) -> float:
    """Best achieved bytes/s of a large device copy (read + write counted): the floor of weight-bound stages."""
    return bench.memory_bandwidth(_device(device), mbytes, iters)


def write_results(name: str, payload: dict[str, Any], markdown: str) -> Path:
    """Write results/<name>.json and results/<name>.md; return the JSON path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"name": name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M:%S"), **payload}
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    (RESULTS / f"{name}.md").write_text(markdown.rstrip() + "\n")
    return path

