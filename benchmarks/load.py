"""Open-loop load on the planning service: N simulated vehicles at 2 Hz, both endpoints, on this machine.

What it measures: the service started as its own process (`planner-service serve`, the embedded default
checkpoint unless --checkpoint) on loopback, driven by arrivals at a fixed rate (vehicle v sends at
t = v / (N * rate) + k / rate whatever the previous answers did: open loop, so queueing shows as latency rather
than as a slower client). Per endpoint and vehicle count it reports client-observed latency from each request's
scheduled send time (p50/p90/p99), throughput, the error rate by status, the model's own stages as the server
reports them, and the server-side time outside the model:
    outside_model = timing_ms.total - queue - (vis_enc + core_gen + other)
i.e. HTTP body read + parsing + JPEG decode/resize/mosaic + response shaping, from the request's arrival in
the app to its response. `client_outside_model` is the same from the client's clock (adds loopback transfer,
HTTP framing and JSON encoding/decoding).

First, a few requests one at a time (closed loop, nothing overlaps; the two endpoints alternate, order swapped
every round) give each endpoint's service time and outside-model time alone; the goals are judged on these. Then
the open-loop levels, the two endpoints' runs of each level one after the other (order swapped every level): on a
shared machine whose speed drifts, endpoints measured in separate blocks minutes apart differ by the drift (one
such run had the same model at 288 ms on /v1/plan and 427 ms streaming; alternated, 428 and 421 ms). If the model
cannot serve one vehicle at 2 Hz, the open-loop levels start with one vehicle at 80% of the rate it sustains, so the
error-free point is measured.

Requests: /v1/plan with 24 synthetic 1920x1080 JPEGs (quality 90, ~270 KB each) and 4 ego states;
/v1/vehicles/{id}/plan with the 6 current 1080p JPEGs, one ego state and an increasing timestamp. Bodies are
built once before the clock starts; each level starts with warm-up requests that are not counted.
Goals: outside-model p50 <= 80 ms (24-frame /v1/plan), <= 25 ms (6-frame streaming); no errors at the highest
load the model sustains. Bounded: every level sends exactly N * rate * duration requests.

The real-time contract, per level: every request carries `X-Request-Timeout-Ms` (--timeout-ms, 450 by default,
as a vehicle that wants to be refused before its upload does), and the columns count the ways it ends:
late 200s (a 200 received more than --late-slack-ms after the request's own send time plus its timeout: must be
0), refused at admission (503 deadline_unmeetable), busy (503 busy: body or decode budget), expired before
computing (upload, decode or queue) and expired while computing (vis_enc, prefix, Euler steps); the expired
ones are the server's own `planner_deadline_exceeded_total{stage}` over the level. Deadline-met fraction =
200s on time / requests.

    .venv/bin/python -m benchmarks.load [--vehicles 1 2] [--duration 20] [--dtype bfloat16] [--save]
    .venv/bin/python -m benchmarks.load --url http://127.0.0.1:8000 --server-pid PID   # a running server
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import time

import httpx

from benchmarks.common import add_output_flags, md_table, result_name, write_results
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS

BOUNDARY = "loadbench0boundary"
GOALS_MS = {"plan": 80.0, "stream": 25.0}
ENDPOINTS = ("plan", "stream")
BEFORE_COMPUTE, COMPUTING = ("upload", "decode", "queue"), ("vis_enc", "prefix", "step")


def scrape(url: str) -> dict[str, float]:
    """The server's planner_* samples, {"name{labels}": value}."""
    text = httpx.get(url + "/metrics", timeout=10).text
    return {line.rsplit(" ", 1)[0]: float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
            if line.startswith("planner_")}


def deadline_counts(before: dict[str, float], after: dict[str, float]) -> dict[str, int]:
    """planner_deadline_exceeded_total{stage} over an interval, per stage."""
    out = {}
    for key, value in after.items():
        if key.startswith("planner_deadline_exceeded_total{"):
            stage = key.split('stage="', 1)[1].split('"', 1)[0]
            out[stage] = int(value - before.get(key, 0.0))
    return out


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def outcome(row: dict, timeout_ms: float, slack_ms: float) -> str:
    """on_time | late_200 | admission | busy | deadline | other (from one client-side row)."""
    if row["status"] == 200:
        return "late_200" if row["sent_latency_ms"] > timeout_ms + slack_ms else "on_time"
    code = str(row["status"]).split(" ", 1)[-1]
    return {"deadline_unmeetable": "admission", "busy": "busy", "deadline": "deadline"}.get(code, "other")


def multipart(request: dict, images: dict[str, bytes]) -> bytes:
    parts = [(b'Content-Disposition: form-data; name="request"\r\nContent-Type: application/json\r\n\r\n',
              json.dumps(request).encode())]
    parts += [(f'Content-Disposition: form-data; name="{k}"; filename="{k}.jpg"\r\n'
               f"Content-Type: image/jpeg\r\n\r\n".encode(), v) for k, v in images.items()]
    b = f"--{BOUNDARY}\r\n".encode()
    return b"".join(b + head + data + b"\r\n" for head, data in parts) + f"--{BOUNDARY}--\r\n".encode()


def cpu_seconds(pids: list[int]) -> tuple[float, float]:
    """(busy CPU seconds of the whole machine, CPU seconds of `pids`) from /proc: their difference over a level is
    other people's work on this shared machine, which would distort the figures."""
    tick = os.sysconf("SC_CLK_TCK")
    fields = open("/proc/stat").readline().split()[1:]
    busy = sum(int(x) for i, x in enumerate(fields) if i not in (3, 4)) / tick  # all but idle, iowait
    mine = 0.0
    for pid in pids:
        stat = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        mine += (int(stat[11]) + int(stat[12])) / tick  # utime + stime (all threads)
    return busy, mine


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))] if xs else float("nan")


def status_of(r: httpx.Response):
    if r.status_code == 200:
        return 200
    try:
        err = r.json()["error"]
        return f"{r.status_code} {err['code'] if isinstance(err, dict) else 'error'}"
    except (ValueError, KeyError, TypeError):
        return f"{r.status_code} http"


async def run_level(url: str, endpoint: str, vehicles: int, rate: float, duration: float, bodies, warmup: int,
                    level: int, pids: list[int], timeout_ms: float = 450.0, slack_ms: float = 5.0) -> dict:
    headers = {"content-type": f"multipart/form-data; boundary={BOUNDARY}", "x-request-timeout-ms": f"{timeout_ms:g}"}
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    cpu_before = cpu_seconds(pids)
    results: list[dict] = []
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as http:
        async def send(v: int, k: int, scheduled: float, record: bool):
            path, body = bodies(endpoint, v, k, level)
            sent = time.perf_counter()
            try:
                r = await http.post(path, content=body, headers=headers)
                status = status_of(r)
            except httpx.TransportError as exc:
                r, status = None, f"transport {type(exc).__name__}"
            done = time.perf_counter()
            if record:
                row = {"status": status, "latency_ms": (done - scheduled) * 1e3, "at_s": scheduled - t0,
                       "sent_latency_ms": (done - sent) * 1e3}
                if status == 200:
                    row["timing"] = r.json()["timing_ms"]
                results.append(row)

        for k in range(warmup):  # not counted: the server's first requests at this shape
            await send(0, -warmup + k, time.perf_counter(), record=False)
        n = int(round(duration * rate))
        server_before = scrape(url)
        t0 = time.perf_counter() + 0.05
        tasks = []
        for k in range(n):
            for v in range(vehicles):
                at = t0 + k / rate + v / (vehicles * rate)
                await asyncio.sleep(max(0.0, at - time.perf_counter()))
                tasks.append(asyncio.create_task(send(v, k, at, record=True)))
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - t0
        expired = deadline_counts(server_before, scrape(url))
    (busy0, mine0), (busy1, mine1) = cpu_before, cpu_seconds(pids)
    ok = [r for r in results if r["status"] == 200]  # errors are "503 deadline", "503 queue_full", ...
    t = [r["timing"] for r in ok]
    model = [x["vis_enc"] + x["core_gen"] + x["other"] for x in t]
    outside = [x["total"] - x["queue"] - m for x, m in zip(t, model)]
    client_outside = [r["latency_ms"] - x["queue"] - m for r, x, m in zip(ok, t, model)]
    codes: dict[str, int] = {}
    for r in results:
        codes[str(r["status"])] = codes.get(str(r["status"]), 0) + 1
    lat = [r["latency_ms"] for r in ok]
    med = lambda xs: statistics.median(xs) if xs else float("nan")  # noqa: E731
    ends = {k: 0 for k in ("on_time", "late_200", "admission", "busy", "deadline", "other")}
    for r in results:
        ends[outcome(r, timeout_ms, slack_ms)] += 1
    contract = {**ends, "expired_before_compute": sum(expired.get(s, 0) for s in BEFORE_COMPUTE),
                "expired_computing": sum(expired.get(s, 0) for s in COMPUTING), "expired_by_stage": expired,
                "deadline_met_fraction": ends["on_time"] / max(1, len(results)), "timeout_ms": timeout_ms,
                "late_slack_ms": slack_ms}
    return {
        "contract": contract,
        "endpoint": endpoint, "vehicles": vehicles, "rate_hz": rate, "offered_rps": vehicles * rate, "requests": len(results),
        "throughput_rps": len(ok) / wall, "error_rate": 1 - len(ok) / max(1, len(results)), "codes": codes,
        "latency_ms": {"p50": pct(lat, 0.5), "p90": pct(lat, 0.9), "p99": pct(lat, 0.99), "max": max(lat, default=0)},
        "outside_model_ms": {"p50": pct(outside, 0.5), "p90": pct(outside, 0.9), "p99": pct(outside, 0.99)},
        "client_outside_model_ms_p50": pct(client_outside, 0.5),
        "stages_ms_p50": {k: med([x[k] for x in t]) for k in ("decode", "vis_enc", "core_gen", "other", "queue")},
        "model_ms_p50": med(model),
        # The machine is shared: cores' worth of CPU that other processes used during the level (0 = quiet).
        "other_cpu_cores": max(0.0, (busy1 - busy0) - (mine1 - mine0)) / wall,
        "samples": [{k: r[k] for k in ("at_s", "status", "latency_ms")} for r in sorted(results, key=lambda r: r["at_s"])],
    }


def probe(url: str, endpoints: tuple[str, ...], bodies, n: int, pids: list[int]) -> dict[str, dict]:
    """Closed loop, one request at a time (nothing overlaps), the endpoints alternating in every round (order
    swapped each round, so a shared machine's drift falls on both alike): per endpoint the service time and the
    isolated outside-model time."""
    headers = {"content-type": f"multipart/form-data; boundary={BOUNDARY}", "x-request-timeout-ms": "10000"}
    rows: dict[str, list] = {e: [] for e in endpoints}
    cpu0, t_start = cpu_seconds(pids), time.perf_counter()
    with httpx.Client(base_url=url, timeout=60) as http:
        for k in range(n + 2):  # the first two rounds are warm-up
            for endpoint in endpoints if k % 2 == 0 else endpoints[::-1]:
                path, body = bodies(endpoint, 0, k, 0)
                t0 = time.perf_counter()
                r = http.post(path, content=body, headers=headers)
                ms = (time.perf_counter() - t0) * 1e3
                r.raise_for_status()
                if k >= 2:
                    rows[endpoint].append((ms, r.json()["timing_ms"]))
    (busy0, mine0), (busy1, mine1) = cpu0, cpu_seconds(pids)
    other = max(0.0, (busy1 - busy0) - (mine1 - mine0)) / (time.perf_counter() - t_start)
    out = {}
    for endpoint, got in rows.items():
        model = [t["vis_enc"] + t["core_gen"] + t["other"] for _, t in got]
        out[endpoint] = {
            "endpoint": endpoint, "requests": n, "other_cpu_cores": other,
            "latency_ms_p50": statistics.median(ms for ms, _ in got),
            "model_ms_p50": statistics.median(model),
            "decode_ms_p50": statistics.median(t["decode"] for _, t in got),
            "outside_model_ms_p50": statistics.median(t["total"] - t["queue"] - m for (_, t), m in zip(got, model)),
            "client_outside_model_ms_p50": statistics.median(ms - t["queue"] - m for (ms, t), m in zip(got, model)),
        }
    return out


def start_server(args, env: dict | None = None, cwd: str | None = None) -> tuple[subprocess.Popen, str]:
    """`planner-service serve` on a free port, from `cwd` (its planner_service: `-m` puts the cwd first)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    cmd = [sys.executable, "-m", "planner_service.cli", "serve", "--port", str(port), "--log-level", "warning"]
    for flag in ("checkpoint", "dtype"):
        if getattr(args, flag):
            cmd += [f"--{flag}", getattr(args, flag)]
    proc = subprocess.Popen(cmd, cwd=cwd, env={**os.environ, "PLANNER_MAX_QUEUE_SIZE": str(args.queue), **(env or {})})
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(url + "/v2/health/ready").status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("the service did not become ready")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rate", type=float, default=2.0, help="requests per second per vehicle")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per level")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--probe", type=int, default=5, help="sequential requests measuring the service time")
    ap.add_argument("--queue", type=int, default=8, help="server max_queue_size")
    ap.add_argument("--checkpoint", default=None, help="default: the embedded demo checkpoint")
    ap.add_argument("--dtype", default=None, choices=["float32", "bfloat16"], help="serve flag; default the config's")
    ap.add_argument("--url", default=None, help="drive this running server instead of starting one")
    ap.add_argument("--server-pid", type=int, default=None, help="with --url: its pid, for the CPU accounting")
    ap.add_argument("--timeout-ms", type=float, default=450.0, help="X-Request-Timeout-Ms of every request")
    ap.add_argument("--late-slack-ms", type=float, default=5.0, help="a 200 later than timeout + this is late")
    ap.add_argument("--name", default=None, help="results file name (default load-<machine>-<preset>-<dtype>)")
    add_output_flags(ap)
    args = ap.parse_args()

    images = sample_images()  # 24 x 1920x1080, ~270 KB each
    ego = sample_ego_states()
    plan_body = multipart({"ego_states": ego}, images)
    frames = {c: images[f"{c}_3"] for c in CAMERAS}
    frame_parts = multipart({"timestamp": 0.0, "ego_state": ego[0]}, frames)

    def bodies(endpoint: str, v: int, k: int, level: int):
        if endpoint == "plan":
            return "/v1/plan", plan_body
        req = {"timestamp": 1000.0 * level + 0.5 * k, "ego_state": ego[0]}  # a fresh history per level
        return f"/v1/vehicles/bench-{level}-{v}/plan", multipart(req, frames)

    proc, url = (None, args.url.rstrip("/")) if args.url else start_server(args)
    pids = [p for p in (proc.pid if proc else args.server_pid, os.getpid()) if p]
    try:
        model = httpx.get(url + "/v1/model").json()
        rows = []
        probes = probe(url, ENDPOINTS, bodies, args.probe, pids)
        for endpoint, p in probes.items():
            print(f"{endpoint:6s} alone: {p['latency_ms_p50']:.0f} ms, model {p['model_ms_p50']:.0f} ms, "
                  f"outside-model {p['outside_model_ms_p50']:.1f} ms, other CPU {p['other_cpu_cores']:.2f} cores",
                  flush=True)
        # Open-loop levels at 2 Hz per vehicle; if the model cannot serve even one vehicle at 2 Hz, also the
        # highest rate it sustains (80% of one plan at a time) so the error-free point is measured too. The two
        # endpoints' runs of a level follow each other (order swapped each level), so both see the same stretch.
        levels = {}
        for endpoint, p in probes.items():
            levels[endpoint] = [(n, args.rate) for n in args.vehicles]
            capacity_hz = 1e3 / (p["model_ms_p50"] + p["decode_ms_p50"])
            if capacity_hz < args.rate:
                levels[endpoint].insert(0, (1, round(0.8 * capacity_hz, 3)))
        runs = [(e, levels[e][i]) for i in range(max(map(len, levels.values())))
                for e in (ENDPOINTS if i % 2 == 0 else ENDPOINTS[::-1]) if i < len(levels[e])]
        for level, (endpoint, (n, rate)) in enumerate(runs, 1):
            rows.append(asyncio.run(run_level(url, endpoint, n, rate, args.duration, bodies, args.warmup,
                                              level, pids, args.timeout_ms, args.late_slack_ms)))
            r, c = rows[-1], rows[-1]["contract"]
            print(f"{endpoint:6s} N={n} at {rate:g} Hz: p50 {r['latency_ms']['p50']:.0f} ms, p99 {r['latency_ms']['p99']:.0f} ms, "
                  f"{r['throughput_rps']:.2f} rps, errors {r['error_rate']:.1%}, deadline met "
                  f"{c['deadline_met_fraction']:.1%} (late 200s {c['late_200']}, admission {c['admission']}, "
                  f"busy {c['busy']}, expired before/while computing {c['expired_before_compute']}/"
                  f"{c['expired_computing']}), outside-model p50 {r['outside_model_ms']['p50']:.1f} ms, "
                  f"other CPU {r['other_cpu_cores']:.2f} cores", flush=True)
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(60)

    body_mb = {"plan": len(plan_body) / 1e6, "stream": len(frame_parts) / 1e6}
    sustained = {e: max([r["offered_rps"] for r in rows if r["endpoint"] == e and r["error_rate"] == 0], default=0)
                 for e in ("plan", "stream")}
    lowest = {e: next(r for r in rows if r["endpoint"] == e) for e in ("plan", "stream")}
    goals = {e: {"goal_ms": GOALS_MS[e], "outside_model_p50_ms_alone": probes[e]["outside_model_ms_p50"],
                 "outside_model_p50_ms_lowest_load": lowest[e]["outside_model_ms"]["p50"],
                 "met": probes[e]["outside_model_ms_p50"] <= GOALS_MS[e]} for e in GOALS_MS}
    payload = {"device": "cpu", "cores": os.cpu_count(), "model": {k: model[k] for k in ("name", "sha256", "trained")},
               "preset": model["config"]["preset"], "dtype": model["dtype"], "rate_hz": args.rate,
               "duration_s": args.duration, "body_mb": body_mb, "alone": probes, "levels": rows,
               "max_error_free_rps": sustained, "goals": goals}
    alone = md_table(["endpoint", "latency p50 ms", "model p50 ms", "decode p50 ms", "outside-model p50 ms",
                      "client-side outside-model p50 ms", "other CPU (cores)"], [[
        e, f"{p['latency_ms_p50']:.0f}", f"{p['model_ms_p50']:.0f}", f"{p['decode_ms_p50']:.1f}",
        f"{p['outside_model_ms_p50']:.1f}", f"{p['client_outside_model_ms_p50']:.1f}", f"{p['other_cpu_cores']:.2f}"]
        for e, p in probes.items()])
    header = ["endpoint", "vehicles x Hz", "offered rps", "throughput", "errors", "p50 ms", "p90 ms", "p99 ms",
              "outside-model p50 / p99 ms", "decode p50", "model p50", "queue p50", "other CPU (cores)"]
    table = md_table(header, [[
        r["endpoint"], f"{r['vehicles']} x {r['rate_hz']:g}", f"{r['offered_rps']:.2f}", f"{r['throughput_rps']:.2f}",
        f"{r['error_rate']:.1%} {r['codes']}", f"{r['latency_ms']['p50']:.0f}", f"{r['latency_ms']['p90']:.0f}",
        f"{r['latency_ms']['p99']:.0f}", f"{r['outside_model_ms']['p50']:.1f} / {r['outside_model_ms']['p99']:.1f}",
        f"{r['stages_ms_p50']['decode']:.1f}", f"{r['model_ms_p50']:.0f}", f"{r['stages_ms_p50']['queue']:.1f}",
        f"{r['other_cpu_cores']:.2f}"]
        for r in rows])
    contract = md_table(["endpoint", "vehicles x Hz", "requests", "deadline met", "late 200s", "refused at admission",
                         "busy", "expired before computing", "expired while computing", "other errors"], [[
        r["endpoint"], f"{r['vehicles']} x {r['rate_hz']:g}", r["requests"], f"{r['contract']['deadline_met_fraction']:.1%}",
        r["contract"]["late_200"], r["contract"]["admission"], r["contract"]["busy"],
        r["contract"]["expired_before_compute"], r["contract"]["expired_computing"], r["contract"]["other"]]
        for r in rows])
    md = (f"# Service load: open loop, {args.rate:g} Hz per vehicle, {args.duration:g} s per level "
          f"({os.cpu_count()} cores, CPU)\n\n"
          f"Server: `planner-service serve`, checkpoint `{model['name']}` ({model['config']['preset']}, "
          f"{model['dtype']}, untrained: {not model['trained']}), default settings"
          f"{' but --dtype ' + args.dtype if args.dtype else ''}. Bodies: /v1/plan "
          f"{body_mb['plan']:.2f} MB (24 x 1080p JPEG), streaming {body_mb['stream']:.2f} MB (6 x 1080p JPEG).\n"
          f"Latency from each request's scheduled send time; outside-model = server total - queue - model stages "
          f"(HTTP body read + parse + decode/resize + response). Other CPU: cores' worth of CPU that other "
          f"processes used meanwhile (this machine is shared; well above 0 means the row is contended).\n\n"
          f"One request at a time ({args.probe} after 2 warm-up, the endpoints alternating):\n\n{alone}\n\n"
          f"Open loop (each level's two endpoint runs back to back):\n\n{table}\n\n"
          f"Real-time contract (X-Request-Timeout-Ms {args.timeout_ms:g}; late = a 200 more than "
          f"{args.late_slack_ms:g} ms after its send time plus the timeout; expired = the server's "
          f"planner_deadline_exceeded_total over the level):\n\n{contract}\n\n"
          + "\n".join(f"- {e}: outside-model p50 {g['outside_model_p50_ms_alone']:.1f} ms alone, "
                      f"{g['outside_model_p50_ms_lowest_load']:.1f} ms at the lowest open-loop load; goal "
                      f"<= {g['goal_ms']:.0f} ms: {'met' if g['met'] else 'NOT met'}" for e, g in goals.items())
          + f"\n- highest error-free offered load: {sustained['plan']:g} req/s on /v1/plan, "
            f"{sustained['stream']:g} req/s streaming\n")
    write_results(args.name or result_name("load", "cpu", payload["preset"], payload["dtype"]), payload, md, args)
    print(json.dumps({"goals": goals, "max_error_free_rps": sustained, "alone": probes,
                      "levels": [{k: r[k] for k in ("endpoint", "vehicles", "latency_ms", "error_rate",
                                                    "outside_model_ms", "contract")} for r in rows]}))


if __name__ == "__main__":
    main()
