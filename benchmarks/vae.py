"""Wan2.2 VAE encode (and decode) speed for the full TI2V-5B config with seeded random weights.

What it measures: wall time of `WanVAE.encode` on the planner's reference clip, 5 frames of 224 x 2688 (six
448 x 224 views side by side) -> 2 latent frames, per variant `{fp32,bf16}-{cf,cl}[-fused]`: float32 or
bfloat16 weights, contiguous or channels_last_3d activations, eager or torch.compile-fused RMS_norm + SiLU.
Warm-up (and compile) time is excluded from the samples and reported on its own. Achieved FLOP/s are given
against the official encode's FLOP count (reference/wan22.md 4.2: 11.232 TFLOP at this size) and against the
FLOPs this implementation executes (counted on the meta device; fewer, because causal-padding taps that see
only zeros are skipped), each held against a matmul peak of the same dtype measured just before the variant
(these machines are shared, so the peak is re-measured per variant and ratios are what to compare).
Then the decode of 2 latent frames: on CPU one 448-wide view by default (the decoder executes ~5x the
encoder's FLOPs per pixel: the full width takes ~30+ s per call there), the full width on CUDA.

float32 on CPU takes about a minute per encode, so its variants warm up on frame 0 alone (every layer runs,
the 4-frame chunk shapes are first seen in the timed runs) and take --fp32-iters samples.

Run: `.venv/bin/python -m benchmarks.vae` (CPU) or `... --device cuda` (GPU).
The last printed line is one JSON object; with --save (or --out DIR) results go to benchmarks/results/vae-<device>.{json,md}. A section
of the markdown that starts with "## Optimization history" (before/after numbers of code changes, from
separate runs) is kept when the file is rewritten.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.common import (
    RESULTS, add_output_flags, device_name, matmul_peak_flops, md_table, result_name, stats, sync, time_ms, write_results)
from planner_service import kernels
from planner_service.config import VAEConfig, torch_dtype
from planner_service.model.vae import RMSNorm, WanVAE, rms_norm

log = logging.getLogger("benchmarks.vae")

# wan22.md 4.2, official encode at 224 x 2688: 2.810 T for frame 0, 8.422 T per further 4-frame chunk.
OFFICIAL_FIRST_FRAME_FLOPS, OFFICIAL_CHUNK_FLOPS, OFFICIAL_PIXELS = 2.810e12, 8.422e12, 224 * 2688
LAYOUTS = {"cf": torch.contiguous_format, "cl": torch.channels_last_3d}
HISTORY = "## Optimization history"


def official_encode_flops(frames: int, height: int, width: int) -> float:
    """The official encode's FLOPs (11.232 T for 5 x 224 x 2688), scaled by pixels for other sizes."""
    if (frames, height, width) == (5, 224, 2688):
        return 11.232e12
    chunks = (frames - 1) // 4
    return (OFFICIAL_FIRST_FRAME_FLOPS + chunks * OFFICIAL_CHUNK_FLOPS) * height * width / OFFICIAL_PIXELS


def kept_history(path: Path) -> str:
    """The hand-kept '## Optimization history' section of an earlier results markdown, if any."""
    text = path.read_text() if path.exists() else ""
    return "\n\n" + text[text.index(HISTORY):].rstrip() if HISTORY in text else ""


def counted_flops(fn) -> float:
    """FLOPs of the convolutions and attention that fn() executes, counted by torch (run it on meta tensors)."""
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return float(counter.get_total_flops())


def set_variant(model: WanVAE, name: str, device: str) -> torch.dtype:
    dtype, layout, *fused = name.split("-")
    model.to(device=device, dtype=torch_dtype(dtype))  # variant names use the short spellings (fp32, bf16)
    model.memory_format = LAYOUTS[layout]
    kernels.install(model)  # the CPU forms of the convs (as the planner's engine installs them)
    if fused:
        model.compile_norms()
    else:
        for m in model.modules():
            if isinstance(m, RMSNorm):
                m.impl = rms_norm
    return torch_dtype(dtype)


def run_variants(model: WanVAE, call, warm_call, variants: list[str], device: str, iters: int, fp32_iters: int,
                 warmup: int) -> dict:
    """Per variant: matmul peak of its dtype, timed warm-up, then the samples."""
    out = {}
    for name in variants:
        dtype = set_variant(model, name, device)
        peak = matmul_peak_flops(device, dtype)
        fp32_cpu = dtype == torch.float32 and torch.device(device).type == "cpu"
        t0 = time.perf_counter()
        for _ in range(warmup):
            (warm_call if fp32_cpu else call)(model)
        sync(device)
        warm_ms = (time.perf_counter() - t0) * 1e3
        samples = time_ms(lambda: call(model), device, warmup=0, iters=fp32_iters if fp32_cpu else iters)
        out[name] = {**stats(samples), "samples": samples, "warmup_ms": warm_ms, "matmul_peak_flops": peak}
        log.info("%s: median %.1f ms, samples %s, warm-up %.0f ms, peak %.2f TFLOP/s", name, out[name]["median"],
                 [round(s) for s in samples], warm_ms, peak / 1e12)
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--variants", default=None,
                   help="comma list of {fp32,bf16}-{cf,cl}[-fused]; default all on CPU, the bf16 ones on CUDA")
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--height", type=int, default=224)
    p.add_argument("--width", type=int, default=2688)
    p.add_argument("--warmup", type=int, default=None, help="default 1 on CPU, 3 on CUDA")
    p.add_argument("--iters", type=int, default=None, help="default 3 on CPU, 20 on CUDA")
    p.add_argument("--fp32-iters", type=int, default=2, help="samples of the float32 variants on CPU")
    p.add_argument("--decode-latents", type=int, default=2, help="0 skips the decode")
    p.add_argument("--decode-width", type=int, default=None, help="default 448 on CPU, --width on CUDA")
    p.add_argument("--decode-variants", default=None, help="default: the fastest encode variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None, help="results file stem (default vae-<machine>-wan2.2-ti2v-5b)")
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    device = args.device
    cuda = torch.device(device).type == "cuda"
    warmup = args.warmup if args.warmup is not None else (3 if cuda else 1)
    iters = args.iters or (20 if cuda else 3)
    all_variants = ["fp32-cf", "fp32-cl", "bf16-cf", "bf16-cl", "bf16-cl-fused"]
    variants = args.variants.split(",") if args.variants else [v for v in all_variants if not cuda or "bf16" in v]
    cfg = VAEConfig()
    shape = (1, 3, args.frames, args.height, args.width)
    official = official_encode_flops(args.frames, args.height, args.width)
    with torch.device("meta"):
        meta = WanVAE(cfg)
        executed = counted_flops(lambda: meta.encode(torch.empty(shape)))

    g = torch.Generator().manual_seed(args.seed)
    video = (torch.rand(shape, generator=g) * 2 - 1).to(device)  # (1, 3, T, H, W) in [-1, 1]
    torch.manual_seed(args.seed)
    encoder = WanVAE(cfg, decoder=False).eval()
    enc = run_variants(encoder, lambda m: m.encode(video), lambda m: m.encode(video[:, :, :1]), variants, device,
                       iters, args.fp32_iters, warmup)
    del encoder

    rows, enc_out = [], {}
    for name, s in enc.items():
        sec, peak = s["median"] / 1e3, s["matmul_peak_flops"]
        enc_out[name] = {**s, "official_flops_per_s": official / sec, "executed_flops_per_s": executed / sec,
                         "executed_fraction_of_peak": executed / sec / peak}
        rows.append([name, f"{s['median']:.0f}", f"{s['min']:.0f}", f"{s['std']:.0f}", s["n"], f"{s['warmup_ms']:.0f}",
                     f"{official / sec / 1e12:.2f}", f"{executed / sec / 1e12:.2f}", f"{peak / 1e12:.2f}",
                     f"{executed / sec / peak:.0%}"])
    best = min(enc, key=lambda k: enc[k]["median"])
    base = "fp32-cf" if "fp32-cf" in enc else variants[0]
    speedups = {k: enc[base]["median"] / v["median"] for k, v in enc.items()}

    payload = {"device": device_name(device), "input": list(shape), "official_encode_flops": official,
               "executed_encode_flops": executed, "encode": enc_out, "encode_speedup_vs_" + base: speedups,
               "fastest_encode": best, "warmup": warmup, "iters": iters, "fp32_iters": args.fp32_iters}
    md = [f"# Wan2.2 VAE on {device_name(device)}", "",
          f"Encode of {args.frames} frames of {args.height}x{args.width} (full VAEConfig, seeded random weights). "
          f"Official FLOPs {official / 1e12:.3f} T; executed {executed / 1e12:.3f} T (causal taps that see only "
          "zero padding are skipped). Peak = bf16/fp32 matmul measured just before each variant; "
          "'of peak' = executed FLOP/s / peak. cf = contiguous, cl = channels_last_3d, fused = compiled RMS_norm+SiLU.",
          "", md_table(["variant", "median ms", "min ms", "std ms", "n", "warm-up ms", "official TFLOP/s",
                        "executed TFLOP/s", "peak TFLOP/s", "of peak"], rows), "",
          f"Speedup vs {base} (same run): " + ", ".join(f"{k} {v:.2f}x" for k, v in speedups.items()) + "."]

    if args.decode_latents:
        dec_w = args.decode_width or (args.width if cuda else 448)
        zshape = (1, cfg.z_dim, args.decode_latents, args.height // 16, dec_w // 16)
        with torch.device("meta"):
            dec_flops = counted_flops(lambda: meta.decode(torch.empty(zshape)))
        z = torch.randn(zshape, generator=g).to(device)
        torch.manual_seed(args.seed)
        full = WanVAE(cfg).eval()
        dvars = (args.decode_variants or best).split(",")
        dec = run_variants(full, lambda m: m.decode(z), lambda m: m.decode(z[:, :, :1]), dvars, device,
                           max(1, iters - 1), 1, warmup)
        del full
        dec_rows = []
        for name, s in dec.items():
            sec = s["median"] / 1e3
            s["executed_flops_per_s"] = dec_flops / sec
            dec_rows.append([name, f"{s['median']:.0f}", f"{s['min']:.0f}", s["n"], f"{dec_flops / sec / 1e12:.2f}",
                             f"{dec_flops / sec / s['matmul_peak_flops']:.0%}"])
        payload.update({"decode_latents": list(zshape), "executed_decode_flops": dec_flops, "decode": dec})
        md += ["", f"Decode of {args.decode_latents} latent frames {zshape[3]}x{zshape[4]} -> "
               f"{1 + 4 * (args.decode_latents - 1)} frames of {args.height}x{dec_w} "
               f"(executed {dec_flops / 1e12:.3f} T):", "",
               md_table(["variant", "median ms", "min ms", "n", "executed TFLOP/s", "of peak"], dec_rows)]

    name = args.name or result_name("vae", device, "wan2.2-ti2v-5b")
    write_results(name, payload, "\n".join(md) + kept_history(RESULTS / f"{name}.md"), args)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
