"""VAE encode A/B in one process: the working tree's `WanVAE` against the one of a git revision, interleaved.

What it measures: wall time of `WanVAE.encode` on the planner's reference clip (5 frames of 224 x 2688 by
default) for each variant, on the same seeded weights and input, in rounds that run every variant once in an
order that alternates (A B, then B A), so a shared, noisy machine slows both sides alike. Reported per variant:
median, min and spread of the samples; per variant against the first: the median of the per-round ratios
(the figure to quote) and the largest relative difference of the latents (bitwise equal when the change is a
pure speed change), with --fp32-ref also against a float32 encode of the working tree. Warm-up runs are excluded. The last line printed is one JSON object.

Variants: `base` (planner_service/model/vae.py at --base, loaded as a separate module), `new` (the working
tree), `new-refnorm` (the working tree with the whole-tensor reference RMS_norm, isolating the norm's share),
`new-fused` (the working tree with `compile_norms()`), `new-cf` (the working tree, contiguous activations).
With --from-mosaics each variant times the planner's Vis. Enc. instead: uint8 mosaics -> `reference_patches` (the
base side's from preprocess.py at --base) -> `encode_patches`.

    python -m benchmarks.experiments.vae_ab --preset demo --rounds 9
    python -m benchmarks.experiments.vae_ab --preset wan2.2-ti2v-5b --rounds 4 --save --name vae-ab-cpu-5b
    python -m benchmarks.experiments.vae_ab --preset demo --dtype float32 --from-mosaics --rounds 21
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.common import add_output_flags, device_name, md_table, stats, sync, write_results
from planner_service.config import preset, torch_dtype
from planner_service import preprocess
from planner_service import kernels
from planner_service.model import vae as vae_new

log = logging.getLogger("benchmarks.vae_ab")
ROOT = Path(__file__).resolve().parents[2]


def module_at(rev: str, file: str = "planner_service/model/vae.py", name: str = "vae_base"):
    """`file` as it is at git revision `rev` (or in the folder `rev`, a copy of the tree at some revision, where
    there is no git history: `benchmarks/gpu_prep.sh`), imported under its own name."""
    if Path(rev).is_dir():
        src = (Path(rev) / file).read_text()
    else:
        src = subprocess.run(["git", "show", f"{rev}:{file}"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"{name}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def build(variant: str, cfg, state: dict, base_mod, dtype: torch.dtype, device: str):
    mod = base_mod if variant == "base" else vae_new
    model = mod.WanVAE(cfg, decoder=False).eval()
    model.load_state_dict(state)
    model.to(device=device, dtype=dtype)
    kernels.install(model)  # the serving forms (a base from before planner_service/kernels has its own built in)
    if variant == "new-refnorm":
        for m in model.modules():
            if isinstance(m, vae_new.RMSNorm):
                m.impl = vae_new.rms_norm
    elif variant == "new-fused":
        model.compile_norms()
    elif variant == "new-cf":
        model.memory_format = torch.contiguous_format
    return model


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="demo", help="planner preset whose VAE config is used")
    p.add_argument("--base", default="HEAD", help="git revision of the base variant, or a folder holding its files")
    p.add_argument("--variants", default="base,new", help="comma list of base, new, new-refnorm, new-fused, new-cf")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--device", default="cpu")
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--height", type=int, default=224)
    p.add_argument("--width", type=int, default=2688)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fp32-ref", action="store_true", help="also hold every variant against a float32 encode")
    p.add_argument("--from-mosaics", action="store_true",
                   help="time the planner's Vis. Enc.: uint8 mosaics -> reference_patches (each side's own "
                        "preprocess.py) -> encode_patches, instead of encode on a float clip")
    p.add_argument("--name", default=None, help="results file stem (default vae-ab-<device>-<preset>)")
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = preset(args.preset).vae
    dtype, device = torch_dtype(args.dtype), args.device
    variants = args.variants.split(",")
    base_mod = module_at(args.base) if "base" in variants else None
    base_prep = (module_at(args.base, "planner_service/preprocess.py", "preprocess_base")
                 if "base" in variants and args.from_mosaics else None)
    base_rev = (Path(args.base).name if Path(args.base).is_dir() else
                subprocess.run(["git", "rev-parse", "--short", args.base], cwd=ROOT, capture_output=True,
                               text=True).stdout.strip())
    torch.manual_seed(args.seed)
    ref = vae_new.WanVAE(cfg, decoder=False)
    with torch.no_grad():  # non-trivial gammas and biases, so every norm and bias matters
        for name, t in ref.named_parameters():
            if name.endswith("gamma"):
                t.uniform_(0.5, 1.5)
            elif name.endswith("bias"):
                t.normal_(0, 0.02)
    state = ref.state_dict()
    del ref
    g = torch.Generator().manual_seed(args.seed)
    video = (torch.rand(1, 3, args.frames, args.height, args.width, generator=g) * 2 - 1).to(device)
    # The planner's history: frames - 1 uint8 mosaics (B, T, H, W, 3); reference_patches repeats the oldest
    mosaics = torch.randint(0, 256, (1, args.frames - 1, args.height, args.width, 3), generator=g,
                            dtype=torch.uint8).numpy()
    models = {v: build(v, cfg, state, base_mod, dtype, device) for v in variants}

    def encoder(v: str, m):
        if not args.from_mosaics:
            return lambda: m.encode(video)
        prep = base_prep if v == "base" else preprocess
        return lambda: m.encode_patches(prep.reference_patches(mosaics, dtype, device=device))

    encode = {v: encoder(v, m) for v, m in models.items()}
    fp32 = None
    if args.fp32_ref:
        with torch.inference_mode():
            fp32 = encoder("new", build("new", cfg, state, None, torch.float32, device))()

    outs, warm = {}, {}
    with torch.inference_mode():
        for v, m in models.items():
            t0 = time.perf_counter()
            for _ in range(args.warmup):
                outs[v] = encode[v]()
            sync(device)
            warm[v] = (time.perf_counter() - t0) * 1e3
        samples = {v: [] for v in variants}
        for r in range(args.rounds):
            order = variants if r % 2 == 0 else variants[::-1]
            for v in order:
                sync(device)
                t0 = time.perf_counter()
                encode[v]()
                sync(device)
                samples[v].append((time.perf_counter() - t0) * 1e3)
            log.info("round %d: %s", r, {v: round(s[-1]) for v, s in samples.items()})

    first = variants[0]
    scale = float(outs[first].abs().max())
    result = {"preset": args.preset, "vae": dataclasses.asdict(cfg),
              "device": device_name(device), "dtype": args.dtype, "base": base_rev,
              "input": list(mosaics.shape) if args.from_mosaics else list(video.shape),
              "from_mosaics": args.from_mosaics,
              "threads": torch.get_num_threads(), "rounds": args.rounds, "warmup": args.warmup, "variants": {}}
    rows = []
    for v in variants:
        s = stats(samples[v])
        ratios = sorted(a / b for a, b in zip(samples[first], samples[v]))
        ratio = ratios[len(ratios) // 2] if len(ratios) % 2 else sum(ratios[len(ratios) // 2 - 1:][:2]) / 2
        diff = float((outs[v] - outs[first]).abs().max()) / max(scale, 1e-12)
        result["variants"][v] = {**s, "samples": samples[v], "warmup_ms": warm[v],
                                 f"speedup_vs_{first}_median_of_rounds": ratio, f"max_rel_diff_vs_{first}": diff,
                                 f"bitwise_equal_to_{first}": bool(torch.equal(outs[v], outs[first]))}
        if fp32 is not None:
            result["variants"][v]["max_rel_diff_vs_fp32"] = float((outs[v] - fp32).abs().max() / fp32.abs().max())
        rows.append([v, f"{s['median']:.1f}", f"{s['min']:.1f}", f"{s['std']:.1f}", s["n"], f"{ratio:.2f}x",
                     "bitwise" if torch.equal(outs[v], outs[first]) else f"{diff:.1e}",
                     f"{result['variants'][v]['max_rel_diff_vs_fp32']:.1e}" if fp32 is not None else "-"])
    md = [f"# VAE encode A/B, preset `{args.preset}` VAE on {device_name(device)}", "",
          ("Vis. Enc. as the planner runs it (uint8 mosaics -> each side's reference_patches -> encode_patches) "
           if args.from_mosaics else "Encode ") +
          f"of {args.frames} x {args.height}x{args.width}, {args.dtype}, seeded random weights; variants "
          f"interleaved in {args.rounds} rounds (order alternating), {args.warmup} warm-up each excluded; "
          f"`base` = planner_service/model/vae.py{' and preprocess.py' if args.from_mosaics else ''} at "
          f"{base_rev}. Shared 2-core machine: the median of the "
          "per-round ratios is the figure to quote.", "",
          md_table(["variant", "median ms", "min ms", "std ms", "n", f"speedup vs {first} (median of rounds)",
                    f"latents vs {first}", "latents vs float32"], rows), "",
          f"Command: `python -m benchmarks.experiments.vae_ab {' '.join(argv if argv is not None else sys.argv[1:])}`"]
    name = args.name or f"vae-ab-{args.device}-{args.preset}"
    write_results(name, result, "\n".join(md), args)
    print("\n".join(md))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
