"""Replay throughput: `planner-service replay` of an MCAP log against the service's own plan rate, in one run.

A `make-demo-log` log (`--seconds` of the demo world, six 1920x1080 JPEG cameras at 2 Hz, as a vehicle
records) is written first (not timed). Against one `planner-service serve` subprocess (the embedded demo
checkpoint by default; `benchmarks.service_plan.running_service`), each round runs, in alternating order:
- direct: the log's ticks, read into memory beforehand, posted one by one to `/v1/vehicles/{id}/plan` with
  `planner_service.client` (the streaming API with nothing of MCAP on the client): the rate a client gets;
- replay: `planner_service.mcap.replay.replay` of the log file, as fast as the service answers (`--rate 0`):
  read, decode, group into ticks, post, write the plans' MCAP.
Reported per variant: ticks/s (median over rounds), the client's own milliseconds per tick (wall time per tick
less the server's mean `timing_ms.total`, arrival to response, in that pass) and the service's own rate, 1000 /
the mean answer total over both variants; replay / direct and replay / service are the ratios. The service runs
as launched (`OMP_NUM_THREADS` as set). One warm-up pass of each variant is left out. The last line printed is one
JSON object.

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.experiments.replay_throughput --seconds 20 --rounds 3 \\
        --out benchmarks/results/experiments
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from benchmarks.common import device_name, md_table, result_name, write_results
from benchmarks.service_plan import running_service

from planner_service.checkpoint import default_checkpoint_dir
from planner_service.mcap.demo_log import make_demo_log
from planner_service.mcap.logio import read_messages
from planner_service.mcap.topics import TIMING_TOPIC
from planner_service.mcap.replay import group_ticks, replay
from planner_service.mcap.topics import DEFAULT_CAMERA_TOPICS, EGO_TOPIC

TIMEOUT_MS = 60_000  # a shared 2-core CPU: no tick may be refused for time


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor()
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    flags = fields.get("Flags", "").split()
    isa = "AMX" if "amx_tile" in flags else "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "-"
    return f"{fields.get('Model name', '?').strip()}, {fields.get('CPU(s)', '?').strip()} CPUs, {isa}"


def direct(client, ticks, vehicle: str) -> tuple[float, list[float]]:
    """ticks/s and the answers' total ms of the in-memory ticks posted one by one."""
    client.end_session(vehicle)
    totals, start = [], time.perf_counter()
    for tick in ticks:
        resp = client.plan_vehicle(vehicle, tick.images, tick.ego_state, timestamp=tick.t_ns / 1e9, seed=tick.index,
                                   timeout_ms=TIMEOUT_MS)
        totals.append(resp.timing_ms.total)
    elapsed = time.perf_counter() - start
    client.end_session(vehicle)
    return len(ticks) / elapsed, totals


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo)")
    p.add_argument("--seconds", type=float, default=20.0, help="length of the demo log")
    p.add_argument("--rounds", type=int, default=3, help="measured rounds (one direct pass + one replay each)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None)
    p.add_argument("--engine", default="eager")
    p.add_argument("--start-timeout-s", type=float, default=900)
    p.add_argument("--save", action="store_true", help="write the results to benchmarks/results/")
    p.add_argument("--out", default=None, help="write the results to this folder instead")
    args = p.parse_args(argv)
    checkpoint = str(args.checkpoint or default_checkpoint_dir())
    work = Path(tempfile.mkdtemp(prefix="replay-bench-"))
    log_path = work / "demo.mcap"
    n_ticks = make_demo_log(log_path, args.seconds)
    camera_of = {t: c for c, t in DEFAULT_CAMERA_TOPICS.items()}
    ticks = list(group_ticks(read_messages(log_path, [*camera_of, EGO_TOPIC]), camera_of))
    assert len(ticks) == n_ticks
    runs = {"direct": [], "replay": []}  # per pass: ticks/s and the client's own ms per tick
    client_ms = {"direct": [], "replay": []}
    totals: dict[str, list[float]] = {"direct": [], "replay": []}  # the answers' timing_ms.total
    with running_service(args, checkpoint) as (client, card):
        for r in range(args.rounds + 1):  # round 0 warms both up
            order = ("direct", "replay") if r % 2 == 0 else ("replay", "direct")
            for variant in order:
                if variant == "direct":
                    rate, answered = direct(client, ticks, f"direct-{r}")
                else:
                    s = replay(log_path, "", work / f"plans-{r}.mcap", client=client, vehicle=f"replay-{r}",
                               seed=0, timeout_ms=TIMEOUT_MS)
                    assert s["planned"] == n_ticks, s
                    rate = s["ticks_per_s"]
                    answered = [m.message["total"] for m in read_messages(work / f"plans-{r}.mcap", [TIMING_TOPIC])]
                if r:
                    runs[variant].append(rate)
                    totals[variant] += answered
                    client_ms[variant].append(1000.0 / rate - statistics.fmean(answered))
    all_totals = totals["direct"] + totals["replay"]
    service_rate = 1000.0 / statistics.fmean(all_totals)
    med = {k: statistics.median(v) for k, v in runs.items()}
    own = {k: statistics.median(v) for k, v in client_ms.items()}
    payload = {"device": device_name(args.device), "cpu": _cpu(), "checkpoint": checkpoint, "model": card,
               "log_seconds": args.seconds, "ticks": n_ticks, "image_size": "1920x1080", "rounds": args.rounds,
               "ticks_per_s": runs, "median_ticks_per_s": med, "service_rate_ticks_per_s": service_rate,
               "client_ms_per_tick": client_ms, "median_client_ms_per_tick": own,
               "service_total_ms_mean": statistics.fmean(all_totals),
               "service_total_ms_mean_by_variant": {k: statistics.fmean(v) for k, v in totals.items()},
               "replay_over_direct": med["replay"] / med["direct"], "replay_over_service": med["replay"] / service_rate}
    by = payload["service_total_ms_mean_by_variant"]
    rows = [["the service's own rate (1000 / mean `timing_ms.total`)", f"{service_rate:.2f}", "-", "1.00", "-"],
            ["direct: the ticks posted from memory", f"{med['direct']:.2f}",
             " ".join(f"{x:.2f}" for x in runs["direct"]), f"{med['direct'] / service_rate:.2f}",
             f"{own['direct']:.1f}"],
            ["replay: the MCAP log through `replay`", f"{med['replay']:.2f}",
             " ".join(f"{x:.2f}" for x in runs["replay"]), f"{med['replay'] / service_rate:.2f}",
             f"{own['replay']:.1f}"]]
    md = "\n".join([
        f"# Replay throughput, `{card.get('name')}` on {payload['cpu']}", "",
        f"A {args.seconds:g} s `make-demo-log` log ({n_ticks} ticks of six 1920x1080 JPEGs); {args.rounds} rounds "
        "after one warm-up, each a direct pass and a replay in alternating order, one service process "
        f"(`planner-service serve`, checkpoint `{checkpoint}`, engine {args.engine}). Ticks per second; the "
        "client's own ms per tick is the wall time per tick less the server's mean `timing_ms.total` in that pass "
        "(reading, grouping, writing and the HTTP outside the server's clock).", "",
        md_table(["variant", "ticks/s (median)", "per round", "/ service rate", "client ms / tick"], rows), "",
        f"Replay / direct: {payload['replay_over_direct']:.3f}; replay / the service's own rate: "
        f"{payload['replay_over_service']:.3f}. The server's mean answer total: {payload['service_total_ms_mean']:.1f} "
        f"ms ({by['direct']:.1f} in the direct passes, {by['replay']:.1f} in the replays). Below 2 ticks/s a "
        "replay is slower than the log's real time.", "",
        "    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.experiments.replay_throughput "
        f"--seconds {args.seconds:g} --rounds {args.rounds} --out benchmarks/results/experiments"])
    write_results(result_name("replay-throughput", args.device, card.get("preset"), card.get("dtype")), payload,
                  md, args)
    print(md)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
