"""The evaluated planner at the model level: a checkpoint's stripped model (action branch, prefix K/V cache), run
on mosaics and raw ego states, so the open-loop ablations and the closed loop share its work.

`ModelRunner.sample` runs one prefix pass and then `euler` over `cfg.schedule(n)` for each step count n asked for,
from the planner's own seeded noise (`engine.action_noise`): with n = cfg.num_steps it plans what the service plans,
and where asked it also gives that plan's attention shares (`planner_service.explain`, as an `explain` request gets
them: the action queries against the cached keys of each step; the same poses either way).
What it does not know: scenes, metrics, the world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from planner_service import explain
from planner_service.engine import action_noise
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.model.sv_wam import euler
from planner_service.planner import Planner
from planner_service.preprocess import reference_clip


class ModelRunner:
    """The stripped model (action branch, cached path) at the model level, so the ablations share work."""

    def __init__(self, ckpt: str | Path):
        self.planner = Planner.from_checkpoint(ckpt)  # hash-verified, video branch stripped, cached engine
        self.model, self.cfg = self.planner.model, self.planner.cfg
        self.groups = explain.key_groups(self.cfg, self.model.device)  # (prefix_tokens + action_tokens,)

    @torch.inference_mode()
    def encode(self, mosaics: np.ndarray) -> torch.Tensor:
        """Mosaic histories uint8 (B, history, H, W, 3) -> reference latents (B, C, ref_latent_frames, h, w)."""
        return self.model.vae.encode(reference_clip(mosaics, device=self.model.device))

    @torch.inference_mode()
    def sample(self, ego_states: np.ndarray, z_ref: torch.Tensor, seeds: list[int], steps: list[int],
               shares: list[torch.Tensor] | None = None) -> dict:
        """{steps: poses (B, 12, 3)} for each step count, one prefix pass, the planner's seeded noise. With a list
        `shares`, the cfg.num_steps plan's attention shares (B, steps, layers, groups) on the CPU are appended to it."""
        cfg, m = self.cfg, self.model
        state = normalize_state(torch.as_tensor(ego_states, dtype=torch.float32), cfg).to(m.device)
        cache = m.encode_prefix(state, z_ref)
        noise = action_noise(cfg, seeds, m.device)
        count, per_step = explain.num_groups(cfg), []

        def explained(a: torch.Tensor, t: float) -> torch.Tensor:
            queries: list[torch.Tensor] = []
            v = m.action_velocity(cache, a, t, queries)
            per_step.append(explain.layer_shares(queries, cache, self.groups, count))  # (B, layers, groups)
            return v

        out = {}
        for n in steps:
            if shares is not None and n == cfg.num_steps:
                a0 = euler(explained, noise, cfg.schedule(n))
                shares.append(torch.stack(per_step, dim=1).cpu())
            else:
                a0 = euler(lambda a, t: m.action_velocity(cache, a, t), noise, cfg.schedule(n))
            out[n] = integrate_se2(denormalize_actions(a0.float().cpu(), cfg)).numpy()
        return out
