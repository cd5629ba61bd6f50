"""The service's model stages against the benchmark's, on the same machine in one run: the code that is timed is the
code that serves.

What it measures, interleaved (one plan at a time, never both at once, so they do not share the CPU/GPU; the
order alternates every round, so the machine's drift and any first/second effect fall on both alike):
1. the service: `planner-service serve` in a subprocess (the real process, settings from flags and
   `PLANNER_ENGINE` in its environment), sequential `/v1/plan` requests of 24 synthetic full-HD JPEGs; per
   request its `timing_ms` (vis_enc, core_gen, other: the planner's own stage clock; decode, queue, total: the
   server's);
2. the benchmark: `planner-service bench`'s action-only path (`planner_service.bench.paths.Pipelines.action`,
   which is `Planner.plan` with its stage timings) on the same checkpoint, device, dtype and engine, in this
   process.
After `--warmup` rounds it runs `--requests` rounds and prints both per stage (median, p90), the ratio of the
medians, and the noise: a 95% bootstrap interval of the model-total ratio, and the same ratio between the
benchmark's own even and odd rounds (two samples of one thing). The two agree within noise when the service /
bench interval holds 1 or the ratio is no further from 1 than the bench's own halves are. The last line printed
is one JSON object; results are written with --save (or --out DIR).

    python -m benchmarks.service_plan                                         # the demo on CPU
    python -m benchmarks.service_plan --requests 5 --warmup 2                 # a short smoke run
    python -m benchmarks.service_plan --checkpoint /tmp/ckpt-5b --device cuda --engine cuda-graph
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager

import httpx

from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results

from planner_service.client import PlannerClient
from planner_service.config import DTYPE_ALIASES, DTYPE_NAMES, ENGINES, STAGES
from planner_service.samples import sample_ego_states, sample_images

log = logging.getLogger("bench.service_plan")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _summary(values: list[float]) -> dict:
    q = sorted(values)
    return {"median": statistics.median(q), "p90": q[min(len(q) - 1, int(0.9 * len(q)))], "n": len(q)}


def _ratio_interval(a: list[float], b: list[float], draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% bootstrap interval of median(a) / median(b), each resampled on its own."""
    rng = random.Random(seed)
    r = sorted(statistics.median(rng.choices(a, k=len(a))) / statistics.median(rng.choices(b, k=len(b)))
               for _ in range(draws))
    return r[int(0.025 * draws)], r[int(0.975 * draws) - 1]


@contextmanager
def running_service(args, checkpoint: str):
    """A `planner-service serve` subprocess, ready; yields its client and model card."""
    port = _port()
    cmd = [sys.executable, "-m", "planner_service.cli", "serve", "--checkpoint", checkpoint, "--port", str(port),
           "--device", args.device, "--log-level", "warning", "--default-timeout-ms", "60000"]
    if args.dtype:
        cmd += ["--dtype", args.dtype]
    env = {**os.environ, "PLANNER_ENGINE": args.engine, "PLANNER_MAX_TIMEOUT_MS": "600000"}
    proc = subprocess.Popen(cmd, env=env)
    try:
        with PlannerClient(f"http://127.0.0.1:{port}", timeout=600) as c:
            deadline = time.monotonic() + args.start_timeout_s
            while True:
                try:
                    if c.ready():
                        break
                except httpx.TransportError:  # not listening yet
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"the service did not become ready (exit code {proc.poll()})")
                time.sleep(0.5)
            yield c, c.model()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)


def measure(args, checkpoint: str) -> dict:
    from planner_service.bench.paths import Pipelines
    from planner_service.planner import Planner

    images, ego = sample_images(), sample_ego_states()
    service_runs, bench_runs = [], []
    with running_service(args, checkpoint) as (client, card):
        planner = Planner.from_checkpoint(checkpoint, args.device, args.dtype, engine=args.engine)
        planner.warm_up(1)
        pipes = Pipelines(planner, batch=1)

        def service_plan(i: int) -> dict:
            return client.plan(images, ego, seed=i, timeout_ms=600000).timing_ms.model_dump()

        for i in range(args.warmup + args.requests):
            if i % 2 == 0:  # the order alternates, so neither side is always first
                s, b = service_plan(i), pipes.action()
            else:
                b, s = pipes.action(), service_plan(i)
            if i >= args.warmup:
                service_runs.append(s)
                bench_runs.append(b)
        bench_card = planner.card()
    keys = [*STAGES, "decode", "queue", "total"]
    return {
        "service": {"model": card, "stages": {k: _summary([r[k] for r in service_runs]) for k in keys},
                    "model_total": _summary([sum(r[k] for k in STAGES) for r in service_runs]),
                    "model_totals": [sum(r[k] for k in STAGES) for r in service_runs]},
        "bench": {"card": bench_card, "stages": {k: _summary([r[k] for r in bench_runs]) for k in STAGES},
                  "model_total": _summary([r["total"] for r in bench_runs]),
                  "model_totals": [r["total"] for r in bench_runs]},
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, choices=[*DTYPE_NAMES, *DTYPE_ALIASES])
    p.add_argument("--engine", default="eager", choices=ENGINES)
    p.add_argument("--requests", type=int, default=40, help="measured rounds (one service plan + one bench plan)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--start-timeout-s", type=float, default=900)
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from planner_service.checkpoint import default_checkpoint_dir

    checkpoint = str(args.checkpoint or default_checkpoint_dir())
    runs = measure(args, checkpoint)
    service, bench = runs["service"], runs["bench"]
    s_tot, b_tot = service.pop("model_totals"), bench.pop("model_totals")
    ratio = service["model_total"]["median"] / bench["model_total"]["median"]
    interval = _ratio_interval(s_tot, b_tot)
    halves = statistics.median(b_tot[0::2]) / statistics.median(b_tot[1::2])
    within = interval[0] <= 1.0 <= interval[1] or abs(ratio - 1) <= abs(halves - 1)
    rows = []
    for k in (*STAGES, "model_total"):
        s = service["model_total"] if k == "model_total" else service["stages"][k]
        b = bench["model_total"] if k == "model_total" else bench["stages"][k]
        rows.append([k, f"{s['median']:.1f}", f"{s['p90']:.1f}", f"{b['median']:.1f}", f"{b['p90']:.1f}",
                     f"{s['median'] / b['median']:.3f}"])
    served_engine = service["model"].get("engine", "not reported by this server")
    payload = {"device": device_name(args.device), "checkpoint": checkpoint, "engine": args.engine,
               "served_engine": served_engine, "requests": args.requests, "warmup": args.warmup,
               "model_total_ratio": ratio, "model_total_ratio_95": list(interval), "bench_halves_ratio": halves,
               "agree_within_noise": within, "service": service, "bench": bench,
               "service_model_totals": s_tot, "bench_model_totals": b_tot}
    md = "\n".join([
        f"# Service vs benchmark, `{service['model'].get('name')}` on {payload['device']}", "",
        f"Engine asked {args.engine} (served: {served_engine}); {args.requests} rounds after {args.warmup} warm-up, "
        "each one service request and one bench action-path plan, interleaved (the order alternates every round). "
        "ms.", "",
        md_table(["stage", "service median", "service p90", "bench median", "bench p90", "service / bench"], rows),
        "", f"Model total, service / bench: {ratio:.3f} (95% bootstrap interval {interval[0]:.3f}-{interval[1]:.3f}); "
        f"the bench against itself (even / odd rounds): {halves:.3f}. Agree within noise: {within}.", "",
        f"Outside the model (service only): decode {service['stages']['decode']['median']:.1f}, queue "
        f"{service['stages']['queue']['median']:.1f}, request total {service['stages']['total']['median']:.1f} ms "
        "(medians)."])
    card = service["model"]
    write_results(result_name("service-plan", args.device, card.get("preset"), card.get("dtype"), args.engine), payload,
                  md, args)
    print(md)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
