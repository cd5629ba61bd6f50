"""Scale-out on Ray Serve: throughput and latency against replica count, and a fleet capacity model.

What it measures: the planner application on a local Ray cluster (planner_service.ray: Serve's proxy, the
vehicle-affinity router, one replica per `--cpus-per-replica` CPU share), the embedded default checkpoint (the demo
preset) unless --checkpoint. Per replica count (1 and 2 by default):
- alone: a few streaming ticks one at a time (closed loop) give the replica's plan time (the model stages the
  server reports: vis_enc + core_gen + other) and the latency through the proxy;
- open loop: N vehicles streaming at 2 Hz (vehicle v sends at t = v / (N * rate) + k / rate whatever the answers
  did), 6 current 1080p JPEGs per tick, each with `X-Request-Timeout-Ms` (--timeout-ms). The vehicle ids are
  chosen so the router's hash spreads them evenly over the replicas (this measures what the replicas carry; the
  capacity model shows how a hash places a whole fleet). Reported: throughput (200s per second), p50/p99 latency
  of the 200s from their scheduled send time, answers by status, and the vehicles each replica served.
The capacity model turns plan times into fleet sizes: one replica computes 1000 / plan_ms plans per second; at a
target utilization rho (--utilization, 0.8: queueing stays well inside the 500 ms frame) it carries
rho * 1000 / plan_ms / rate vehicles; a fleet of F vehicles needs ceil(F / that) replicas (one per GPU). Affinity
hashes vehicles onto replicas, so replicas are not equally loaded: the model also hashes the F vehicle ids onto that
many replicas with the router's own rendezvous function and reports the most loaded replica. Plan times: the paper's
(H20 341.6 ms, H800 ~176 ms, action-only, batch 1) and ours where measured (this run's CPU replica).

The machine is shared (2 cores, other engineers' work): each level reports the cores' worth of CPU that processes
outside this benchmark's own process tree used meanwhile (0 = quiet). Nothing is written unless --save/--out.

    .venv/bin/python -m benchmarks.scale [--replicas 1 2] [--vehicles 1 2 4] [--duration 20] [--save]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import statistics
import time

import httpx

from benchmarks.common import add_output_flags, md_table, result_name, write_results
from benchmarks.load import multipart, pct, status_of
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS
from planner_service.ray.router import rendezvous_rank

BOUNDARY = "loadbench0boundary"  # load.multipart's
PAPER_PLAN_MS = {"H20 (paper)": 341.6, "H800 (paper)": 176.0}


def tree_pids(root: int) -> list[int]:
    """`root` and every process below it (the local Ray cluster's raylet, GCS, proxy and replicas)."""
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                parent[int(name)] = int(open(f"/proc/{name}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [root], [root]
    while frontier:
        frontier = [p for p, pp in parent.items() if pp in frontier]
        out += frontier
    return out


def cpu_seconds(pids: list[int]) -> tuple[float, float]:
    """(busy CPU seconds of the machine, CPU seconds of `pids` including their reaped children)."""
    tick = os.sysconf("SC_CLK_TCK")
    fields = open("/proc/stat").readline().split()[1:]
    busy = sum(int(x) for i, x in enumerate(fields) if i not in (3, 4)) / tick
    mine = 0.0
    for pid in pids:
        try:
            stat = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        mine += sum(int(x) for x in stat[11:15]) / tick  # utime, stime, cutime, cstime
    return busy, mine


def balanced_ids(replicas: list[str], n: int, prefix: str) -> list[str]:
    """`n` vehicle ids that the router's rendezvous hash spreads evenly (round robin) over `replicas`: the open
    loop measures what the replicas carry; how a hash places a whole fleet is the capacity model's part."""
    want = [replicas[i % len(replicas)] for i in range(n)]
    out, i = [], 0
    while want:
        vid = f"{prefix}-{i}"
        owner = rendezvous_rank(vid, replicas)[0]
        if owner in want:
            want.remove(owner)
            out.append(vid)
        i += 1
    return out


def planner_replicas(app: str) -> list[str]:
    """The unique ids of the planner replica actors alive now."""
    import ray

    prefix = f"SERVE_REPLICA::{app}#planner#"
    return sorted(a["name"][len(prefix):] for a in ray.util.list_named_actors(all_namespaces=True)
                  if a["name"].startswith(prefix))


def tick_body(vid: str, k: int, frames: dict, ego: dict) -> tuple[str, bytes]:
    return f"/v1/vehicles/{vid}/plan", multipart({"timestamp": 0.5 * k, "ego_state": ego}, frames)


def alone(url: str, frames, ego, n: int, timeout_ms: float) -> dict:
    headers = {"content-type": f"multipart/form-data; boundary={BOUNDARY}", "x-request-timeout-ms": f"{timeout_ms:g}"}
    lat, model = [], []
    with httpx.Client(base_url=url, timeout=60) as http:
        for k in range(n + 2):  # 2 warm-up ticks
            path, body = tick_body("probe", k, frames, ego)
            t = time.perf_counter()
            r = http.post(path, content=body, headers=headers)
            if r.status_code == 200 and k >= 2:
                lat.append((time.perf_counter() - t) * 1e3)
                x = r.json()["timing_ms"]
                model.append(x["vis_enc"] + x["core_gen"] + x["other"])
        http.delete("/v1/vehicles/probe")
    return {"latency_ms_p50": statistics.median(lat), "plan_ms_p50": statistics.median(model),
            "plan_ms_spread": [min(model), max(model)], "samples": len(model)}


async def open_loop(url: str, vehicles: list[str], rate: float, duration: float, frames, ego, timeout_ms: float,
                    pids: list[int]) -> dict:
    headers = {"content-type": f"multipart/form-data; boundary={BOUNDARY}", "x-request-timeout-ms": f"{timeout_ms:g}"}
    rows = []
    cpu0 = cpu_seconds(pids)
    async with httpx.AsyncClient(base_url=url, timeout=60,
                                 limits=httpx.Limits(max_connections=64, max_keepalive_connections=64)) as http:
        async def send(v: int, k: int, at: float):
            path, body = tick_body(vehicles[v], k, frames, ego)
            try:
                r = await http.post(path, content=body, headers=headers)
                status, replica = status_of(r), r.headers.get("x-planner-replica")
            except httpx.TransportError as exc:
                status, replica = f"transport {type(exc).__name__}", None
            rows.append({"vehicle": v, "status": status, "replica": replica,
                         "latency_ms": (time.perf_counter() - at) * 1e3})

        n = int(round(duration * rate))
        t0 = time.perf_counter() + 0.05
        tasks = []
        for k in range(n):
            for v in range(len(vehicles)):
                at = t0 + k / rate + v / (len(vehicles) * rate)
                await asyncio.sleep(max(0.0, at - time.perf_counter()))
                tasks.append(asyncio.create_task(send(v, k, at)))
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - t0
    (busy0, mine0), (busy1, mine1) = cpu0, cpu_seconds(pids)
    ok = [r["latency_ms"] for r in rows if r["status"] == 200]
    codes: dict[str, int] = {}
    for r in rows:
        codes[str(r["status"])] = codes.get(str(r["status"]), 0) + 1
    spread: dict[str, int] = {}
    for v in range(len(vehicles)):
        where = {r["replica"] for r in rows if r["vehicle"] == v and r["replica"]}
        for w in where:
            spread[w] = spread.get(w, 0) + 1
    return {"vehicles": len(vehicles), "rate_hz": rate, "offered_rps": len(vehicles) * rate, "requests": len(rows),
            "throughput_rps": len(ok) / wall, "ok_fraction": len(ok) / max(1, len(rows)), "codes": codes,
            "latency_ms": {"p50": pct(ok, 0.5), "p99": pct(ok, 0.99), "max": max(ok, default=float("nan"))},
            "vehicles_per_replica": sorted(spread.values(), reverse=True),
            "other_cpu_cores": max(0.0, (busy1 - busy0) - (mine1 - mine0)) / wall}


def capacity(plan_ms: float, rate_hz: float, utilization: float, fleet: int) -> dict:
    """A replica's (one GPU's) vehicles and the replicas a fleet needs, fluid and in whole vehicles, and how the
    router's hash loads that many replicas."""
    full = 1e3 / plan_ms / rate_hz  # vehicles a replica carries at 100% busy
    whole = math.floor(utilization * full)  # whole vehicles within the target utilization
    replicas = math.ceil(fleet / whole) if whole else None
    row = {"plan_ms": plan_ms, "plans_per_s": 1e3 / plan_ms, "vehicles_at_full_load": full,
           "vehicles_per_replica": whole, "replicas_fluid": math.ceil(fleet / (utilization * full)),
           "replicas": replicas}
    if replicas:
        ids = [f"r{i}" for i in range(replicas)]
        load: dict[str, int] = {}
        for v in range(fleet):
            owner = rendezvous_rank(f"vehicle-{v}", ids)[0]
            load[owner] = load.get(owner, 0) + 1
        row["hashed_max_vehicles_on_one_replica"] = max(load.values())
        row["hashed_vehicles_on_overloaded_replicas"] = sum(n for n in load.values() if n > full)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--rate", type=float, default=2.0, help="ticks per second per vehicle")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per level")
    ap.add_argument("--probe", type=int, default=5, help="ticks one at a time per replica count")
    ap.add_argument("--cpus-per-replica", type=float, default=1.0, help="each replica's CPU share (its torch threads)")
    ap.add_argument("--checkpoint", default=None, help="default: the embedded demo checkpoint")
    ap.add_argument("--timeout-ms", type=float, default=2000.0,
                    help="X-Request-Timeout-Ms of every tick (a CPU replica of the demo needs more than 450 ms)")
    ap.add_argument("--utilization", type=float, default=0.8, help="capacity model: target replica utilization")
    ap.add_argument("--fleet", type=int, default=1000, help="capacity model: vehicles")
    add_output_flags(ap)
    args = ap.parse_args()

    from planner_service.ray.deploy import APP_NAME, PROXY_CALLBACK, PROXY_CALLBACK_ENV, build
    from planner_service.server.settings import Settings

    os.environ.setdefault(PROXY_CALLBACK_ENV, PROXY_CALLBACK)
    import ray
    from ray import serve

    images = sample_images()  # 1920x1080 JPEGs
    frames = {c: images[f"{c}_3"] for c in CAMERAS}
    ego = sample_ego_states()[0]
    ray.init(num_cpus=max(args.replicas) * args.cpus_per_replica + 1, include_dashboard=False, log_to_driver=False)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    settings = Settings(**({"checkpoint": args.checkpoint} if args.checkpoint else {}))
    runs, level = [], 0
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        for n in args.replicas:
            t = time.perf_counter()
            serve.run(build(settings, replicas=n, cpus_per_replica=args.cpus_per_replica), name=APP_NAME,
                      route_prefix="/")
            start_s = time.perf_counter() - t
            model = httpx.get(url + "/v1/model").json()
            probe = alone(url, frames, ego, args.probe, args.timeout_ms)
            print(f"{n} replica(s): ready in {start_s:.0f} s; alone: plan {probe['plan_ms_p50']:.0f} ms, "
                  f"through the proxy {probe['latency_ms_p50']:.0f} ms", flush=True)
            levels = []
            live = planner_replicas(APP_NAME)
            for v in args.vehicles:
                level += 1
                r = asyncio.run(open_loop(url, balanced_ids(live, v, f"veh-{level}"), args.rate, args.duration,
                                          frames, ego, args.timeout_ms, tree_pids(os.getpid())))
                levels.append(r)
                print(f"  {v} vehicles x {args.rate:g} Hz: {r['throughput_rps']:.2f} plans/s, p50 "
                      f"{r['latency_ms']['p50']:.0f} ms, p99 {r['latency_ms']['p99']:.0f} ms, ok "
                      f"{r['ok_fraction']:.0%} {r['codes']}, vehicles per replica {r['vehicles_per_replica']}, "
                      f"other CPU {r['other_cpu_cores']:.2f} cores", flush=True)
            runs.append({"replicas": n, "startup_s": start_s, "alone": probe, "levels": levels})
    finally:
        serve.shutdown()
        ray.shutdown()

    plan_ms = {**PAPER_PLAN_MS}
    for run in runs:
        plan_ms[f"this CPU, {run['replicas']} replica(s) x {args.cpus_per_replica:g} core (measured)"] = \
            run["alone"]["plan_ms_p50"]
    model_rows = {name: capacity(ms, args.rate, args.utilization, args.fleet) for name, ms in plan_ms.items()}
    payload = {"device": "cpu", "cores": os.cpu_count(), "preset": model["config"]["preset"], "dtype": model["dtype"],
               "checkpoint": {k: model[k] for k in ("name", "sha256", "trained")}, "rate_hz": args.rate,
               "duration_s": args.duration, "timeout_ms": args.timeout_ms, "cpus_per_replica": args.cpus_per_replica,
               "runs": runs, "capacity_model": {"utilization": args.utilization, "fleet": args.fleet,
                                                "rate_hz": args.rate, "rows": model_rows}}
    table = md_table(["replicas", "vehicles x Hz", "offered plans/s", "throughput plans/s", "ok", "p50 ms", "p99 ms",
                      "vehicles per replica", "answers", "other CPU (cores)"], [
        [run["replicas"], f"{r['vehicles']} x {r['rate_hz']:g}", f"{r['offered_rps']:.1f}",
         f"{r['throughput_rps']:.2f}", f"{r['ok_fraction']:.0%}", f"{r['latency_ms']['p50']:.0f}",
         f"{r['latency_ms']['p99']:.0f}", r["vehicles_per_replica"], r["codes"], f"{r['other_cpu_cores']:.2f}"]
        for run in runs for r in run["levels"]])
    alone_table = md_table(["replicas", "start-up s", "plan ms p50 (min..max)", "through the proxy ms p50"], [
        [run["replicas"], f"{run['startup_s']:.0f}",
         f"{run['alone']['plan_ms_p50']:.0f} ({run['alone']['plan_ms_spread'][0]:.0f}..."
         f"{run['alone']['plan_ms_spread'][1]:.0f})", f"{run['alone']['latency_ms_p50']:.0f}"] for run in runs])
    cap_table = md_table(["plan time from", "plan ms", "plans/s per replica", "vehicles at 100% busy",
                          f"whole vehicles at rho {args.utilization:g}", f"replicas for {args.fleet} (fluid)",
                          f"replicas for {args.fleet} (whole vehicles)", "hashed: most on one replica",
                          "hashed: vehicles on replicas over 100%"], [
        [name, f"{c['plan_ms']:.1f}", f"{c['plans_per_s']:.2f}", f"{c['vehicles_at_full_load']:.2f}",
         c["vehicles_per_replica"], c["replicas_fluid"], c["replicas"] or "none (under one vehicle)",
         c.get("hashed_max_vehicles_on_one_replica", "-"), c.get("hashed_vehicles_on_overloaded_replicas", "-")]
        for name, c in model_rows.items()])
    md = (f"# Scale-out on Ray Serve: replicas of the {payload['preset']} preset on this CPU "
          f"({os.cpu_count()} cores)\n\n"
          f"Local Ray cluster, Serve's proxy, the vehicle-affinity router; {args.cpus_per_replica:g} core per replica "
          f"(its torch threads); checkpoint `{model['name']}` ({model['dtype']}). Open-loop streaming vehicles at "
          f"{args.rate:g} Hz, 6 x 1080p JPEG per tick, {args.duration:g} s per level, X-Request-Timeout-Ms "
          f"{args.timeout_ms:g}; vehicle ids spread evenly over the replicas by the router's hash. Latency of the 200s "
          "from each tick's scheduled send time. The machine is shared: "
          "other CPU = cores' worth used by processes outside this benchmark meanwhile.\n\n"
          f"One tick at a time:\n\n{alone_table}\n\nOpen loop:\n\n{table}\n\n"
          f"## Capacity model\n\nA replica (one GPU, batch 1) computes 1000 / plan_ms plans/s, so it carries "
          f"plans/s / {args.rate:g} Hz vehicles at 100% busy; planned at utilization rho = {args.utilization:g} "
          "(queueing stays inside the frame) it takes floor(rho x that) whole vehicles, since a vehicle's ticks all "
          f"go to its replica. Replicas for {args.fleet} vehicles: fluid = ceil({args.fleet} / (rho x vehicles at "
          "100%)), the "
          "floor if vehicles could be split; whole = ceil(fleet / whole vehicles per replica), the floor with "
          "affinity and perfect placement. The router places vehicles by hash, not perfectly: the last two columns "
          f"hash {args.fleet} vehicle ids onto the whole-vehicle replica count with its rendezvous function. At one to "
          "three vehicles per GPU the hash overloads many replicas, so a fleet at these plan times needs either more "
          "plans per GPU pass (max_batch_size > 1: one pass plans several vehicles) or placement with bounded load "
          "rather than a plain hash; the fluid and whole columns are the GPU counts to aim for.\n\n"
          f"{cap_table}\n")
    print(md)
    path = write_results(result_name("scale", "cpu", payload["preset"], payload["dtype"]), payload, md, args)
    if path:
        print(f"wrote {path} and {path.with_suffix('.md')}")
    print(json.dumps({"runs": [{"replicas": r["replicas"], "plan_ms_p50": r["alone"]["plan_ms_p50"],
                                "throughput_rps": [x["throughput_rps"] for x in r["levels"]]} for r in runs],
                      "capacity_replicas": {k: v["replicas"] for k, v in model_rows.items()}}))


if __name__ == "__main__":
    main()
