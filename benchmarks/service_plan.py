"""The service's model stages against the benchmark's, on the same machine in one run: the code that is timed is the
code that serves.

What it measures, one after the other (never both at once, so they do not share the CPU/GPU):
1. the service: `planner-service serve` in a subprocess (the real process, settings from flags and
   `PLANNER_ENGINE` in its environment), `--warmup` then `--requests` sequential `/v1/plan` requests of 24
   synthetic full-HD JPEGs; per request its `timing_ms` (vis_enc, core_gen, other: the planner's own stage
   clock; decode, queue, total: the server's);
2. the benchmark: `planner-service bench`'s action-only path (`planner_service.bench.paths.Pipelines.action`,
   which is `Planner.plan` with its stage timings) on the same checkpoint, device, dtype and engine.
It prints both per stage (median, p90) and their ratio. The last line printed is one JSON object; results are
written with --save (or --out DIR).

    python benchmarks/service_plan.py                                         # the demo on CPU
    python benchmarks/service_plan.py --requests 5 --warmup 2                 # a short smoke run
    python benchmarks/service_plan.py --checkpoint /tmp/ckpt-5b --device cuda --engine cuda-graph
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_output_flags, device_name, md_table, write_results  # noqa: E402

from planner_service.client import PlannerClient  # noqa: E402
from planner_service.config import DTYPE_ALIASES, DTYPE_NAMES, ENGINES, STAGES  # noqa: E402
from planner_service.samples import sample_ego_states, sample_images  # noqa: E402

log = logging.getLogger("bench.service_plan")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _summary(values: list[float]) -> dict:
    q = sorted(values)
    return {"median": statistics.median(q), "p90": q[min(len(q) - 1, int(0.9 * len(q)))], "n": len(q)}


def time_service(args, checkpoint: str) -> dict:
    port = _port()
    cmd = [sys.executable, "-m", "planner_service.cli", "serve", "--checkpoint", checkpoint, "--port", str(port),
           "--device", args.device, "--log-level", "warning", "--default-timeout-ms", "60000"]
    if args.dtype:
        cmd += ["--dtype", args.dtype]
    env = {**os.environ, "PLANNER_ENGINE": args.engine, "PLANNER_MAX_TIMEOUT_MS": "600000"}
    proc = subprocess.Popen(cmd, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        with PlannerClient(url, timeout=600) as c:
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
            card = c.model()
            images, ego = sample_images(), sample_ego_states()
            runs = []
            for i in range(args.warmup + args.requests):
                r = c.plan(images, ego, seed=i, timeout_ms=600000)
                if i >= args.warmup:
                    runs.append(r.timing_ms.model_dump())
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    keys = [*STAGES, "decode", "queue", "total"]
    return {"model": card, "stages": {k: _summary([r[k] for r in runs]) for k in keys},
            "model_total": _summary([sum(r[k] for k in STAGES) for r in runs])}


def time_bench(args, checkpoint: str) -> dict:
    from planner_service.bench.paths import Pipelines
    from planner_service.planner import Planner

    planner = Planner.from_checkpoint(checkpoint, args.device, args.dtype, engine=args.engine)
    planner.warm_up(1)
    pipes = Pipelines(planner, batch=1)
    for _ in range(args.warmup):
        pipes.action()
    runs = [pipes.action() for _ in range(args.requests)]
    return {"card": planner.card(), "stages": {k: _summary([r[k] for r in runs]) for k in STAGES},
            "model_total": _summary([r["total"] for r in runs])}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, choices=[*DTYPE_NAMES, *DTYPE_ALIASES])
    p.add_argument("--engine", default="eager", choices=ENGINES)
    p.add_argument("--requests", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--start-timeout-s", type=float, default=900)
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from planner_service.checkpoint import default_checkpoint_dir

    checkpoint = str(args.checkpoint or default_checkpoint_dir())
    service = time_service(args, checkpoint)
    log.info("service: %s", json.dumps(service["stages"]))
    bench = time_bench(args, checkpoint)
    log.info("bench: %s", json.dumps(bench["stages"]))
    rows = []
    for k in (*STAGES, "model_total"):
        s = service["model_total"] if k == "model_total" else service["stages"][k]
        b = bench["model_total"] if k == "model_total" else bench["stages"][k]
        rows.append([k, f"{s['median']:.1f}", f"{s['p90']:.1f}", f"{b['median']:.1f}", f"{b['p90']:.1f}",
                     f"{s['median'] / b['median']:.3f}"])
    served_engine = service["model"].get("engine", "not reported by this server")
    payload = {"device": device_name(args.device), "checkpoint": checkpoint, "engine": args.engine,
               "served_engine": served_engine, "requests": args.requests, "warmup": args.warmup,
               "service": service, "bench": bench}
    md = "\n".join([
        f"# Service vs benchmark, `{service['model'].get('name')}` on {payload['device']}", "",
        f"Engine asked {args.engine} (served: {served_engine}); {args.requests} sequential requests after "
        f"{args.warmup} warm-up, then the same count of bench action-path runs. ms.", "",
        md_table(["stage", "service median", "service p90", "bench median", "bench p90", "service / bench"], rows),
        "", f"Outside the model (service only): decode {service['stages']['decode']['median']:.1f}, queue "
        f"{service['stages']['queue']['median']:.1f}, request total {service['stages']['total']['median']:.1f} ms "
        "(medians)."])
    write_results(f"service-plan-{Path(checkpoint).name}-{args.device}-{args.engine}", payload, md, args)
    print(md)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
