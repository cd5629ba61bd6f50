"""The demo VAE trained as an autoencoder on the demo world, so its latents keep the lane (as Wan's VAE keeps
real video), then frozen for the planner's training.

Why (benchmarks/results/experiments/demo-vae-ablation-cpu-amx-demo.md): the seeded random encoder blurs the lane
markings away, so the lateral offset in the lane is barely linear in its latents (probe R^2 0.31) and no planner
trained on it read its cameras (images swapped: 0.1-0.3% change of the action velocity). Trained 22 minutes on
this CPU it keeps the offset (R^2 0.70), and a planner trained 25 minutes on its latents changes its action
velocity by 35% when the images are swapped.

What it does: L1 reconstruction of 5-frame clips (the planner's reference clip, frame 0 repeated) cropped from
six-view mosaics of the disturbed expert's episodes; AdamW, float32 (oneDNN's bf16 conv3d backward corrupted the
heap in a trial here); the encoder and decoder start from the embedded default's seeded VAE. Then the latents'
per-channel mean and std over whole mosaic clips become the config's `latents_mean`/`latents_std` (how Wan's
were made), so the DiT reads unit-scale latents. `save`/`load` keep weights and statistics in one file.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from planner_service.config import PlannerConfig, torch_dtype
from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.data import split_seeds, targets
from planner_service.demo.world import perturbed_episode
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import SVWAM, cast_for_inference
from planner_service import kernels
from planner_service.kernels.vae import rms_norm_rows
from planner_service.model.vae import FeatureCache, RMSNorm, WanVAE, patchify, unpatchify
from planner_service.preprocess import reference_clip

log = logging.getLogger(__name__)


def norm_for_training(x, g, silu, prefix=None):
    """The VAE's RMS_norm (+ SiLU) without in-place ops, so autograd can differentiate it."""
    y = x.float() / torch.linalg.vector_norm(x, dim=1, keepdim=True, dtype=torch.float32).clamp_min(1e-12) * g
    y = (F.silu(y) if silu else y).to(x.dtype)
    return y if prefix is None else torch.cat([prefix, y], 2)


def set_norms(vae: WanVAE, impl) -> None:
    for m in vae.modules():
        if isinstance(m, RMSNorm):
            m.impl = impl


def encode_mu(vae: WanVAE, video: torch.Tensor) -> torch.Tensor:
    """`WanVAE.encode` with gradients and without the latent normalization: video (B, 3, 1+4k, H, W) -> mu
    (B, z_dim, 1+k, H/16, W/16)."""
    return vae.encode_mu(patchify(video.to(vae.dtype)))


def decode_mu(vae: WanVAE, mu: torch.Tensor) -> torch.Tensor:
    """`WanVAE.decode` with gradients, from unnormalized latents, unclamped: (B, 3, 1+4(T-1), 16h, 16w)."""
    x = vae.conv2(mu)
    cache, outs = FeatureCache(), []
    for i in range(x.shape[2]):
        cache.final = i == x.shape[2] - 1
        outs.append(vae.decoder(x[:, :, i:i + 1], cache, first_chunk=i == 0))
    return unpatchify(torch.cat(outs, 2))


def encoder_model(cfg: PlannerConfig, seed: int = 0, vae: str | None = None) -> SVWAM:
    """The frozen VAE encoder of a run, in the config's dtype (as the planner runs it): the seeded init of `seed`,
    or the trained demo VAE `vae` (`save`; cfg must carry its statistics, `train.demo_config`)."""
    model = seeded_model(cfg, seed, branches=("action",), inference=False)
    if vae:
        sd = load(vae, cfg)[1]
        model.vae.load_state_dict({k: v for k, v in sd.items() if k.startswith(("encoder.", "conv1."))})
    model = cast_for_inference(model, torch_dtype(cfg.dtype)).eval()
    kernels.install(model.vae)  # the CPU forms of its convs and norms, as the planner's engine installs them
    return model


def seeded_vae(cfg: PlannerConfig) -> WanVAE:
    """The embedded default's seeded VAE in float32: the encoder every fixed-encoder demo checkpoint serves (its
    weights as served, in the config's dtype), and the decoder the same seed gives a model with the video branch."""
    vae = seeded_model(cfg, 0, inference=False).vae.float()
    vae.load_state_dict({k: v.float() for k, v in encoder_model(cfg, 0).vae.state_dict().items()}, strict=False)
    return vae.eval()


def mosaic_histories(cfg: PlannerConfig, seeds: list[int], ticks: list[int], image_path: str = "service"
                     ) -> list[dict]:
    """Mosaic histories (history, H, W, 3) uint8 at `ticks` of the disturbed expert's episodes (by `image_path`,
    `cameras.Mosaics`), with the probe's labels (curvature 10-40 m ahead x 100, lateral offset in the lane, the
    expert's lateral position at 4 s)."""
    out, render, n = [], Mosaics(cfg, image_path), cfg.history
    for seed in seeds:
        ep = perturbed_episode(seed, max(ticks) + 1, 12)
        scene = Scene(ep.road)
        frames: dict[int, np.ndarray] = {}
        for k in ticks:
            for j in range(k - n + 1, k + 1):
                if j not in frames:
                    frames[j] = render(ep.frames[j], scene)
            f = ep.frames[k]
            lane_c = float(ep.road.lane_offset(ep.road.lane_of(f.d)))
            ahead = float(np.mean(ep.road.curvature_at(f.s + np.arange(10.0, 40.0, 2.0))))
            poses, _ = targets(ep, k)
            out.append({"mosaics": np.stack([frames[j] for j in range(k - n + 1, k + 1)]), "seed": seed,
                        "labels": [ahead * 100, f.d - lane_c, float(poses[7, 1])]})
    return out


def train(cfg: PlannerConfig, data: list[dict], minutes: float, batch: int = 8, crop: tuple[int, int] = (64, 128),
          lr: float = 1e-3, seed: int = 0, max_steps: int | None = None, vae: WanVAE | None = None,
          decoder_only: bool = False) -> tuple[WanVAE, list[dict]]:
    """Train the seeded VAE (or `vae`, float32 with its decoder) on random crops (5 frames x crop) of `data`'s
    mosaic clips for `minutes` (or `max_steps`); returns it in eval mode with the serving norms, and the loss
    history. decoder_only: the encoder stays as it is (a served checkpoint's), only `conv2` and the decoder learn."""
    vae = (seeded_vae(cfg) if vae is None else vae).train()
    kernels.install(vae)  # the CPU forms of its convs
    set_norms(vae, norm_for_training)
    params = [p for n, p in vae.named_parameters() if not decoder_only or n.startswith(("decoder.", "conv2."))]
    vae.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    g = torch.Generator().manual_seed(seed)
    h, w = data[0]["mosaics"].shape[1:3]
    ch, cw = min(crop[0], h - h % 16), min(crop[1], w - w % 16)  # small presets: the whole height
    history, t0, step = [], time.time(), 0
    while time.time() - t0 < minutes * 60 and (max_steps is None or step < max_steps):
        clips = []
        for i in torch.randint(len(data), (batch,), generator=g).tolist():
            m = data[i]["mosaics"]  # (T, H, W, 3)
            y = int(torch.randint(0, (m.shape[1] - ch) // 16 + 1, (1,), generator=g)) * 16
            x = int(torch.randint(0, (m.shape[2] - cw) // 16 + 1, (1,), generator=g)) * 16
            clips.append(reference_clip(np.ascontiguousarray(m[None, :, y:y + ch, x:x + cw]))[0])
        video = torch.stack(clips)  # (B, 3, 1 + T, ch, cw) in [-1, 1]
        with torch.set_grad_enabled(not decoder_only):
            mu = encode_mu(vae, video)
        loss = (decode_mu(vae, mu) - video).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        step += 1
        if step % 20 == 0 or step == 1 or step == max_steps:
            l1 = loss.item()
            history.append({"step": step, "l1": round(l1, 4), "seconds": round(time.time() - t0, 1)})
            log.info("VAE step %d, L1 %.4f, %.0f s", step, l1, time.time() - t0)
    set_norms(vae, rms_norm_rows)
    return vae.eval(), history


@torch.inference_mode()
def latent_stats(vae: WanVAE, data: list[dict]) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of the unnormalized latents of `data`'s whole reference clips."""
    mus = torch.cat([encode_mu(vae, reference_clip(s["mosaics"][None])).float() for s in data])  # (N, C, F, h, w)
    return mus.mean((0, 2, 3, 4)).tolist(), mus.std((0, 2, 3, 4)).tolist()


def save(vae: WanVAE, mean: list[float], std: list[float], path: str | Path, history: list[dict]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {k: v.float() for k, v in vae.state_dict().items()}, "latents_mean": mean,
                "latents_std": std, "history": history}, path)
    return path


def load(path: str | Path, cfg: PlannerConfig) -> tuple[PlannerConfig, dict[str, torch.Tensor]]:
    """(cfg with the file's latent statistics, the VAE state dict float32) from a `save`d file."""
    blob = torch.load(path, weights_only=True)
    vae_cfg = dataclasses.replace(cfg.vae, latents_mean=tuple(blob["latents_mean"]),
                                  latents_std=tuple(blob["latents_std"]))
    return cfg.replace(vae=vae_cfg), blob["state_dict"]


def make(path: str | Path, cfg: PlannerConfig, minutes: float, episodes: int = 60, seed: int = 0,
         max_steps: int | None = None, image_path: str = "service") -> Path:
    """Render `episodes` training episodes, train, calibrate the statistics, save to `path` (unless it exists)."""
    path = Path(path)
    if path.exists():
        return path
    data = mosaic_histories(cfg, split_seeds("train", episodes), list(range(3, 40, 3)), image_path)
    vae, history = train(cfg, data, minutes, seed=seed, max_steps=max_steps)
    mean, std = latent_stats(vae, data[::4])
    return save(vae, mean, std, path, history)
