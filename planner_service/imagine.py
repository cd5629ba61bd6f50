"""Imagined future views: the two-branch model's joint masked forward denoises the future video latents alongside the
actions, and the VAE decoder turns them into the six future views.

The joint path is the model's own: `sv_wam.euler` over `SVWAM.joint_velocity` (the action-centered mask as key
ranges), from the same seed and the same steps as the deployed plan (`cfg.num_steps`, 2 for every preset: the
paper's deployed step count, so the actions it returns are the deployed path's within the self-check tolerance, the
mask keeping every action token blind to the future video). A request's noise is drawn from its own generator,
actions first (the deployed path's `engine.action_noise` draws exactly those), then the future latents.

Decoding: the VAE is causal, and a future clip's latents are the last `fut_latent_frames` of the encoding of
[reference clip, future frames] (`demo/data.py`), so the decoder reads [z_ref, z_fut] and the last `future_frames`
frames it gives are the imagined future (the views side by side, in `cfg.cameras` order, like the input mosaics).

`require_video_branch` refuses a deploy checkpoint (action branch only, written by `planner-service strip`), whose
video head and decoder are gone. What it does not know: HTTP, the engine, SE(2) units (the caller integrates the
normalized actions); tensors in, tensors out, uint8 frames (B, future_frames, view_h, mosaic_w, 3) at the end.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from planner_service.checkpoint import read_config
from planner_service.config import ConfigError, PlannerConfig
from planner_service.engine import seeded_noise
from planner_service.model.sv_wam import SVWAM, euler


def require_video_branch(branches, where: str | Path) -> None:
    """ConfigError naming `strip` unless `branches` hold the video branch."""
    if "video" not in branches:
        raise ConfigError(f"{where} is a deploy checkpoint (branches {list(branches)}): `planner-service strip` "
                          "removed its video head and VAE decoder, so it cannot imagine the future views; use the "
                          "two-branch checkpoint it was stripped from (train-demo, make-demo)")


def checkpoint_has_video(path: str | Path) -> None:
    """`require_video_branch` from a checkpoint's config.json, before any weight is read."""
    require_video_branch(read_config(path).get("branches", ["action"]), path)


def joint_noise(cfg: PlannerConfig, seeds, device="cpu") -> tuple[Tensor, Tensor]:
    """(actions (B, A, action_dim), future latents (B, z_dim, fut_latent_frames, h, w)) at t = 1: request i's from
    its own generator, the actions first (so they are `engine.action_noise`'s)."""
    lh, lw = cfg.latent_hw
    a, z = seeded_noise(seeds, [(cfg.action_tokens, cfg.action_dim), (cfg.vae.z_dim, cfg.fut_latent_frames, lh, lw)],
                        device)
    return a, z


@torch.no_grad()
def joint_sample(model: SVWAM, state: Tensor, z_ref: Tensor, noise_a: Tensor, noise_z: Tensor
                 ) -> tuple[Tensor, Tensor]:
    """`euler` over the joint masked forward: normalized actions (B, A, action_dim) and future latents (B, z_dim,
    fut_latent_frames, h, w) at t = 0, from noise at t = 1 over `cfg.schedule()`."""
    require_video_branch(model.branches, "the model")

    def velocity(x: tuple[Tensor, Tensor], t: float) -> tuple[Tensor, Tensor]:
        return model.joint_velocity(state, z_ref, x[0], x[1], t, mask="ranges")

    return euler(velocity, (noise_a.to(model.device, torch.float32), noise_z.to(model.device, torch.float32)),
                 model.cfg.schedule())


@torch.no_grad()
def decode_future(model: SVWAM, z_ref: Tensor, z_fut: Tensor) -> np.ndarray:
    """[z_ref, z_fut] through the causal decoder -> the future frames uint8 (B, future_frames, view_h, mosaic_w, 3)."""
    cfg = model.cfg
    video = model.vae.decode(torch.cat([z_ref.to(z_fut.dtype), z_fut], dim=2))  # (B, 3, clip + future, H, W)
    future = video[:, :, -cfg.future_frames:]  # (B, 3, future_frames, H, W) in [-1, 1]
    frames = ((future + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)
    return frames.permute(0, 2, 3, 4, 1).cpu().numpy()  # (B, future_frames, H, W, 3)


def views(frames: np.ndarray, cfg: PlannerConfig) -> dict[str, np.ndarray]:
    """A mosaic sequence (T, view_h, mosaic_w, 3) -> {camera: (T, view_h, view_w, 3)}."""
    w = cfg.view_width
    return {cam: frames[..., c * w:(c + 1) * w, :] for c, cam in enumerate(cfg.cameras)}


def png_frames(frames: np.ndarray, cfg: PlannerConfig) -> dict[str, bytes]:
    """Imagined frames (T, view_h, mosaic_w, 3) uint8 RGB -> {`{camera}_{t}`: PNG bytes}, camera-major, t = 0 first."""
    out = {}
    for cam, seq in views(frames, cfg).items():
        for t, view in enumerate(seq):
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(view[..., ::-1]))
            if not ok:
                raise ValueError(f"PNG encoding of {cam}_{t} failed")
            out[f"{cam}_{t}"] = buf.tobytes()
    return out
