"""`planner-service bench` (and `benchmarks/latency.py`): build or load the model, measure the ceilings, time the
paths, print the paper-layout tables and, with `--save` or `--out DIR`, write them.

The action path is a `Planner` (the service's class) with the engine `--engine`, and the imagine path the same
planner asked to imagine (POST /v1/imagine's work; the model then holds the video branch, as joint and nomask
need it, and a checkpoint must be a two-branch one); `--engines` adds rows for
other engines on the same model, each first checked against the eager reference sampler (the planner's
start-up self-check) with its set-up (compile or capture) time reported apart. Tables are written after every
path, so a run cut short keeps what it measured. The last line printed is one JSON object.

    planner-service bench --preset small --warmup 1 --samples 5
    planner-service bench --checkpoint weights/demo --paths action --save     # the served demo, as served
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import time
from pathlib import Path
from typing import Any

import torch

from planner_service.bench.clock import device_name, device_slug, matmul_peak_flops, memory_bandwidth
from planner_service.bench.paths import Pipelines, time_path
from planner_service.bench.report import DECODE_CHOICE, PAPER, PATHS, markdown, plot
from planner_service.bench.work import cfg_steps, floors, stage_work
from planner_service.cli import PRESET_NAMES, HelpFormatter, comma_list, device_arg
from planner_service.config import DTYPE_ALIASES, DTYPE_NAMES, ENGINES, ConfigError, dtype_name, preset
from planner_service.imagine import checkpoint_has_video
from planner_service.model.seeded import seeded_model
from planner_service.planner import Planner, load_model, serving_dtype

log = logging.getLogger(__name__)

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"  # where --save writes
VAE_LAYOUTS = {"contiguous": torch.contiguous_format, "channels_last_3d": torch.channels_last_3d}
VIDEO_PATHS = {"joint", "nomask", "imagine"}  # the paths that need the video branch


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="planner-service bench", formatter_class=HelpFormatter,
                                description="Latency of the paper's three inference paths and the served imagine "
                                "path, stage by stage, beside the paper's tables and the hardware floor.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default="wan2.2-ti2v-5b", choices=PRESET_NAMES,
                     help="config preset with seeded random weights")
    src.add_argument("--checkpoint", default=None, help="checkpoint directory instead of random weights "
                     "(default: --preset's seeded random weights)")
    p.add_argument("--device", type=device_arg, default="cuda" if torch.cuda.is_available() else "cpu",
                   help="cpu, cuda or cuda:N (default: cuda where torch sees a GPU, else cpu)")
    p.add_argument("--dtype", default=None, choices=[*DTYPE_NAMES, *DTYPE_ALIASES],
                   help="default bfloat16 (a checkpoint: its own) where the device computes it natively, else "
                        "float32, as the planner chooses")
    p.add_argument("--batch", type=int, default=1, help="plans per timed call")
    p.add_argument("--warmup", type=int, default=5, help="untimed calls per path before the samples")
    p.add_argument("--samples", type=int, default=30, help="timed calls per path")
    p.add_argument("--steps", type=int, default=2, help="Euler steps (the config's num_steps)")
    p.add_argument("--paths", type=comma_list(PATHS), default=",".join(PATHS),
                   help=f"paths to time, comma list of {', '.join(PATHS)}")
    p.add_argument("--engine", default="eager", choices=ENGINES, help="the action path's engine")
    p.add_argument("--engines", type=comma_list(ENGINES), default=None,
                   help=f"also time the action path with these engines on the same model, comma list of "
                        f"{', '.join(ENGINES)}: rows action[<engine>] (default: none)")
    p.add_argument("--vae-layout", default="auto", choices=["auto", "contiguous", "channels_last_3d"],
                   help="VAE activation layout (auto: the VAE's own choice for the weight dtype)")
    p.add_argument("--vae-compile-norms", action="store_true", help="fuse the VAE's RMS_norm + SiLU (torch.compile)")
    p.add_argument("--peak-n", type=int, default=None, help="matmul size of the peak measurement (default: 8192 GPU, "
                   "2048 CPU)")
    p.add_argument("--bandwidth-mb", type=int, default=None,
                   help="copy size of the bandwidth measurement in MiB (default: 2048 GPU, 512 CPU)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights and inputs")
    p.add_argument("--save", action="store_true", help=f"write the results to {RESULTS}")
    p.add_argument("--out", default=None, help="write the results to this folder instead (default: print only)")
    p.add_argument("--name", default=None, help="result file stem (default <device>-<preset>)")
    p.add_argument("--plot", action="store_true", help="also write <name>.png (needs matplotlib, the dev extra)")
    return p


def _source_version() -> dict[str, Any]:
    """The commit the package was run from and its uncommitted files, so a figure can be traced to code."""
    root = Path(__file__).resolve().parents[2]
    try:
        git = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True, text=True,  # noqa: E731
                                        timeout=10, check=True).stdout
        dirty = [line[3:] for line in git("status", "--porcelain", "--", "planner_service").splitlines()]
        return {"commit": git("rev-parse", "HEAD").strip(), "uncommitted": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "uncommitted": None}


def _default_dtype(device: torch.device) -> str:
    """What the planner computes bf16 weights in on `device` (`serving_dtype`)."""
    return dtype_name(serving_dtype("bfloat16", device))


def _planner(model, engine: str, batch: int, info, result: dict) -> Planner:
    """A Planner with `engine` on the shared model, warmed (compiled/captured) and self-checked; its set-up time
    and self-check go into result."""
    t0 = time.perf_counter()
    planner = Planner(model, model.cfg, info, engine=engine, max_batch_size=batch)
    planner.engine.warm_up()
    result["setup_s"][f"engine {engine}"] = time.perf_counter() - t0
    check = planner.self_check()
    result["engine_check"][engine] = check
    log.info("engine %s: set-up %.1f s, self-check %s", engine, result["setup_s"][f"engine {engine}"],
             json.dumps({k: v for k, v in check.items() if k in ("max_rel_diff", "tolerance", "ok")}))
    if not check["ok"]:
        raise ConfigError(f"engine {engine} fails the self-check: {check}")
    return planner


def run(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    paths, extra = args.paths, args.engines or []  # names checked by the parser (comma_list)
    branches = ("action", "video") if set(paths) & VIDEO_PATHS else ("action",)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed shapes: let cuDNN pick the fastest conv algorithms
    setup: dict[str, float] = {}
    t0 = time.perf_counter()
    info = None
    if args.checkpoint:
        if "video" in branches:
            checkpoint_has_video(args.checkpoint)  # a deploy checkpoint: refused before any weight is read
        model, info = load_model(args.checkpoint, device, args.dtype, branches)
        weights = f"checkpoint {info.name} ({info.sha256[:12]})"
    else:
        dtype = dtype_name(args.dtype or _default_dtype(device))
        # Where bf16 would widen to float32 (no native bf16), the weights are bf16 values, as a bf16 checkpoint's.
        stored = torch.bfloat16 if args.dtype is None and dtype == "float32" else None
        model = seeded_model(preset(args.preset), args.seed, branches=branches, dtype=dtype, device=device,
                             stored=stored)
        weights = f"seeded random weights (seed {args.seed}{', bf16 values' if stored else ''})"
    if args.steps != model.cfg.num_steps:
        model.cfg = model.cfg.replace(num_steps=args.steps)
        model.prepare()
    cfg = model.cfg
    dtype = dtype_name(model.compute_dtype)
    if args.vae_layout != "auto":
        model.vae.memory_format = VAE_LAYOUTS[args.vae_layout]
    if args.vae_compile_norms:
        model.vae.compile_norms()
    setup["build"] = time.perf_counter() - t0
    log.info("built %s (%s, %s) on %s in %.1f s", cfg.name, dtype, "+".join(branches), device, setup["build"])

    peak = matmul_peak_flops(device, model.compute_dtype, n=args.peak_n)  # the ceilings, same run and device
    bw = memory_bandwidth(device, mbytes=args.bandwidth_mb)
    log.info("matmul peak %.2f TFLOP/s (%s), copy bandwidth %.1f GB/s", peak / 1e12, dtype, bw / 1e9)
    result = {
        "preset": cfg.name, "device": device_name(device), "device_slug": device_slug(device), "dtype": dtype,
        "batch": args.batch, "warmup": args.warmup, "samples": args.samples, "steps": cfg_steps(cfg),
        "engine": args.engine, "vae_layout": args.vae_layout, "vae_compile_norms": args.vae_compile_norms,
        "weights": weights, "branches": list(branches), "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "decode": DECODE_CHOICE,
        "ceilings": {"matmul_peak_tflops": peak / 1e12, "bandwidth_gbs": bw / 1e9},
        "setup_s": setup, "engine_check": {}, "engine_errors": {}, "source": _source_version(),
        "paths": {}, "paper": PAPER,
    }
    pipes = Pipelines(_planner(model, args.engine, args.batch, info, result), args.batch)
    # The main engine's action path and the other paths first, then the extra engines: the tables are written
    # after every path, so a run cut short (a time limit, an engine that fails to compile) keeps what it measured.
    order = [("action", args.engine)] if "action" in paths else []
    order += [(key, None) for key in paths if key != "action"]
    order += [("action", e) for e in extra if e != args.engine and "action" in paths]
    timed: list[tuple[str, str]] = []  # (result key, path)
    for path, engine in order:
        key = path if engine in (None, args.engine) else f"action[{engine}]"
        if engine not in (None, args.engine):
            try:
                pipes.planner.engine.release()  # the next engine sets the model up its own way (`kernels.install`)
                pipes.planner = _planner(model, engine, args.batch, info, result)
            except Exception as e:  # noqa: BLE001  an extra engine's failure must not lose the other figures
                log.exception("engine %s failed; skipped", engine)
                result["engine_errors"][engine] = repr(e)
                continue
        log.info("timing %s: %d warm-up, %d samples", key, args.warmup, args.samples)
        t1 = time.perf_counter()
        stages = time_path(getattr(pipes, path), args.warmup, args.samples)
        log.info("%s: %s (%.1f s)", key, json.dumps({k: round(v["mean"], 2) for k, v in stages.items() if v}),
                 time.perf_counter() - t1)
        result["paths"][key] = {"stages": stages, "floor": floors(stage_work(model, path, args.batch), stages,
                                                                  peak, bw)}
        timed.append((key, path))
        _ratios(result)
        _write(result, args, device)
    # The ceilings again after the timings: on a shared host a slow stretch can only lower a measurement, so the
    # floors take the higher of the two (the stricter floor); both are reported.
    peak_after = matmul_peak_flops(device, model.compute_dtype, n=args.peak_n)
    bw_after = memory_bandwidth(device, mbytes=args.bandwidth_mb)
    log.info("after: matmul peak %.2f TFLOP/s, copy bandwidth %.1f GB/s", peak_after / 1e12, bw_after / 1e9)
    result["ceilings"].update(matmul_peak_tflops_after=peak_after / 1e12, bandwidth_gbs_after=bw_after / 1e9)
    peak, bw = max(peak, peak_after), max(bw, bw_after)
    for key, path in timed:
        res = result["paths"][key]
        res["floor"] = floors(stage_work(model, path, args.batch), res["stages"], peak, bw)
    _write(result, args, device)
    return result


def _ratios(result: dict) -> None:
    paths = result["paths"]
    a = paths.get("action")
    if a:
        result["ratios"] = {f"{k} total / action total": v["stages"]["total"]["mean"] / a["stages"]["total"]["mean"]
                            for k, v in paths.items() if k != "action"}


def _write(result: dict, args: argparse.Namespace, device: torch.device) -> None:
    """Write <name>.json / .md (/ .png) only when asked: --out DIR, or --save (benchmarks/results)."""
    if not (args.save or args.out):
        return
    out = Path(args.out) if args.out else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    name = args.name or f"{device_slug(device)}-{result['preset']}"
    (out / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"{name}.md").write_text(markdown(result) + "\n")
    if args.plot:
        plot(result, out / f"{name}.png")
    log.info("wrote %s", out / f"{name}.json")


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    p = parser()
    args = p.parse_args(argv)
    if args.plot and not (args.save or args.out):
        p.error("--plot writes a file: add --save or --out DIR")
    result = run(args)
    print(markdown(result))
    print(json.dumps(result))
    return result
