"""Preprocessing benchmark: decoding one request's 24 camera JPEGs into mosaics, naive against the fast path.

The benchmark draws its own inputs: 6 cameras x 4 frames of a 1920x1080 road scene (sky gradient with clouds,
a road with lane markings in perspective, buildings, cars, trees, grass texture and sensor noise), encoded as
JPEG at quality 90, so each file is about as large as a real camera frame (the sizes are reported). On them,
in one run, for the real view sizes (preset "demo": 455x256 resize, 448x224 crop):
- naive: full-resolution decode + resize, one thread (`decode_frames(fast=False)` on a one-thread pool);
- the variants in between (full decode on all cores; reduced-scale decode on one thread);
- the fast path: reduced-scale decode in threads (`decode_frames(fast=True)` on the default pool);
- floors and alternatives: OpenCV's reduced-scale decode alone (no resize, crop or copy) on all cores, and the
  same through simplejpeg (libjpeg-turbo with its fast-DCT/upsampling options) where it is installed;
- the pixel difference of the fast path against the naive path (mean and max abs, 8-bit units);
- `reference_clip` for one request's mosaics (uint8 -> [-1, 1] float clip) on the CPU.
Each variant reports median ms for all 24 images, ms per image and compressed MB/s; warm-up is excluded and the
variants are sampled round robin.
The last line printed is one JSON object.

    python -m benchmarks.preprocess [--iters 15]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from benchmarks.common import add_output_flags, device_name, md_table, result_name, stats, time_ms, write_results

from planner_service.config import preset
from planner_service.preprocess import decode_frames, default_pool, reference_clip

log = logging.getLogger("bench.preprocess")


def road_scene(seed: int, w: int = 1920, h: int = 1080) -> np.ndarray:
    """A drawn road scene with camera-like texture: uint8 (h, w, 3) BGR."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float32)
    hz = int(h * rng.uniform(0.42, 0.5))  # horizon row
    t = np.linspace(0, 1, hz)[:, None, None]
    img[:hz] = (1 - t) * np.array([235, 170, 110]) + t * np.array([250, 225, 205])  # sky gradient
    img[hz:] = np.array([70, 120, 85])  # grass

    def blotches(cell: int, ch: int) -> np.ndarray:  # smooth noise with features about `cell` pixels wide
        small = rng.normal(0, 1, (h // cell, w // cell, ch)).astype(np.float32)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, ch)

    img[:hz] += 10 * blotches(90, 1)[:hz]  # clouds
    img[hz:] += (14 * blotches(40, 1) + 8 * blotches(20, 3) + 6 * blotches(6, 1))[hz:]  # terrain and grass
    cx = w / 2 + rng.uniform(-150, 150)  # vanishing point
    road = np.array([[cx - 40, hz], [cx + 40, hz], [w * 0.95, h], [w * 0.05, h]], np.int32)
    cv2.fillPoly(img, [road], (95, 95, 98))
    for lane in (-1 / 3, 1 / 3):  # dashed lane markings, longer and wider towards the camera
        def x_at(y: float) -> float:
            d = (y - hz) / (h - hz)
            return cx + lane * (d * w * 0.9 + 80 * (1 - d))
        for k in range(14):
            y0, y1 = hz + (h - hz) * (k / 14) ** 1.6, hz + (h - hz) * ((k + 0.5) / 14) ** 1.6
            half = 1 + 9 * (y0 - hz) / (h - hz)
            dash = [[x_at(y0) - half, y0], [x_at(y0) + half, y0], [x_at(y1) + 2 * half, y1], [x_at(y1) - 2 * half, y1]]
            cv2.fillPoly(img, [np.array(dash, np.int32)], (235, 235, 235))
    for _ in range(rng.integers(8, 14)):  # buildings with windows
        x, bw, bh = rng.uniform(0, w), rng.uniform(60, 260), rng.uniform(80, 300)
        cv2.rectangle(img, (int(x), int(hz - bh)), (int(x + bw), hz + 5), tuple(rng.uniform(40, 200, 3).tolist()), -1)
        for wy in range(int(hz - bh + 10), hz - 10, 30):
            for wx in range(int(x + 8), int(x + bw - 15), 28):
                cv2.rectangle(img, (wx, wy), (wx + 12, wy + 16), (60, 50, 40), -1)
    for _ in range(rng.integers(3, 7)):  # cars on the road, larger when nearer
        y = rng.uniform(hz + 40, h - 100)
        s = 0.2 + 1.6 * (y - hz) / (h - hz)
        x = cx + rng.uniform(-300, 300) * s
        cv2.rectangle(img, (int(x), int(y)), (int(x + 180 * s), int(y + 90 * s)),
                      tuple(rng.uniform(20, 230, 3).tolist()), -1)
    for _ in range(rng.integers(10, 20)):  # trees beside the road
        x, r = rng.choice([rng.uniform(0, w * 0.3), rng.uniform(w * 0.7, w)]), rng.uniform(30, 90)
        cv2.circle(img, (int(x), int(hz - r * 0.5)), int(r), (40, 110 + rng.uniform(-20, 20), 50), -1)
    # Sensor noise (luma + chroma), then the lens' slight blur.
    img += 3.0 * rng.normal(0, 1, (h, w, 1)).astype(np.float32) + rng.normal(0, 1.5, (h, w, 3)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 0.7), 0, 255).astype(np.uint8)


def make_images(cfg) -> dict[str, bytes]:
    """24 JPEGs keyed '{camera}_{t}', quality 90, each camera and frame a different scene."""
    return {f"{c}_{t}": cv2.imencode(".jpg", road_scene(7 * t + i), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
            for t in range(cfg.history) for i, c in enumerate(cfg.cameras)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=15)
    add_output_flags(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = preset("demo")
    images = make_images(cfg)
    sizes = np.array([len(b) for b in images.values()]) / 1e3
    total_mb = sizes.sum() / 1e3
    log.info("%d JPEGs 1920x1080 q90: %.0f-%.0f KB (mean %.0f), %.2f MB", len(sizes), sizes.min(), sizes.max(),
             sizes.mean(), total_mb)

    cores = os.cpu_count() or 1
    one = ThreadPoolExecutor(1)
    pool = default_pool()
    datas = [np.frombuffer(b, np.uint8) for b in images.values()]
    reduced_flag = cv2.IMREAD_REDUCED_COLOR_4 | cv2.IMREAD_IGNORE_ORIENTATION  # 1920x1080 -> 480x270 covers 455x256
    variants = {
        "naive: full decode + resize, 1 thread": lambda: decode_frames(images, cfg, fast=False, pool=one),
        "full decode + resize, threads": lambda: decode_frames(images, cfg, fast=False),
        "reduced decode + resize, 1 thread": lambda: decode_frames(images, cfg, fast=True, pool=one),
        "fast path: reduced decode + resize, threads": lambda: decode_frames(images, cfg),
        "floor: OpenCV reduced decode only, threads": lambda: list(
            pool.map(lambda d: cv2.imdecode(d, reduced_flag), datas)),
    }
    try:
        import simplejpeg

        def sj(**opts):
            return lambda: list(pool.map(lambda b: simplejpeg.decode_jpeg(
                b, "BGR", min_width=cfg.resize_width, min_height=cfg.resize_height, **opts), images.values()))
        variants["simplejpeg reduced decode only, threads"] = sj()
        variants["simplejpeg reduced decode only, fastdct+fastupsample, threads"] = sj(fastdct=True, fastupsample=True)
    except ImportError:
        log.info("simplejpeg not installed: its variants are skipped")

    # Round robin: one sample of every variant per round, so load from other work on a shared machine falls
    # on all variants alike and the ratios stay fair.
    for fn in variants.values():
        time_ms(fn, "cpu", warmup=2, iters=0)
    samples = {name: [] for name in variants}
    for _ in range(args.iters):
        for name, fn in variants.items():
            samples[name] += time_ms(fn, "cpu", warmup=0, iters=1)
    results = {}
    for name, ms in samples.items():
        s = stats(ms)
        results[name] = {**s, "ms_per_image": s["median"] / len(images), "mb_per_s": total_mb / (s["median"] / 1e3)}
        log.info("%-66s %7.1f ms  (%.2f ms/image, %.0f MB/s)", name, s["median"], results[name]["ms_per_image"],
                 results[name]["mb_per_s"])
    naive_name, fast_name = list(variants)[0], list(variants)[3]
    for r in results.values():
        r["speedup_vs_naive"] = results[naive_name]["median"] / r["median"]

    full = decode_frames(images, cfg, fast=False).astype(np.int16)
    diff = np.abs(decode_frames(images, cfg, fast=True).astype(np.int16) - full)
    mosaics = decode_frames(images, cfg)[None]  # (1, T, H, 6W, 3)
    clip_ms = stats(time_ms(lambda: reference_clip(mosaics), "cpu", warmup=2, iters=args.iters))

    fast = results[fast_name]
    floor = results["floor: OpenCV reduced decode only, threads"]["median"]
    alternatives = {n: floor / r["median"] for n, r in results.items() if n.startswith("simplejpeg")}
    payload = {
        "device": device_name("cpu"), "cores": cores, "opencv": cv2.__version__, "preset": cfg.name,
        "images": len(images), "image_size": [1920, 1080], "jpeg_quality": 90,
        "jpeg_kb": {"min": float(sizes.min()), "mean": float(sizes.mean()), "max": float(sizes.max())},
        "total_mb": float(total_mb), "variants": results,
        "fast_vs_full_abs_diff": {"mean": float(diff.mean()), "max": int(diff.max()),
                                  "p99": float(np.percentile(diff, 99))},
        "alternative_decoder_speed_vs_opencv": alternatives,
        "reference_clip_ms": clip_ms, "reference_clip_shape": list(reference_clip(mosaics).shape),
        "goals": {"speedup_vs_naive": fast["speedup_vs_naive"], "speedup_goal": 2.5,
                  "fast_ms": fast["median"], "fast_ms_goal": 60.0,
                  "met": fast["speedup_vs_naive"] >= 2.5 and fast["median"] <= 60.0},
    }
    rows = [[n, f"{r['median']:.1f} ± {r['std']:.1f}", f"{r['ms_per_image']:.2f}", f"{r['mb_per_s']:.0f}",
             f"{r['speedup_vs_naive']:.2f}x"] for n, r in results.items()]
    md = "\n".join([
        f"# Preprocessing: 24 camera JPEGs -> mosaics ({payload['device']}, OpenCV {cv2.__version__})",
        "",
        f"Inputs: 24 drawn road scenes, 1920x1080, JPEG quality 90, {sizes.min():.0f}-{sizes.max():.0f} KB "
        f"(mean {sizes.mean():.0f} KB, {total_mb:.2f} MB in all). Output: 4 mosaics of "
        f"{cfg.view_height}x{cfg.mosaic_width} (resize {cfg.resize_width}x{cfg.resize_height}, crop "
        f"{cfg.view_width}x{cfg.view_height}). Median of {args.iters} rounds (variants sampled round robin), "
        "warm-up excluded.",
        "",
        md_table(["variant", "ms for 24 (median ± std)", "ms / image", "compressed MB/s", "vs naive"], rows),
        "",
        f"Fast path against naive: mean abs diff {diff.mean():.3f}, p99 {np.percentile(diff, 99):.0f}, "
        f"max {diff.max()} (8-bit units). Naive shrinks 1920x1080 by 4.2x with INTER_AREA; the fast path decodes at "
        "1/4 scale (480x270, libjpeg DCT scaling) and shrinks the last 1.05x bilinearly: the difference is both.",
        f"Goal (fast path >= 2.5x naive and <= 60 ms): {'met' if payload['goals']['met'] else 'NOT met'} "
        f"({fast['speedup_vs_naive']:.2f}x, {fast['median']:.1f} ms).",
        *[f"{n}: {x:.3f}x the speed of OpenCV's reduced decode." for n, x in alternatives.items()],
        f"reference_clip of one request {tuple(mosaics.shape)} -> {tuple(payload['reference_clip_shape'])}: "
        f"{clip_ms['median']:.1f} ms on the CPU.",
    ])
    write_results(result_name("preprocess", "cpu", "demo"), payload, md, args)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
