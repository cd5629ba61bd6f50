"""Demo VAE ablation: the fixed seeded encoder against the same architecture trained on the demo world.

The question (issue: keep the demo's random encoder fixed or train it): do the reference latents the planner reads
hold what driving needs? What it measures, in one run on this CPU:
- the demo VAE (encoder and decoder, from the embedded default's seeded init) trained for --minutes as an
  autoencoder: L1 reconstruction of 5-frame clips (the planner's reference clip, frame 0 repeated) cropped from
  six-view mosaics of the disturbed expert's episodes (training seeds), AdamW, float32 (oneDNN's bf16 conv3d
  backward is not used: it corrupted the heap in a trial here);
- for the fixed and the trained encoder, on the same held-out samples (training-split seeds the VAE never saw):
  the reconstruction L1 of whole mosaic clips, and a linear ridge probe (`evaluate.encoder_probe`'s targets:
  curvature 10-40 m ahead, the lateral offset in the lane, the expert's lateral position at 4 s) from the front
  view's slot of the last reference latent frame, R^2 on a fifth of the episodes held out;
- the latents' spread: across-sample std over the per-position (static) std of the front slot.
The last line printed is one JSON object; results are written with --save (or --out DIR).

    python benchmarks/demo_vae_ablation.py --minutes 20 --save
"""

from __future__ import annotations

import argparse
import copy
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import add_output_flags, device_name, md_table, write_results  # noqa: E402

from planner_service.config import preset  # noqa: E402
from planner_service.demo.cameras import Scene, render_mosaic, view_rig  # noqa: E402
from planner_service.demo.data import split_seeds, targets  # noqa: E402
from planner_service.demo.train import encoder_model  # noqa: E402
from planner_service.demo.world import perturbed_episode  # noqa: E402
from planner_service.model.vae import RMSNorm, FeatureCache, WanVAE, patchify, unpatchify  # noqa: E402
from planner_service.preprocess import reference_clip, reference_patches  # noqa: E402

log = logging.getLogger("bench.demo_vae")
PROBE_NAMES = ("curvature_10_40m_ahead", "lateral_offset_in_lane", "expert_lateral_position_at_4s")


def norm_for_training(x, g, silu, prefix=None):
    """The VAE's RMS_norm (+ SiLU) without in-place ops, so autograd can differentiate it."""
    y = x.float() / torch.linalg.vector_norm(x, dim=1, keepdim=True, dtype=torch.float32).clamp_min(1e-12) * g
    y = (F.silu(y) if silu else y).to(x.dtype)
    return y if prefix is None else torch.cat([prefix, y], 2)


def encode_mu(vae: WanVAE, video: torch.Tensor) -> torch.Tensor:
    """`WanVAE.encode` with gradients and without the latent normalization: video (B, 3, 1+4k, H, W) -> mu."""
    x = patchify(video)
    cache, t, tau = FeatureCache(), x.shape[2], vae.cfg.temporal_stride
    starts = list(range(1, t, tau))
    cache.final = not starts
    outs = [vae.encoder(x[:, :, :1], cache)]
    for s in starts:
        cache.final = s == starts[-1]
        outs.append(vae.encoder(x[:, :, s:s + tau], cache))
    return vae.conv1(torch.cat(outs, 2))[:, :vae.cfg.z_dim]  # (B, z_dim, 1+k, H/16, W/16)


def decode_mu(vae: WanVAE, mu: torch.Tensor) -> torch.Tensor:
    """`WanVAE.decode` with gradients, from unnormalized latents, unclamped."""
    x = vae.conv2(mu)
    cache, outs = FeatureCache(), []
    for i in range(x.shape[2]):
        cache.final = i == x.shape[2] - 1
        outs.append(vae.decoder(x[:, :, i:i + 1], cache, first_chunk=i == 0))
    return unpatchify(torch.cat(outs, 2))


def samples(cfg, seeds: list[int], ticks: list[int]) -> list[dict]:
    """Mosaic histories and probe labels at `ticks` of the disturbed expert's episodes for `seeds`."""
    out, cams, n = [], view_rig(cfg), cfg.history
    for seed in seeds:
        ep = perturbed_episode(seed, max(ticks) + 1, 12)
        scene = Scene(ep.road)
        frames = {}
        for k in ticks:
            for j in range(k - n + 1, k + 1):
                if j not in frames:
                    frames[j] = render_mosaic(ep.frames[j], scene, cams)
            f = ep.frames[k]
            lane_c = float(ep.road.lane_offset(ep.road.lane_of(f.d)))
            ahead = float(np.mean(ep.road.curvature_at(f.s + np.arange(10.0, 40.0, 2.0))))
            poses, _ = targets(ep, k)
            out.append({"mosaics": np.stack([frames[j] for j in range(k - n + 1, k + 1)]), "seed": seed,
                        "labels": [ahead * 100, f.d - lane_c, float(poses[7, 1])]})
    return out


def seeded_vae(cfg) -> WanVAE:
    """The embedded default's seeded VAE in float32: its encoder (the fixed one every demo checkpoint serves) and
    the decoder the same seed gives a model with the video branch."""
    from planner_service.model.sv_wam import SVWAM, init_weights

    with torch.device("meta"):
        joint = SVWAM(cfg, branches=("action", "video"))
    vae = init_weights(joint, 0).vae.float()
    vae.load_state_dict({k: v.float() for k, v in encoder_model(cfg, 0).vae.state_dict().items()}, strict=False)
    return vae.eval()


def train_vae(cfg, data: list[dict], minutes: float, batch: int, crop: tuple[int, int], lr: float,
              seed: int) -> tuple[WanVAE, list[dict]]:
    vae = seeded_vae(cfg).train()
    for m in vae.modules():
        if isinstance(m, RMSNorm):
            m.impl = norm_for_training
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    g = torch.Generator().manual_seed(seed)
    ch, cw = crop
    history, t0, step = [], time.time(), 0
    while time.time() - t0 < minutes * 60:
        idx = torch.randint(len(data), (batch,), generator=g).tolist()
        clips = []
        for i in idx:
            m = data[i]["mosaics"]  # (T, H, W, 3)
            y = int(torch.randint(0, (m.shape[1] - ch) // 16 + 1, (1,), generator=g)) * 16
            x = int(torch.randint(0, (m.shape[2] - cw) // 16 + 1, (1,), generator=g)) * 16
            clips.append(reference_clip(np.ascontiguousarray(m[None, :, y:y + ch, x:x + cw]))[0])
        video = torch.stack(clips)  # (B, 3, 1 + T, ch, cw)
        rec = decode_mu(vae, encode_mu(vae, video))
        loss = (rec - video).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        step += 1
        if step % 20 == 0 or step == 1:
            history.append({"step": step, "l1": round(float(loss), 4), "seconds": round(time.time() - t0, 1)})
            log.info("step %d l1 %.4f %.0f s", step, float(loss), time.time() - t0)
    for m in vae.modules():
        if isinstance(m, RMSNorm):
            m.impl = type(m)(1).impl  # back to the serving kernel
    return vae.eval(), history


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
    g = np.array([s["seed"] for s in data])
    test = torch.from_numpy(np.isin(g, np.unique(g)[::5]))
    xm, ym = x[~test].mean(0), y[~test].mean(0)
    xtr, ytr = x[~test] - xm, y[~test] - ym
    kernel = xtr @ xtr.T
    alpha = torch.linalg.solve(kernel + ridge * kernel.diagonal().mean() * 1e-3 * torch.eye(len(xtr),
                                                                                          dtype=torch.float64), ytr)
    pred = (x[test] - xm) @ (xtr.T @ alpha) + ym
    r2 = 1 - ((pred - y[test]) ** 2).sum(0) / ((y[test] - y[test].mean(0)) ** 2).sum(0)
    static = x.mean(0)
    return {"recon_l1": float(np.mean(l1)), "probe_r2": dict(zip(PROBE_NAMES, [round(float(v), 3) for v in r2])),
            "spread_across_samples": float(x.std(0).mean()), "spread_static": float(static.std()),
            "probe_samples": len(x), "probe_held_out": int(test.sum())}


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
        "", f"Command: `python benchmarks/demo_vae_ablation.py {' '.join(r['argv'])}`"])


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
    train_data = samples(cfg, seeds[:args.train_episodes], list(range(3, 40, 3)))
    probe_data = samples(cfg, seeds[args.train_episodes:], [9, 21, 33])
    log.info("rendered %d + %d samples in %.0f s", len(train_data), len(probe_data), time.time() - t0)
    fixed = seeded_vae(cfg)
    result = {"device": device_name("cpu"), "argv": list(argv if argv is not None else sys.argv[1:]),
              "args": {"lr": args.lr, "batch": args.batch, "crop": args.crop, "minutes": args.minutes}}
    result["fixed"] = measure(fixed, cfg, probe_data)
    log.info("fixed: %s", result["fixed"])
    vae, history = train_vae(cfg, train_data, args.minutes, args.batch, (ch, cw), args.lr, args.seed)
    result["training"] = {"history": history, "train_samples": len(train_data),
                          "train_episodes": args.train_episodes}
    result["trained"] = measure(vae, cfg, probe_data)
    log.info("trained: %s", result["trained"])
    if args.weights_out:
        torch.save(vae.state_dict(), args.weights_out)
    write_results("demo-vae-ablation-cpu", result, markdown(result), args)
    print(markdown(result))
    import json

    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
