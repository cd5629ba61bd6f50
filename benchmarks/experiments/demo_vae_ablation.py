"""Demo VAE ablation: the fixed seeded encoder against the same architecture trained on the demo world.

The question (issue: keep the demo's random encoder fixed or train it): do the reference latents the planner reads
hold what driving needs? What it measures, in one run on this CPU:
- the demo VAE trained for --minutes as an autoencoder (`planner_service.demo.autoencoder.train`: L1
  reconstruction of 5-frame clips cropped from six-view mosaics of the disturbed expert's episodes, training
  seeds);
- for the fixed and the trained encoder, on the same held-out samples (training-split seeds the VAE never saw):
  the reconstruction L1 of whole mosaic clips, and a linear ridge probe (`evaluate.encoder_probe`'s targets:
  curvature 10-40 m ahead, the lateral offset in the lane, the expert's lateral position at 4 s) from the front
  view's slot of the last reference latent frame, R^2 on a fifth of the episodes held out;
- the latents' spread: across-sample std over the per-position (static) std of the front slot.
The last line printed is one JSON object; results are written with --save (or --out DIR).

    python -m benchmarks.experiments.demo_vae_ablation --minutes 20 --save
"""

from __future__ import annotations

import argparse
import copy
import logging
import sys
import time

import numpy as np
import torch

from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results

from planner_service.config import preset
from planner_service.demo import autoencoder
from planner_service.demo.data import split_seeds
from planner_service.demo.metrics import PROBE_NAMES, ridge_r2
from planner_service.model.vae import WanVAE
from planner_service.preprocess import reference_clip, reference_patches

log = logging.getLogger("bench.demo_vae")


@torch.inference_mode()
def measure(vae: WanVAE, cfg, data: list[dict], ridge: float = 10.0) -> dict:
    """Reconstruction L1 of whole clips, the front-slot ridge probe and the latents' spread, as served (bf16)."""
    served = copy.deepcopy(vae).to(torch.bfloat16).eval()
    front, wv = list(cfg.cameras).index("front"), cfg.latent_hw[1] // len(cfg.cameras)
    feats, l1 = [], []
    for s in data:
        patches = reference_patches(s["mosaics"][None], served.dtype)
        z = served.encode_patches(patches)  # (1, z_dim, 2, h, w), normalized with the config's stats
        feats.append(z[0, :, -1, :, front * wv:(front + 1) * wv].reshape(-1).double())
        if len(l1) < 16:
            video = reference_clip(s["mosaics"][None])
            l1.append(float((served.decode(z) - video).abs().mean()))
    x = torch.stack(feats)
    y = torch.tensor([s["labels"] for s in data], dtype=torch.float64)
    r2, held_out = ridge_r2(x, y, np.array([s["seed"] for s in data]), ridge)
    static = x.mean(0)
    return {"recon_l1": float(np.mean(l1)), "probe_r2": dict(zip(PROBE_NAMES, [round(float(v), 3) for v in r2])),
            "spread_across_samples": float(x.std(0).mean()), "spread_static": float(static.std()),
            "probe_samples": len(x), "probe_held_out": held_out}


def markdown(r: dict) -> str:
    rows = [[name, f"{m['recon_l1']:.3f}", *[f"{m['probe_r2'][k]:.3f}" for k in PROBE_NAMES],
             f"{m['spread_across_samples']:.3f} / {m['spread_static']:.3f}"]
            for name, m in (("fixed (seeded random)", r["fixed"]), ("trained autoencoder", r["trained"]))]
    last = r["training"]["history"][-1]
    return "\n".join([
        f"# Demo VAE ablation: fixed seeded encoder vs trained on the demo world ({r['device']})", "",
        f"Training: {last['step']} AdamW steps (lr {r['args']['lr']}, batch {r['args']['batch']} clips of 5 x "
        f"{r['args']['crop']} cropped from six-view mosaics, float32) in {last['seconds']:.0f} s on "
        f"{r['training']['train_samples']} samples of {r['training']['train_episodes']} disturbed-expert episodes; "
        f"final L1 {last['l1']:.4f}.", "",
        f"Measured on {r['fixed']['probe_samples']} held-out samples (seeds the VAE never saw; the probe holds out "
        f"{r['fixed']['probe_held_out']} by episode), encoder and decoder in bf16 as served:", "",
        md_table(["VAE", "recon L1 (whole clip, [-1, 1])", *[f"probe R^2 {k}" for k in PROBE_NAMES],
                  "latent std across samples / static"], rows),
        "", f"Command: `python -m benchmarks.experiments.demo_vae_ablation {' '.join(r['argv'])}`"])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--train-episodes", type=int, default=60)
    p.add_argument("--probe-episodes", type=int, default=100)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", default="112x224", help="HxW of the training crops (multiples of 16)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights-out", default=None, help="save the trained VAE's state dict here (not committed)")
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.manual_seed(args.seed)
    cfg = preset("demo")
    ch, cw = (int(v) for v in args.crop.split("x"))
    seeds = split_seeds("train", args.train_episodes + args.probe_episodes)
    t0 = time.time()
    train_data = autoencoder.mosaic_histories(cfg, seeds[:args.train_episodes], list(range(3, 40, 3)), "direct")
    probe_data = autoencoder.mosaic_histories(cfg, seeds[args.train_episodes:], [9, 21, 33], "direct")  # as recorded
    log.info("rendered %d + %d samples in %.0f s", len(train_data), len(probe_data), time.time() - t0)
    fixed = autoencoder.seeded_vae(cfg)
    result = {"device": device_name("cpu"), "argv": list(argv if argv is not None else sys.argv[1:]),
              "args": {"lr": args.lr, "batch": args.batch, "crop": args.crop, "minutes": args.minutes}}
    result["fixed"] = measure(fixed, cfg, probe_data)
    log.info("fixed: %s", result["fixed"])
    vae, history = autoencoder.train(cfg, train_data, args.minutes, args.batch, (ch, cw), args.lr, args.seed)
    result["training"] = {"history": history, "train_samples": len(train_data),
                          "train_episodes": args.train_episodes}
    result["trained"] = measure(vae, cfg, probe_data)
    log.info("trained: %s", result["trained"])
    if args.weights_out:
        torch.save(vae.state_dict(), args.weights_out)
    write_results(result_name("demo-vae-ablation", "cpu", "demo"), result, markdown(result), args)
    print(markdown(result))
    import json

    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
