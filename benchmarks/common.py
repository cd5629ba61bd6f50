"""Shared pieces of the benchmarks: device clocks, hardware ceilings measured in the same run, result files.

A benchmark compares its stages against ceilings it measures itself (a bf16/fp32 matmul peak, a memory
bandwidth), because these machines are shared and noisy: ratios measured in one run are what we report.
Results go to `benchmarks/results/<name>.json` and `<name>.md`; the last line a benchmark prints is one JSON object.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu-{platform.machine()}-{torch.get_num_threads()}threads"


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


def sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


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


def stats(samples: list[float]) -> dict[str, float]:
    return {
        "median": statistics.median(samples),
        "mean": statistics.fmean(samples),
        "std": statistics.pstdev(samples) if len(samples) > 1 else 0.0,
        "min": min(samples),
        "n": len(samples),
    }


@torch.no_grad()
def matmul_peak_flops(device: torch.device | str, dtype: torch.dtype, n: int | None = None, iters: int = 5) -> float:
    """Best achieved FLOP/s of a square matmul: the ceiling each compute-bound stage is held against."""
    device = torch.device(device)
    n = n or (8192 if device.type == "cuda" else 2048)
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    best = min(time_ms(lambda: a @ b, device, warmup=2, iters=iters))
    return 2 * n**3 / (best / 1e3)


@torch.no_grad()
def memory_bandwidth(device: torch.device | str, mbytes: int | None = None, iters: int = 5) -> float:
    """Best achieved bytes/s of a large device copy (read + write counted): the floor of weight-bound stages."""
    device = torch.device(device)
    mbytes = mbytes or (2048 if device.type == "cuda" else 512)
    src = torch.empty(mbytes * 2**20, dtype=torch.uint8, device=device).fill_(1)
    dst = torch.empty_like(src)
    best = min(time_ms(lambda: dst.copy_(src), device, warmup=2, iters=iters))
    return 2 * src.numel() / (best / 1e3)


def write_results(name: str, payload: dict[str, Any], markdown: str) -> Path:
    """Write results/<name>.json and results/<name>.md; return the JSON path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"name": name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M:%S"), **payload}
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    (RESULTS / f"{name}.md").write_text(markdown.rstrip() + "\n")
    return path


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
