"""The inference paths the harness times, on one model and one set of host inputs: the paper's three and the
served imagine path.

1. action-only, deployed ("Ours"): `Planner.plan` itself, the service's code path, and its own stage timings
   (`Plan.timing_ms`, the planner's clock): reference clip -> VAE encode -> the engine (prefix into the
   preallocated K/V cache + Euler steps) -> denormalize -> SE(2);
2. joint action-video with the action-centered mask: the same encode, then `sv_wam.euler` over the model's
   joint forward [S, V_ref, A_t, V_fut_t] (future video denoised alongside the actions), SE(2), then the VAE
   decode of the predicted future latents;
3. w/o mask ("Ours (w/o mask)"): the joint sequence with full attention; future-video decoding excluded, as
   in the paper;
4. imagine, what `POST /v1/imagine` serves: `Planner.plan(..., imagine=...)` on the same planner (its model holds
   the video branch, as `Planner.from_checkpoint(imagine=True)` loads it): the deployed plan, then the joint masked
   pass from the same seeds (`planner_service.imagine`) and the decode of the imagined views, on the planner's own
   stage clock (core_gen holds the engine's steps and the joint pass, vae_dec the decode).
Paths 2 and 3 run on the same stage clock as the planner (`planner_service.clock.StageClock`), with the same
per-seed noise (`engine.seeded_noise`) and state normalization (`geometry.normalize_state`).

Future-video decode: the causal decoder's first latent decodes to a single frame and every later one to 4 frames
continuing the ones before it, so the 3 future latents only mean "the next 12 frames" after the reference
latents. The harness decodes [z_ref, z_fut] (2 + 3 latents -> 17 frames: the 5-frame reference clip, then the
future) and keeps the last 12 frames.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from planner_service.bench.clock import stats
from planner_service.bench.report import STAGES
from planner_service.clock import StageClock
from planner_service.config import ConfigError
from planner_service.engine import seeded_noise
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.model.sv_wam import SVWAM, euler
from planner_service.planner import Planner
from planner_service.preprocess import reference_clip


def decode_future(model: SVWAM, z_ref: Tensor, z_fut: Tensor) -> Tensor:
    """Future video (B, 3, future_frames, H, W) in [-1, 1] from predicted future latents (module docstring)."""
    cfg = model.cfg
    video = model.vae.decode(torch.cat([z_ref, z_fut.float()], dim=2))  # (B, 3, 1 + 4 (Fr + Ff - 1), H, W)
    if video.shape[2] != cfg.clip_frames + cfg.future_frames:
        raise ConfigError(f"decoded {video.shape[2]} frames, expected {cfg.clip_frames + cfg.future_frames}")
    return video[:, :, -cfg.future_frames:]


class Pipelines:
    """The four paths on one model and one set of host inputs (uint8 mosaics + raw ego states, as the planner
    receives them). Each path returns one run's ms per stage plus 'total'."""

    def __init__(self, planner: Planner, batch: int):
        self.planner, self.model, self.cfg = planner, planner.model, planner.cfg
        self.device = planner.device
        x = self.cfg.dummy_inputs(batch=batch, seed=0)
        self.mosaics, self.ego_states = x["mosaics"].numpy(), x["ego_states"].numpy()
        self.seeds = list(range(batch))
        self.outputs: dict[str, object] = {}

    def action(self) -> dict[str, float]:
        plans = self.planner.plan(self.mosaics, self.ego_states, self.seeds)
        self.outputs["action"] = plans
        return dict(plans[0].timing_ms)

    def imagine(self) -> dict[str, float]:
        plans = self.planner.plan(self.mosaics, self.ego_states, self.seeds, imagine=[True] * len(self.seeds))
        self.outputs["imagine"] = plans
        return dict(plans[0].timing_ms)

    @torch.inference_mode()
    def _joint(self, mask: str, decode: bool) -> dict[str, float]:
        cfg, dev, model = self.cfg, self.device, self.model
        lh, lw = cfg.latent_hw
        clock = StageClock(dev)
        clock.start()
        state = normalize_state(torch.as_tensor(self.ego_states), cfg).to(dev)  # (B, history, 8)
        a, z = seeded_noise(self.seeds, [(cfg.action_tokens, cfg.action_dim),
                                         (cfg.vae.z_dim, cfg.fut_latent_frames, lh, lw)], dev)  # at t = 1
        clock.mark("other")
        z_ref = model.vae.encode(reference_clip(self.mosaics, device=dev))  # (B, z_dim, Fr, h, w)
        clock.mark("vis_enc")
        a, z = euler(lambda x, t: model.joint_velocity(state, z_ref, x[0], x[1], t, mask=mask), (a, z),
                     cfg.schedule())
        clock.mark("core_gen")
        poses = integrate_se2(denormalize_actions(a.float().cpu(), cfg))  # (B, A, 3) on the host
        clock.mark("other")
        video = None
        if decode:
            video = decode_future(model, z_ref, z)
            clock.mark("vae_dec")
        self.outputs["joint" if mask == "ranges" else "nomask"] = (poses, video)
        return clock.read()

    def joint(self) -> dict[str, float]:
        return self._joint(mask="ranges", decode=True)

    def nomask(self) -> dict[str, float]:
        return self._joint(mask="none", decode=False)


def time_path(run: Callable[[], dict[str, float]], warmup: int, samples: int) -> dict:
    """Per stage (STAGES + total): mean, std, median, min and n over `samples` runs after `warmup` runs;
    None for a stage the path does not have."""
    for _ in range(warmup):
        run()
    runs = [run() for _ in range(samples)]
    return {stage: stats([r[stage] for r in runs]) if stage in runs[0] else None for stage in (*STAGES, "total")}
