"""Shared pieces of the benchmarks: the planner's stage clock, hardware ceilings measured in the same run, result files.

A benchmark compares its stages against ceilings it measures itself (a bf16/fp32 matmul peak, a memory
bandwidth), because these machines are shared and noisy: ratios measured in one run are what we report.
The clock, device names, ceilings and statistics are the latency harness's own (`planner_service.bench.clock`,
whose stage clock is the planner's), so every benchmark times the way the service does. Results go to
`benchmarks/results/<name>.json` and `<name>.md` only when asked (`--save`, or `--out DIR`: `add_output_flags`);
the last line a benchmark prints is one JSON object. Result names are `<what>-<machine>-<preset>-<dtype>[-variant]`
(`result_name`; benchmarks/results/index.md lists them).
"""

from __future__ import annotations

import argparse
import json
import time
from functools import cache
from pathlib import Path
from typing import Any

import torch

from planner_service.bench.clock import (  # noqa: F401  (re-exported for the benchmark scripts)
    StageClock, device_name, device_slug, matmul_peak_flops, memory_bandwidth, stats, sync, time_ms)
from planner_service.bench.report import md_table  # noqa: F401

RESULTS = Path(__file__).resolve().parent / "results"


@cache
def machine_slug(device: torch.device | str = "cpu") -> str:
    """The machine in a result's name: a GPU's tag ('h100', ...), or for a CPU the best kernels torch runs there
    ('cpu-avx2', 'cpu-avx512', 'cpu-amx' where the CPU has AMX tiles), since that decides the dtype and the figures."""
    if torch.device(device).type != "cpu":
        return device_slug(device)
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    if "amx_bf16" in flags:
        return "cpu-amx"
    capability = torch.backends.cpu.get_cpu_capability()  # "AVX2", "AVX512", "DEFAULT", ...
    return "cpu" if capability in ("DEFAULT", "NO AVX") else f"cpu-{capability.lower()}"


def result_name(what: str, device: torch.device | str, *parts: str | None) -> str:
    """`<what>-<machine>-<preset>-<dtype>[-variant]`: the parts given, empty ones left out."""
    return "-".join([what, machine_slug(device), *(str(p) for p in parts if p)])


def add_output_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--save", action="store_true", help=f"write the results to {RESULTS}")
    p.add_argument("--out", default=None, help="write the results to this folder instead")


def write_results(name: str, payload: dict[str, Any], markdown: str, args: argparse.Namespace | None = None,
                  ) -> Path | None:
    """Write <folder>/<name>.json and .md when args asks for it (--save: results/, --out DIR), else nothing and
    return None. Without args the caller has decided: results/."""
    if args is not None and not (getattr(args, "save", False) or getattr(args, "out", None)):
        return None
    folder = Path(args.out) if getattr(args, "out", None) else RESULTS
    folder.mkdir(parents=True, exist_ok=True)
    payload = {"name": name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M:%S"), **payload}
    path = folder / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    (folder / f"{name}.md").write_text(markdown.rstrip() + "\n")
    return path
