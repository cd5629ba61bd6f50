"""The stage clock: the one way the planner, the engine's checks and every benchmark read time.

`StageClock` times consecutive stages of one run: `start()`, then `mark(stage)` closes the stage that ran since
the previous mark (a stage may recur: "other" before and after the model), `read()` returns milliseconds per
stage plus "total" (first mark to last). On a CUDA device the marks are CUDA events recorded in stream order,
so timing never stalls the run, and `read()` synchronizes once; on a CPU they are `time.perf_counter()`.
`time_ms` times a whole callable with the same clock (warm-up calls excluded).

What it does not know: which stages exist (config.STAGES names the planner's), models, devices beyond
"CUDA or not".
"""

from __future__ import annotations

import time
from typing import Any, Callable

import torch


def sync(device: torch.device | str) -> None:
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class StageClock:
    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self._marks: list[tuple[str | None, Any]] = []

    def _now(self):
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def start(self) -> None:
        self._marks = [(None, self._now())]

    def mark(self, stage: str) -> None:
        self._marks.append((stage, self._now()))

    def read(self) -> dict[str, float]:
        """ms per stage (recurring stages summed) and 'total'; synchronizes the device once."""
        sync(self.device)
        elapsed = (lambda a, b: a.elapsed_time(b)) if self.cuda else (lambda a, b: (b - a) * 1e3)
        out: dict[str, float] = {}
        for (_, a), (stage, b) in zip(self._marks[:-1], self._marks[1:]):
            out[stage] = out.get(stage, 0.0) + elapsed(a, b)
        out["total"] = elapsed(self._marks[0][1], self._marks[-1][1])
        return out


def time_ms(fn: Callable[[], Any], device: torch.device | str, warmup: int = 2, iters: int = 5) -> list[float]:
    """Milliseconds of fn() per call on the stage clock, after `warmup` untimed calls."""
    clock = StageClock(device)
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        clock.start()
        fn()
        clock.mark("run")
        out.append(clock.read()["run"])
    return out
