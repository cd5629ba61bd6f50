"""Soak: N vehicles at 2 Hz against the service for a long time; memory, answers and lateness over time.

What it measures: the service (started as `planner-service serve`, or a running one with --url and
--server-pid) driven open loop by N simulated vehicles, each at --rate Hz whatever the answers do. Vehicle i
uses endpoint --endpoints[i % len]: `stream` (6 current 1080p JPEGs, increasing timestamps, its own vehicle id)
or `plan` (24 1080p JPEGs). Every request carries X-Request-Timeout-Ms (--timeout-ms). Reported:
- the server's RSS every --rss-every seconds, and its growth from the end of the warm-up (--warmup-s) to the
  end (and to the peak): the soak's memory goal is growth <= 50 MB;
- answers by status code, late 200s (a 200 received more than --late-slack-ms after its send time plus the
  timeout: the goal is 0), 5xx other than the contract's 503 refusals (goal 0), deadline-met fraction;
- latency p50/p99 of the 200s (from the scheduled send time) overall and per 60 s window;
- the server's planner_deadline_exceeded_total by stage over the run, and from it the admission account:
  admitted = requests not refused at arrival (503 `deadline_unmeetable` at stage admission, `busy`,
  `queue_full`), those of them that expired after admission by stage (upload, decode: including the check after
  parsing, queue, vis_enc, prefix, step) and their share of the admitted (goal <= 2%), and the answered share
  (on-time 200s / requests);
- the CPU that other processes used meanwhile, in cores (the machine may be shared).

    .venv/bin/python -m benchmarks.soak --vehicles 1 --endpoints stream --duration 1800 --save   # 30 min, 1 vehicle
    .venv/bin/python -m benchmarks.soak --vehicles 2 --endpoints plan stream --duration 600 --save --name overload
Results: benchmarks/results/soak-<name>.{json,md} with --save (or --out DIR). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import time

import httpx

from benchmarks.common import add_output_flags, md_table, result_name, write_results
from benchmarks.load import (
    cpu_seconds, deadline_counts, multipart, outcome, pct, rss_mb, scrape, start_server, status_of)
from benchmarks.load import BOUNDARY
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS


async def soak(args, url: str, pid: int | None) -> dict:
    images, ego = sample_images(), sample_ego_states()
    plan_body = multipart({"ego_states": ego}, images)
    frames = {c: images[f"{c}_3"] for c in CAMERAS}
    headers = {"content-type": f"multipart/form-data; boundary={BOUNDARY}",
               "x-request-timeout-ms": f"{args.timeout_ms:g}"}
    endpoints = [args.endpoints[v % len(args.endpoints)] for v in range(args.vehicles)]
    run_id = int(time.time())
    pids = [p for p in (pid, os.getpid()) if p]

    def body(v: int, k: int) -> tuple[str, bytes]:
        if endpoints[v] == "plan":
            return "/v1/plan", plan_body
        return (f"/v1/vehicles/soak-{run_id}-{v}/plan",
                multipart({"timestamp": 0.5 * k, "ego_state": ego[0]}, frames))

    rows: list[dict] = []
    rss: list[tuple[float, float]] = []
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as http:
        async def send(v: int, k: int, scheduled: float):
            path, content = body(v, k)
            sent = time.perf_counter()
            try:
                r = await http.post(path, content=content, headers=headers)
                status = status_of(r)
                timing = r.json()["timing_ms"] if status == 200 else {}
            except httpx.TransportError as exc:
                status, timing = f"transport {type(exc).__name__}", {}
            done = time.perf_counter()
            rows.append({"v": v, "endpoint": endpoints[v], "at_s": scheduled - t0, "status": status,
                         "latency_ms": (done - scheduled) * 1e3, "sent_latency_ms": (done - sent) * 1e3,
                         "timing_ms": timing})

        async def sample_rss():
            while True:
                if pid:
                    rss.append((time.perf_counter() - t0, rss_mb(pid)))
                await asyncio.sleep(args.rss_every)

        before, cpu0 = scrape(url), cpu_seconds(pids)
        t0 = time.perf_counter() + 0.05
        sampler = asyncio.create_task(sample_rss())
        tasks, n = [], int(round(args.duration * args.rate))
        for k in range(n):
            for v in range(args.vehicles):
                at = t0 + k / args.rate + v / (args.vehicles * args.rate)
                await asyncio.sleep(max(0.0, at - time.perf_counter()))
                tasks.append(asyncio.create_task(send(v, k, at)))
            tasks = [t for t in tasks if not t.done()]
        await asyncio.gather(*tasks)
        if pid:
            rss.append((time.perf_counter() - t0, rss_mb(pid)))
        sampler.cancel()
        expired = deadline_counts(before, scrape(url))
        (busy0, mine0), (busy1, mine1) = cpu0, cpu_seconds(pids)
    other_cpu = max(0.0, (busy1 - busy0) - (mine1 - mine0)) / (time.perf_counter() - t0)
    return {**summarize(args, rows, rss, expired, endpoints), "other_cpu_cores": other_cpu}


def admission_account(codes: dict[str, int], expired: dict[str, int], ok: int) -> dict:
    """Admitted = not refused at arrival; of those, the ones whose deadline passed (or was found unmeetable) after
    admission, by stage, from the server's counter."""
    requests = sum(codes.values())
    refused = expired.get("admission", 0) + codes.get("503 busy", 0) + codes.get("503 queue_full", 0)
    after = {s: n for s, n in expired.items() if s != "admission"}
    admitted = requests - refused
    return {"requests": requests, "refused_at_arrival": refused, "admitted": admitted,
            "expired_after_admission": sum(after.values()), "expired_after_admission_by_stage": after,
            "expired_after_admission_share": sum(after.values()) / max(1, admitted),
            "answered_200": ok, "answered_share": ok / max(1, requests)}


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return round(x) if x == x else None  # nan: nothing answered


def summarize(args, rows, rss, expired, endpoints) -> dict:
    codes: dict[str, int] = {}
    ends: dict[str, int] = {}
    for r in rows:
        codes[str(r["status"])] = codes.get(str(r["status"]), 0) + 1
        end = outcome(r, args.timeout_ms, args.late_slack_ms)
        ends[end] = ends.get(end, 0) + 1
    ok = [r["latency_ms"] for r in rows if r["status"] == 200]
    other_5xx = sum(n for c, n in codes.items() if c[:1] == "5" and c.split(" ")[-1] not in
                    ("deadline", "deadline_unmeetable", "busy", "queue_full"))
    windows = []
    for w0 in range(0, int(args.duration), 60):
        w = [r for r in rows if w0 <= r["at_s"] < w0 + 60]
        lat = [r["latency_ms"] for r in w if r["status"] == 200]
        windows.append({"from_s": w0, "requests": len(w), "ok": len(lat), "p50_ms": pct(lat, 0.5),
                        "p99_ms": pct(lat, 0.99)})
    after_warmup = [m for t, m in rss if t >= args.warmup_s] or [m for _, m in rss]
    growth = {"warm_mb": after_warmup[0], "end_mb": after_warmup[-1], "peak_mb": max(after_warmup),
              "growth_mb": after_warmup[-1] - after_warmup[0], "peak_growth_mb": max(after_warmup) - after_warmup[0],
              } if after_warmup else {}
    per_endpoint = {e: {} for e in dict.fromkeys(endpoints)}
    for r in rows:
        c = per_endpoint[r["endpoint"]]
        c[str(r["status"])] = c.get(str(r["status"]), 0) + 1
    served = {}  # the server's own timing of the 200s: what admission's estimates track
    for e in per_endpoint:
        t = [r["timing_ms"] for r in rows if r["endpoint"] == e and r["timing_ms"]]
        parts = {"model": [x["vis_enc"] + x["core_gen"] + x["other"] for x in t], "decode": [x["decode"] for x in t],
                 "total": [x["total"] for x in t]}
        served[e] = {k: {"p50": pct(v, 0.5), "p90": pct(v, 0.9), "max": max(v, default=float("nan"))}
                     for k, v in parts.items()}
    account = admission_account(codes, expired, ends.get("on_time", 0))
    return {
        "vehicles": args.vehicles, "endpoints": endpoints, "rate_hz": args.rate, "duration_s": args.duration,
        "timeout_ms": args.timeout_ms, "requests": len(rows), "codes": codes, "codes_by_endpoint": per_endpoint,
        "served_timing_ms": served,
        "outcomes": ends, "admission": account,
        "late_200": ends.get("late_200", 0), "other_5xx": other_5xx,
        "deadline_met_fraction": ends.get("on_time", 0) / max(1, len(rows)),
        "latency_ms": {"p50": pct(ok, 0.5), "p99": pct(ok, 0.99), "max": max(ok, default=float("nan"))},
        "expired_by_stage": expired, "rss_mb": [{"t_s": round(t, 1), "mb": round(m, 1)} for t, m in rss],
        "rss": growth, "windows": windows,
        "goals": {"late_200_zero": ends.get("late_200", 0) == 0, "other_5xx_zero": other_5xx == 0,
                  "rss_growth_le_50mb": bool(growth) and growth["growth_mb"] <= 50,
                  "expired_after_admission_le_2pct": account["expired_after_admission_share"] <= 0.02},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=1)
    ap.add_argument("--endpoints", nargs="+", default=["stream"], choices=["stream", "plan"],
                    help="vehicle i uses endpoints[i %% len]")
    ap.add_argument("--rate", type=float, default=2.0, help="requests per second per vehicle")
    ap.add_argument("--duration", type=float, default=1800.0, help="seconds")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="RSS growth is counted from here")
    ap.add_argument("--rss-every", type=float, default=30.0, help="seconds between RSS samples")
    ap.add_argument("--timeout-ms", type=float, default=450.0)
    ap.add_argument("--late-slack-ms", type=float, default=5.0)
    ap.add_argument("--queue", type=int, default=8, help="server max_queue_size (when started here)")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"])
    ap.add_argument("--url", default=None, help="a running server instead of starting one")
    ap.add_argument("--server-pid", type=int, default=None, help="with --url: its pid, for RSS")
    ap.add_argument("--name", default=None, help="variant: soak-<machine>-<preset>-<dtype>-<name> (default: <vehicles>v-<duration>s)")
    add_output_flags(ap)
    args = ap.parse_args()

    proc, url = (None, args.url.rstrip("/")) if args.url else start_server(args)
    pid = proc.pid if proc else args.server_pid
    try:
        model = httpx.get(url + "/v1/model", timeout=10).json()
        print(f"soak: {args.vehicles} vehicle(s) {args.endpoints} at {args.rate:g} Hz for {args.duration:g} s "
              f"against {model['name']} ({model['dtype']})", flush=True)
        result = asyncio.run(soak(args, url, pid))
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            result_exit = proc.wait(60)
            print(f"server exit status after SIGTERM: {result_exit}", flush=True)
    result.update(model={k: model[k] for k in ("name", "sha256", "trained")}, dtype=model["dtype"],
                  cores=os.cpu_count(), server_exit_status=result_exit if proc is not None else None)
    g, lat = result["rss"], result["latency_ms"]
    summary = md_table(["requests", "codes", "deadline met", "late 200s", "other 5xx", "p50 ms", "p99 ms",
                        "RSS warm -> end (peak) MB", "growth MB"], [[
        result["requests"], result["codes"], f"{result['deadline_met_fraction']:.1%}", result["late_200"],
        result["other_5xx"], f"{lat['p50']:.0f}", f"{lat['p99']:.0f}",
        f"{g.get('warm_mb', float('nan')):.0f} -> {g.get('end_mb', float('nan')):.0f} ({g.get('peak_mb', float('nan')):.0f})",
        f"{g.get('growth_mb', float('nan')):+.1f}"]])
    windows = md_table(["from s", "requests", "200s", "p50 ms", "p99 ms"], [[
        w["from_s"], w["requests"], w["ok"], f"{w['p50_ms']:.0f}", f"{w['p99_ms']:.0f}"] for w in result["windows"]])
    rss_rows = md_table(["t s", "RSS MB"], [[r["t_s"], r["mb"]] for r in result["rss_mb"]])
    adm = result["admission"]
    account = md_table(["requests", "refused at arrival", "admitted", "expired after admission (by stage)",
                        "of admitted", "answered 200 on time"], [[
        adm["requests"], adm["refused_at_arrival"], adm["admitted"],
        f"{adm['expired_after_admission']} {adm['expired_after_admission_by_stage']}",
        f"{adm['expired_after_admission_share']:.1%}", f"{adm['answered_200']} ({adm['answered_share']:.1%})"]])
    md = (f"# Soak: {args.vehicles} vehicle(s) {' + '.join(result['endpoints'])} at {args.rate:g} Hz, "
          f"{args.duration:g} s ({os.cpu_count()} cores)\n\n"
          f"Server `{model['name']}` ({model['config']['preset']}, {model['dtype']}); X-Request-Timeout-Ms "
          f"{args.timeout_ms:g}; RSS growth from {args.warmup_s:g} s on. Goals: late 200s 0, other 5xx 0, growth "
          f"<= 50 MB, expired after admission <= 2%: {result['goals']}\n\n{summary}\n\n"
          f"Expired by stage (server): {result['expired_by_stage']}\n\nAdmission:\n\n{account}\n\n"
          f"Server timing of the 200s (ms): {_rounded(result['served_timing_ms'])}\n\n"
          f"By endpoint: {result['codes_by_endpoint']}; other processes' CPU meanwhile: "
          f"{result['other_cpu_cores']:.2f} cores\n\n"
          f"Per minute:\n\n{windows}\n\nRSS:\n\n{rss_rows}\n")
    name = args.name or f"{args.vehicles}v-{int(args.duration)}s"
    write_results(result_name("soak", "cpu", "demo" if args.checkpoint is None else None, result["dtype"], name),
                  result, md, args)
    print(summary)
    print(account)
    print(json.dumps({k: result[k] for k in ("requests", "codes", "late_200", "other_5xx", "deadline_met_fraction",
                                             "latency_ms", "rss", "expired_by_stage", "admission",
                                             "codes_by_endpoint", "served_timing_ms", "other_cpu_cores", "goals")}))


if __name__ == "__main__":
    main()
