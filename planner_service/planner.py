"""The planner: uint8 mosaics + raw ego states in, SE(2) trajectories out, timed per stage.

`Planner.plan` runs one batch: reference clip -> VAE encode -> state normalization -> `model.sample_actions`
(prefix pass + Euler steps) -> denormalize -> SE(2) accumulation. Each request's noise [12, 3] comes from its
own seeded CPU `torch.Generator`, so a seed gives the same trajectory whatever batch it rides in.

Timings use the paper's vocabulary (DESIGN.md section 6), milliseconds per batch, with the device synchronized
before every clock read:
- vis_enc: reference clip build (uint8 -> device -> [-1, 1]) + VAE encode; the patch embedding of the latents
  runs inside the prefix pass and is counted in core_gen;
- core_gen: prefix pass + the Euler steps;
- other: packing the requests into one batch, state normalization, noise, transfers, action denormalization
  and SE(2);
- total: the three together (preprocessed input to trajectory; JPEG decode and HTTP are the server's).

It owns devices, dtypes, numpy <-> torch and timing; the model stays pure tensors. It knows nothing of HTTP.
Poses: (x, y, heading) in the current rear-axle frame, metres and radians; times in seconds after now.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from planner_service.config import PlannerConfig
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.preprocess import reference_clip

log = logging.getLogger(__name__)

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class PlanAborted(Exception):
    """`Planner.plan` stopped before `stage` because its `abort(stage)` callback said nobody waits any more."""

    def __init__(self, stage: str):
        super().__init__(f"plan aborted before {stage}")
        self.stage = stage


@dataclass
class Plan:
    poses: np.ndarray  # (action_tokens, 3) x, y, heading
    times: np.ndarray  # (action_tokens,) seconds
    navsim: np.ndarray  # (navsim_poses, 3) the first poses: the NAVSIM 4 s trajectory
    seed: int
    timing_ms: dict[str, float]  # vis_enc, core_gen, other, total (of the whole batch)


class Planner:
    def __init__(self, model, cfg: PlannerConfig, info=None):
        self.model = model.eval()
        self.cfg = cfg
        self.info = info  # checkpoint.CheckpointInfo, or None for a model built in memory
        self.device = model.device
        self.times = (np.arange(1, cfg.action_tokens + 1) * cfg.action_dt).astype(np.float32)  # (A,)
        model.prepare()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", dtype: str | None = None) -> "Planner":
        """Load (hash-verified, video branch stripped) onto `device` in `dtype` (None: the checkpoint's)."""
        from planner_service.checkpoint import load_checkpoint

        model, info = load_checkpoint(path, device=device, dtype=dtype, branches=("action",), verify=True,
                                      prepare=False)  # __init__ prepares
        return cls(model, model.cfg, info)

    def _clock(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @torch.inference_mode()
    def plan(self, mosaics, ego_states: np.ndarray, seeds: list[int],
             abort: Callable[[str], bool] | None = None) -> list[Plan]:
        """mosaics uint8 (B, history, view_h, mosaic_w, 3) -- or B requests, each an array (history, ...) or a
        sequence of history frames (view_h, mosaic_w, 3) -- and ego_states (B, history, 8) raw units -> B plans.

        abort(stage) is asked before each stage ("vis_enc", "prefix", then "step" before every Euler step); when
        it answers True the remaining work is dropped and `PlanAborted(stage)` raised (the worker's deadline and
        cancellation check)."""
        def check(stage: str) -> None:
            if abort is not None and abort(stage):
                raise PlanAborted(stage)

        cfg, dev = self.cfg, self.device
        b = len(seeds)
        t0 = self._clock()
        mosaics = pack(mosaics)  # (B, T, H, W, 3); the paper counts packing in "other"
        assert mosaics.shape == (b, cfg.history, cfg.view_height, cfg.mosaic_width, 3) and mosaics.dtype == np.uint8, (
            f"mosaics must be uint8 ({b}, {cfg.history}, {cfg.view_height}, {cfg.mosaic_width}, 3), "
            f"got {mosaics.dtype} {mosaics.shape}")
        assert ego_states.shape == (b, cfg.history, cfg.state_dim), f"ego_states must be ({b}, {cfg.history}, 8)"
        state = normalize_state(torch.as_tensor(ego_states, dtype=torch.float32), cfg).to(dev)  # (B, T, 8)
        noise = torch.stack([
            torch.randn(cfg.action_tokens, cfg.action_dim, generator=torch.Generator().manual_seed(s))
            for s in seeds]).to(dev)  # (B, A, 3)
        t1 = self._clock()
        check("vis_enc")
        clip = reference_clip(mosaics, device=dev)  # (B, 3, 1 + T, H, W) in [-1, 1]
        z_ref = self.model.vae.encode(clip)  # (B, z_dim, ref_latent_frames, h, w)
        del clip  # free the large buffers inside the stage that made them, so their cost is counted there
        t2 = self._clock()
        check("prefix")
        cache = self.model.encode_prefix(state, z_ref)
        del z_ref
        a0 = noise.float()  # (B, A, 3) normalized, t = 1
        ts = cfg.schedule()
        for t, t_next in zip(ts[:-1], ts[1:]):
            check("step")
            a0 = a0 + (t_next - t) * self.model.action_velocity(cache, a0, t)
        del cache
        t3 = self._clock()
        poses = integrate_se2(denormalize_actions(a0.float().cpu(), cfg)).numpy()  # (B, A, 3)
        t4 = self._clock()
        ms = lambda a, z: (z - a) * 1e3  # noqa: E731
        timing = {"vis_enc": ms(t1, t2), "core_gen": ms(t2, t3), "other": ms(t0, t1) + ms(t3, t4), "total": ms(t0, t4)}
        return [Plan(poses=poses[i], times=self.times, navsim=poses[i, :cfg.navsim_poses], seed=s, timing_ms=timing)
                for i, s in enumerate(seeds)]

    def warm_up(self, iters: int = 2, batch_sizes: tuple[int, ...] = (1,)) -> list[float]:
        """Run full plans on random inputs (allocator, kernel selection, lazy caches); returns each total ms."""
        out = []
        for b in batch_sizes:
            x = self.cfg.dummy_inputs(batch=b, seed=0)
            for i in range(iters):
                plans = self.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), list(range(b)))
                out.append(plans[0].timing_ms["total"])
        return out

    @torch.inference_mode()
    def self_check(self, seed: int = 0) -> dict:
        """Cached action path vs the uncached masked forward over [S, V_ref, A_t] on random inputs, on the
        loaded weights and device: max abs and relative difference of the action velocities at the first step."""
        x = self.cfg.dummy_inputs(batch=1, seed=seed, device=self.device)
        t = self.cfg.schedule()[0]
        state, z_ref, a_t = x["state"], x["z_ref"], x["a_t"]
        cached = self.model.action_velocity(self.model.encode_prefix(state, z_ref), a_t, t).float()
        masked, _ = self.model.joint_velocity(state, z_ref, a_t, None, t, masked="tensor")  # explicit mask
        masked = masked.float()
        diff = float((cached - masked).abs().max())
        scale = float(masked.abs().max())
        return {"max_abs_diff": diff, "max_rel_diff": diff / max(scale, 1e-12), "velocity_scale": scale}


def pack(mosaics) -> np.ndarray:
    """(B, history, H, W, 3) from an array as it is, or from B arrays / frame sequences with one copy per frame
    (a single request's array is only viewed)."""
    if isinstance(mosaics, np.ndarray):
        return mosaics
    if len(mosaics) == 1 and isinstance(mosaics[0], np.ndarray):
        return mosaics[0][None]
    first = mosaics[0][0]
    out = np.empty((len(mosaics), len(mosaics[0]), *first.shape), first.dtype)  # (B, history, H, W, 3)
    for i, frames in enumerate(mosaics):
        for t, frame in enumerate(frames):
            out[i, t] = frame
    return out
