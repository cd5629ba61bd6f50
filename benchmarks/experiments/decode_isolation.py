"""Decode isolation: what decoding a request's camera images in supervised worker processes would cost, against
the decode threads the service uses.

A decoder fault (a segfault in libjpeg) kills the process it runs in. Two ways keep it from killing the service:
decode only files on a fuzzed whitelist in threads (the service's way: image_headers.py + the fuzz campaign), or
decode in child processes that a supervisor restarts. This measures the second's price on the request that
dominates the service: /v1/plan's 24 1920x1080 camera JPEGs (planner_service.samples.sample_images) decoded,
resized and cropped into the "demo" preset's mosaics, and the streaming request's 6.
- threads: `decode_frames` on the service's decode pool (DecodePool, 4 threads);
- processes: the same per-image `decode_view` in a ProcessPoolExecutor of 2 or 4 spawned workers (warm: started
  before timing), images sent as bytes and views returned as arrays (pickled through the pool's pipes), then
  copied into the mosaic, as a supervised pool would;
- the whitelist check alone (`read_header` + PNG inflate check do not apply to JPEG: the marker walk).
The variants are sampled round robin after a warm-up; medians and p90 in ms per request and the ratio to threads.
The last line printed is one JSON object.

    .venv/bin/python -m benchmarks.experiments.decode_isolation [--iters 30] [--out benchmarks/results/experiments]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from planner_service.config import preset
from planner_service.preprocess import (
    DEFAULT_LIMITS, DecodePool, _header, decode_camera_set, decode_frames, decode_view)
from planner_service.samples import sample_images

CFG = preset("demo")


def _decode_one(args):
    data, camera, frame = args
    return decode_view(data, CFG, camera, frame)


def _in_processes(pool: ProcessPoolExecutor, images: dict[str, bytes], history: int) -> np.ndarray:
    out = np.empty((history, CFG.view_height, len(CFG.cameras) * CFG.view_width, 3), np.uint8)
    keys = [(c, t) for t in range(history) for c in CFG.cameras]
    jobs = [(images[f"{c}_{t}"] if history > 1 else images[c], c, t) for c, t in keys]
    for (c, t), view in zip(keys, pool.map(_decode_one, jobs)):
        i = CFG.cameras.index(c)
        out[t, :, i * CFG.view_width:(i + 1) * CFG.view_width] = view
    return out


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        name = next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
        flags = next(line for line in out.splitlines() if line.startswith("Flags"))
        isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f" {f}" in flags]
        return f"{name} ({', '.join(isa)})"
    except Exception:  # noqa: BLE001 - a label only
        return platform.processor() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=30, help="timed rounds per variant (default 30)")
    ap.add_argument("--out", type=Path, default=None, help="write decode-isolation.{json,md} here (default: print)")
    args = ap.parse_args()
    full = sample_images(1920, 1080)
    current = {c: full[f"{c}_3"] for c in CFG.cameras}
    threads = DecodePool(4, 48)
    procs = {n: ProcessPoolExecutor(n) for n in (2, 4)}
    for pool in procs.values():
        _in_processes(pool, full, CFG.history)  # start and warm the workers
    def in_threads(im, h):
        return decode_frames(im, CFG, pool=threads) if h > 1 else decode_camera_set(im, CFG, pool=threads)

    variants = {
        "threads (service)": in_threads,
        "2 processes": lambda im, h: _in_processes(procs[2], im, h),
        "4 processes": lambda im, h: _in_processes(procs[4], im, h),
        "header checks alone": lambda im, h: [_header(d, CFG, None, None, True, DEFAULT_LIMITS) for d in im.values()],
    }
    reference = decode_frames(full, CFG, pool=threads)
    assert np.array_equal(_in_processes(procs[2], full, CFG.history), reference)  # the same pixels either way
    times = {(name, req): [] for name in variants for req in ("plan", "stream")}
    for _ in range(3):  # warm-up
        for fn in variants.values():
            fn(full, CFG.history)
    for _ in range(args.iters):
        for name, fn in variants.items():
            for req, im, h in (("plan", full, CFG.history), ("stream", current, 1)):
                t0 = time.perf_counter()
                fn(im, h)
                times[(name, req)].append((time.perf_counter() - t0) * 1e3)
    rows = []
    for req in ("plan", "stream"):
        base = float(np.median(times[("threads (service)", req)]))
        for name in variants:
            xs = times[(name, req)]
            rows.append({"request": req, "variant": name, "median_ms": round(float(np.median(xs)), 2),
                         "p90_ms": round(float(np.percentile(xs, 90)), 2),
                         "ratio_to_threads": round(float(np.median(xs)) / base, 3)})
    result = {"benchmark": "decode-isolation", "cpu": cpu_model(), "iters": args.iters,
              "images": {"plan": 24, "stream": 6, "size": "1920x1080 JPEG q90",
                         "mean_kb": round(sum(map(len, full.values())) / len(full) / 1024, 1)},
              "rows": rows}
    for pool in procs.values():
        pool.shutdown()
    threads.shutdown()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "decode-isolation.json").write_text(json.dumps(result, indent=2) + "\n")
        md = [f"# Decode isolation: threads against supervised worker processes\n",
              f"CPU: {result['cpu']}; {args.iters} rounds, round robin; "
              f"`.venv/bin/python -m benchmarks.experiments.decode_isolation --iters {args.iters}`\n",
              "| request | variant | median ms | p90 ms | x threads |", "|---|---|---|---|---|"]
        md += [f"| {r['request']} | {r['variant']} | {r['median_ms']} | {r['p90_ms']} | {r['ratio_to_threads']} |"
               for r in rows]
        (args.out / "decode-isolation.md").write_text("\n".join(md) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
