"""Our core generation against the diffusers peer (WanTransformer3DModel) at the same widths, side by side.

What it measures, in one run on one device, in interleaved rounds (order alternating) so a shared machine slows
every side alike:
- ours: the engine's core generation (prefix pass into the K/V cache + `num_steps` cached action steps), the
  service's code, on a DiT of --layers blocks at the preset's widths;
- peer, uncached: `num_steps` forwards of diffusers' WanTransformer3DModel (same widths and block count) over
  the reference latents (2 latent frames, 1176 tokens): what a Wan pipeline without a cache runs per plan;
- peer, joint: `num_steps` forwards over the reference + future latents (5 latent frames, 2940 tokens), the
  joint action-video form without SV-WAM's mask or cache.
The peer runs as diffusers ships it: per-token timesteps (the TI2V pipeline's expand_timesteps), the 512-row
text context embedded and projected to cross-attention K/V in every forward, its own attention processor.
Weights are random (latency does not depend on values); the dtype is the same on both sides. Warm-up excluded.
Speedups are medians over rounds of peer / ours. The last line printed is one JSON object.

diffusers is a benchmark-only extra (`pip install -e .[peer]`).

    python -m benchmarks.peer --layers 2 --rounds 5 --save
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import statistics
import sys

import torch

from benchmarks.common import add_output_flags, device_name, md_table, result_name, stats, time_ms, write_results

from planner_service.model.seeded import seeded_model
from planner_service.config import dtype_name, preset, torch_dtype
from planner_service.engine import Engine

log = logging.getLogger("bench.peer")


def peer_model(cfg, layers: int, dtype: torch.dtype, device: str):
    from diffusers import WanTransformer3DModel

    d = cfg.dit
    with torch.device(device):
        model = WanTransformer3DModel(
            patch_size=d.patch_size, num_attention_heads=d.num_heads, attention_head_dim=d.head_dim,
            in_channels=d.in_dim, out_channels=d.out_dim, text_dim=d.text_dim, freq_dim=d.freq_dim,
            ffn_dim=d.ffn_dim, num_layers=layers, cross_attn_norm=True, qk_norm="rms_norm_across_heads",
            eps=d.eps, rope_max_seq_len=d.rope_max_positions)
    return model.to(dtype).eval().requires_grad_(False)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="wan2.2-ti2v-5b", help="widths from this preset")
    p.add_argument("--layers", type=int, default=2, help="DiT blocks on both sides")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--name", default=None, help="result file stem (default peer-<machine>-<preset>-<layers>blocks-<dtype>)")
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    dtype, dev = torch_dtype(args.dtype), args.device
    cfg = preset(args.preset)
    cfg = cfg.replace(dit=dataclasses.replace(cfg.dit, num_layers=args.layers))
    ours = seeded_model(cfg, branches=("action",), dtype=dtype, device=dev)
    engine = Engine(ours, max_batch_size=1)
    engine.warm_up()
    x = cfg.dummy_inputs(batch=1, seed=0, device=dev)
    peer = peer_model(cfg, args.layers, dtype, dev)
    g = torch.Generator().manual_seed(0)
    lh, lw = cfg.latent_hw
    ref = torch.randn(1, cfg.vae.z_dim, cfg.ref_latent_frames, lh, lw, generator=g).to(dev, dtype)
    joint = torch.randn(1, cfg.vae.z_dim, cfg.ref_latent_frames + cfg.fut_latent_frames, lh, lw,
                        generator=g).to(dev, dtype)
    text = torch.randn(1, cfg.dit.text_len, cfg.dit.text_dim, generator=g).to(dev, dtype)
    steps = cfg.schedule()[:-1]

    def peer_path(latents):
        tokens = latents.shape[2] * (lh // 2) * (lw // 2)
        for t in steps:
            ts = torch.full((1, tokens), 1000.0 * t, device=dev)
            ts[:, :cfg.ref_tokens] = 0.0  # reference tokens clean, as the TI2V recipe
            peer(hidden_states=latents, timestep=ts, encoder_hidden_states=text, return_dict=False)

    paths = {"ours: prefix + cached steps": lambda: engine.generate(x["state"], x["z_ref"], x["a_t"]),
             "peer: uncached forwards": lambda: peer_path(ref),
             "peer: joint forwards": lambda: peer_path(joint)}
    samples: dict[str, list[float]] = {k: [] for k in paths}
    with torch.inference_mode():
        for fn in paths.values():
            fn()
        for r in range(args.rounds):
            for k in (list(paths) if r % 2 == 0 else list(paths)[::-1]):
                samples[k] += time_ms(paths[k], dev, 0, 1)
            log.info("round %d: %s", r, {k: round(v[-1]) for k, v in samples.items()})
    ours_k = "ours: prefix + cached steps"
    speedup = {k: statistics.median(a / b for a, b in zip(samples[k], samples[ours_k])) for k in paths}
    payload = {"preset": cfg.name, "layers": args.layers, "dtype": dtype_name(args.dtype), "device": device_name(dev),
               "steps": len(steps), "rounds": args.rounds, "paths": {k: stats(v) for k, v in samples.items()},
               "speedup_of_ours": speedup, "samples": samples}
    import diffusers

    payload["diffusers"] = diffusers.__version__
    rows = [[k, f"{payload['paths'][k]['median']:.1f}", f"{payload['paths'][k]['min']:.1f}", f"{speedup[k]:.2f}x"]
            for k in paths]
    md = [f"# Core generation vs the diffusers peer, `{cfg.name}` widths, {args.layers} blocks, on {device_name(dev)}",
          "", f"{dtype_name(args.dtype)}, batch 1, {len(steps)} steps; peer = diffusers {diffusers.__version__} "
          "WanTransformer3DModel as shipped (per-token timesteps, text embedded and projected every forward). "
          f"{args.rounds} interleaved rounds, warm-up excluded; speedup = median over rounds of that path / ours. "
          "Shared 2-core machine: same-run ratios are the figures.", "",
          md_table(["path", "median ms", "min ms", "ours faster by"], rows), "",
          f"Command: `python -m benchmarks.peer {' '.join(argv if argv is not None else sys.argv[1:])}`"]
    name = args.name or result_name("peer", dev, f"{cfg.name}-{args.layers}blocks", dtype_name(args.dtype))
    write_results(name, payload, "\n".join(md), args)
    print("\n".join(md))
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
