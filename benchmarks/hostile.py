"""Hostile inputs: what each costs the server, in CPU seconds and peak memory, against a valid request.

What it measures: `planner-service serve` (default settings, the embedded checkpoint unless --checkpoint) gets
one request at a time: a valid /v1/plan of 24 1920x1080 JPEGs first (the reference), then each hostile input
a client can send. For each: the answer (status and code), the server process's CPU seconds from the send
until it is idle again (utime + stime from /proc, minus what the idle server burns in the same time), and its
peak RSS growth over the RSS just before (sampled every 10 ms). Goals: every hostile input answered 4xx, at
most 1 CPU-s, at most 100 MB above the valid request's peak growth; a valid plan answered 200 right after each.

    .venv/bin/python -m benchmarks.hostile [--save]
Results: benchmarks/results/hostile-cpu.{json,md} with --save (or --out DIR). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
import zlib

import httpx

from benchmarks.load import BOUNDARY, multipart, rss_mb, start_server
from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results
from fuzz import forge_jpeg as fj
from planner_service.client import sample_ego_states, sample_images
from planner_service.config import CAMERAS

EGO = sample_ego_states()
MULTIPART = {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}
TICK = 100  # /proc/<pid>/stat clock ticks per second (Linux)
COLUMNS = ("input", "body_mb", "answer", "answer_s", "cpu_s", "peak_rss_growth_mb", "plan_after")


def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def png_bomb(extra_zeros: int, w: int = 1920, h: int = 1080) -> bytes:
    """A valid flat 1920x1080 RGB PNG whose one zlib stream goes on with `extra_zeros` zero bytes after the rows
    (each MiB after a full flush compresses to the same ~1 KB; the Adler-32 covers everything)."""
    raw = bytes(h * (1 + 3 * w))
    z = zlib.compressobj(9)
    parts, adler, block = [z.compress(raw), z.flush(zlib.Z_FULL_FLUSH)], zlib.adler32(raw), bytes(1 << 20)
    parts.append((z.compress(block) + z.flush(zlib.Z_FULL_FLUSH)) * (extra_zeros >> 20))
    for _ in range(extra_zeros >> 20):
        adler = zlib.adler32(block, adler)
    stream = b"".join(parts) + b"\x03\x00" + adler.to_bytes(4, "big")

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", stream) + chunk(b"IEND", b"")


def rgba_png(side: int = 3400) -> bytes:
    import cv2
    import numpy as np

    return cv2.imencode(".png", np.zeros((side, side, 4), np.uint8))[1].tobytes()


def plan_with(images: dict[str, bytes], replace: dict[str, bytes]) -> tuple[str, dict, bytes]:
    return "/v1/plan", MULTIPART, multipart({"ego_states": EGO}, {**images, **replace})


def inputs(images: dict[str, bytes], model: str) -> dict[str, tuple[str, str, dict, bytes]]:
    """name -> (method, path, headers, body); `model` is the served model's name (the OIP routes')."""
    current = {c: images[f"{c}_3"] for c in CAMERAS}
    stream = lambda imgs: multipart({"timestamp": 1.0, "ego_state": EGO[-1]}, imgs)  # noqa: E731
    big_bomb = png_bomb(6 << 30)
    ego = json.dumps({"ego_states": [EGO[0]] * 400_000}).encode()
    oip = json.dumps({"inputs": [{"name": f"x{i}", "shape": [1], "datatype": "FP32", "data": [0.0]}
                                 for i in range(200_000)]}).encode()
    return {
        "valid /v1/plan (24 JPEGs)": ("POST", *plan_with(images, {})),
        "lossless JPEG (SOF3, RGB)": ("POST", *plan_with(images, {"rear_2": fj.jpeg(1920, 1080, mode="lossless",
                                                                                   jfif_app=False,
                                                                                   adobe_transform=0)})),
        "24 multi-scan 8192x8192 JPEGs": ("POST", *plan_with(images, {k: fj.jpeg(8192, 8192, mode="multiscan")
                                                                      for k in images})),
        "PNG + 2 GB of zeros": ("POST", *plan_with(images, {"front_1": png_bomb(2 << 30)})),
        "4 PNGs + 6 GB of zeros each": ("POST", *plan_with(images, {k: big_bomb for k in list(images)[:4]})),
        "1.9 M COM segments": ("POST", *plan_with(images, {"front_0": fj.many_comments(1920, 1080)})),
        "6 RGBA 3400x3400 PNGs, stream": ("POST", "/v1/vehicles/hostile/plan", MULTIPART,
                                          stream({c: rgba_png() for c in current})),
        "400,000 ego_states (JSON)": ("POST", "/v1/plan", {"content-type": "application/json"}, ego),
        "200,000 OIP inputs": ("POST", f"/v2/models/{model}/infer", {"content-type": "application/json"}, oip),
        "header length 0xB2": ("POST", f"/v2/models/{model}/infer",
                               {"content-type": "application/octet-stream",
                                "inference-header-content-length": "\u00b2"}, b"{}"),
    }


def send(url: str, method: str, path: str, headers: dict, body: bytes) -> str:
    """One request on a raw socket (so any header byte goes out as given) -> 'status code'."""
    host, port = url.removeprefix("http://").split(":")
    head = [f"{method} {path} HTTP/1.1", f"Host: {host}", f"Content-Length: {len(body)}", "Connection: close"]
    head += [f"{k}: {v}" for k, v in headers.items()]
    with socket.create_connection((host, int(port)), timeout=120) as sock:
        sock.sendall("\r\n".join(head).encode("latin-1") + b"\r\n\r\n" + body)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    status = data.split(b" ", 2)[1].decode() if data.startswith(b"HTTP/") else "closed"
    code = ""
    if not status.startswith("2"):
        try:  # /v1: {"error": {"code": ...}}; /v2 (OIP): {"error": "<message>"}
            err = json.loads(data.split(b"\r\n\r\n", 1)[1])["error"]
            code = err["code"] if isinstance(err, dict) else f"({err[:60]})"
        except (ValueError, IndexError, KeyError, TypeError):
            pass
    return f"{status} {code}".strip()


def measure(url: str, pid: int, request: tuple, idle_cpu_per_s: float) -> dict:
    rss0, peak, done = rss_mb(pid), [0.0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss_mb(pid))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    c0, t0 = cpu_s(pid), time.monotonic()
    answer = send(url, *request)
    answer_s = time.monotonic() - t0
    while True:  # idle again: no CPU spent over 0.3 s beyond the idle drift
        c1 = cpu_s(pid)
        time.sleep(0.3)
        if cpu_s(pid) - c1 <= 0.3 * idle_cpu_per_s + 0.02:
            break
    done.set()
    sampler.join()
    spent = cpu_s(pid) - c0 - (time.monotonic() - t0) * idle_cpu_per_s
    return {"answer": answer, "answer_s": round(answer_s, 3), "cpu_s": round(max(0.0, spent), 3),
            "peak_rss_growth_mb": round(peak[0] - rss0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded one)")
    ap.add_argument("--dtype", default=None, help="default: the checkpoint's")
    ap.add_argument("--queue", type=int, default=8, help="server max_queue_size (default 8)")
    add_output_flags(ap)
    args = ap.parse_args()
    images = sample_images(1920, 1080)
    proc, url = start_server(args, env={"PLANNER_DEFAULT_TIMEOUT_MS": "10000", "PLANNER_ACCESS_LOG": "false",
                                        "PLANNER_HEALTH_PORT": "0"})
    try:
        pid = proc.pid
        cases = inputs(images, httpx.get(url + "/v1/model").json()["name"])
        send(url, *cases["valid /v1/plan (24 JPEGs)"])  # warm
        c0, t0 = cpu_s(pid), time.monotonic()
        time.sleep(3)
        idle = (cpu_s(pid) - c0) / (time.monotonic() - t0)
        rows = []
        for name, request in cases.items():
            row = {"input": name, "body_mb": round(len(request[3]) / 2**20, 2), **measure(url, pid, request, idle)}
            row["plan_after"] = send(url, *cases["valid /v1/plan (24 JPEGs)"])
            rows.append(row)
            print(json.dumps(row), flush=True)
        with httpx.Client(base_url=url) as client:  # lines of /metrics after 0, 100 and 200 made-up requests
            lines = [client.get("/metrics").text.count("\n")]
            for batch in range(2):
                for i in range(100 * batch, 100 * batch + 100):
                    client.request(f"X{i:03d}", f"/made/up/{i}")
                lines.append(client.get("/metrics").text.count("\n"))
            methods = {"input": "made-up methods and paths", "lines_added_by_first_100": lines[1] - lines[0],
                       "lines_added_by_next_100": lines[2] - lines[1]}
    finally:
        proc.terminate()
        proc.wait(60)
    result = {"benchmark": "hostile", "machine": device_name("cpu"), "idle_cpu_per_s": round(idle, 4), "rows": rows,
              "metrics": methods}
    md = ["# Hostile inputs against the service\n",
          "Server: `planner-service serve`, default settings, the embedded checkpoint. CPU s: server CPU from the "
          "send until idle, less the idle drift; peak RSS: growth over the RSS before the request. Machine: "
          f"{result['machine']}.\n",
          md_table(["input", "body MB", "answer", "answer s", "CPU s", "peak RSS growth MB", "valid plan after"],
                   [[r[k] for k in COLUMNS] for r in rows]),
          f"\nLines of /metrics added by 100 requests of made-up methods and paths: "
          f"{methods['lines_added_by_first_100']} (the series of method `other` on the unmatched handler), by 100 "
          f"more: {methods['lines_added_by_next_100']}\n"]
    write_results(result_name("hostile", "cpu", "demo" if args.checkpoint is None else None, args.dtype), result,
                  "\n".join(md), args)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
