"""The planner: uint8 mosaics + raw ego states in, SE(2) trajectories out, timed per stage; its own model card.

`Planner.plan` runs one batch: reference clip -> VAE encode -> state normalization -> the engine's core
generation (`planner_service.engine`: prefix pass into the preallocated K/V cache + Euler steps) -> denormalize
-> SE(2) accumulation. Each request's noise [12, 3] comes from its own seeded CPU `torch.Generator`
(`engine.action_noise`), so a seed gives the same trajectory whatever batch it rides in.

Timings use the paper's vocabulary (docs/design.md#stage-vocabulary, `config.STAGES`), milliseconds per batch, on the
project's one stage clock (`planner_service.clock.StageClock`: CUDA events on a GPU, read after one
synchronize at the end):
- vis_enc: reference clip build (uint8 -> device -> patchified [-1, 1], `preprocess.reference_patches`) + VAE
  encode; the patch embedding of the latents runs inside the prefix pass and is counted in core_gen;
- core_gen: prefix pass + the Euler steps (the engine);
- other: packing the requests into one batch, state normalization, noise, transfers, action denormalization
  and SE(2);
- total: the three together (preprocessed input to trajectory; JPEG decode and HTTP are the server's).

A request that asks to `explain` (True, or "layers" for the per-layer shares too) gets its plan's `attention`
(`planner_service.explain.attention_answer`): where any request of a batch asks, the batch runs the engine's
`generate_explained` (the same actions; its shares counted in core_gen), else `generate`. Eager engine only
(`explains`); the others refuse it with a ConfigError.

A request that asks to `imagine` (a planner over a two-branch model, `from_checkpoint(imagine=True)`) also gets the
future views the joint masked forward predicts (`planner_service.imagine`: the same seed and steps, the VAE decoder),
its own plan `future_poses` beside the deployed one, timed as core_gen (the joint pass) and vae_dec (the decode). The
trajectory stays the deployed path's, so a request answers the same poses whether it imagines or not.

The planner describes itself for the service: `card()` (name, version, sha256, trained, config summary,
device, dtype, branches, parameters, engine) and `self_check(tolerance)` (cached path vs the explicit mask
tensor; a non-eager engine's trajectories vs the eager reference sampler).

It owns devices, dtypes, numpy <-> torch and timing; the model stays pure tensors. It knows nothing of HTTP.
Poses: (x, y, heading) in the current rear-axle frame, metres and radians; times in seconds after now.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from planner_service import explain as explanation, imagine as imagination, kernels
from planner_service.allocator import retain_freed_memory
from planner_service.checkpoint import CheckpointInfo, load_checkpoint, read_config
from planner_service.clock import StageClock
from planner_service.config import (
    SELF_CHECK_TOLERANCE, ConfigError, PlannerConfig, dtype_name, self_check_tolerance, torch_dtype)
from planner_service.engine import Engine, action_noise
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.kernels import build as kernel_build
from planner_service.kernels.block import step_layers
from planner_service.kernels.linear import onednn_bf16
from planner_service.model.sv_wam import SVWAM
from planner_service.preprocess import reference_patches

log = logging.getLogger(__name__)

IN_MEMORY_VERSION = "0"


def serving_dtype(dtype: str | torch.dtype, device: str | torch.device) -> torch.dtype:
    """The dtype a planner computes weights of `dtype` in on `device`: the same, or float32 where the device has
    no native kernels for it. On a CPU without oneDNN's bf16/fp16 (AVX2 only), torch runs 16-bit convs and
    matmuls through slow generic loops: the demo plan took 22.1 s in bf16 against 0.41 s in float32 on a 2-core
    AVX2 CPU (benchmarks/results/dtype-cpu-avx2-demo-bfloat16-float32.md). Widening is exact, so the plan is the float32 model's."""
    dtype, device = torch_dtype(dtype), torch.device(device)
    if dtype == torch.float32:
        return dtype
    if device.type == "cpu":
        fp16 = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_fp16_supported()
        return dtype if (onednn_bf16() if dtype == torch.bfloat16 else fp16) else torch.float32
    if device.type == "cuda" and dtype == torch.bfloat16 and not torch.cuda.is_bf16_supported():
        return torch.float32
    return dtype


def checkpoint_serving_dtype(path: str | Path, device: str | torch.device) -> str:
    """`serving_dtype` of a checkpoint's own dtype (its config), said in the log when it widens."""
    stored = dtype_name(read_config(path)["planner"].dtype)
    dtype = dtype_name(serving_dtype(stored, device))
    if dtype != stored:
        log.warning("the checkpoint's weights are %s; %s has no native %s kernels, so the planner computes in %s "
                    "(set the dtype to choose)", stored, device, stored, dtype)
    return dtype


def load_model(path: str | Path, device: str | torch.device = "cpu", dtype: str | None = None,
               branches: tuple[str, ...] = ("action",), prepare: bool = True) -> tuple[SVWAM, CheckpointInfo]:
    """The service's load recipe: the checkpoint hash-verified, `branches` only (the video branch is never read
    for the default), onto `device` in `dtype` (either spelling; None: the checkpoint's, widened to float32 where
    the device has no native kernels for it, `checkpoint_serving_dtype`), the block weights a checkpoint stores
    in bf16 held so for a float32 model (`kernels.hold_bf16`); prepared unless `prepare` is False."""
    return load_checkpoint(path, device=device, dtype=dtype or checkpoint_serving_dtype(path, device),
                           branches=branches, verify=True, hold_bf16=True, prepare=prepare)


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
    attention: dict | None = None  # the action tokens' attention shares, where the request asked to explain
    future: np.ndarray | None = None  # (future_frames, view_h, mosaic_w, 3) uint8 imagined views, where asked
    future_poses: np.ndarray | None = None  # (action_tokens, 3) the joint path's own plan, where it imagined


class Planner:
    def __init__(self, model, cfg: PlannerConfig, info=None, *, engine: str = "eager", max_batch_size: int = 1):
        """model: a prepared-or-not SVWAM (any branches); info: checkpoint.CheckpointInfo, or None for a model
        built in memory (its card then names it after the preset, with a digest of its weights)."""
        retain_freed_memory()  # every planning process reuses freed host memory (planner_service.allocator)
        self.model = model.eval()
        self.cfg = cfg
        self.info = info
        self.device = model.device
        self.times = (np.arange(1, cfg.action_tokens + 1) * cfg.action_dt).astype(np.float32)  # (A,)
        model.prepare()
        self.engine = Engine(model, max_batch_size=max_batch_size, mode=engine)
        self._card: dict | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", dtype: str | None = None, *,
                        engine: str = "eager", max_batch_size: int = 1, imagine: bool = False) -> "Planner":
        """Load (hash-verified, video branch stripped unless `imagine`) onto `device` in `dtype` (either spelling;
        None: the checkpoint's, widened to float32 where the device has no native kernels for it, `serving_dtype`),
        with the engine `engine` preallocated for `max_batch_size` requests (`load_model`). imagine: both branches
        (a deploy checkpoint is refused with a ConfigError naming `strip`)."""
        if imagine:
            imagination.checkpoint_has_video(path)
        branches = ("action", "video") if imagine else ("action",)
        model, info = load_model(path, device, dtype, branches=branches, prepare=False)  # __init__ prepares
        return cls(model, model.cfg, info, engine=engine, max_batch_size=max_batch_size)

    @torch.inference_mode()
    def plan(self, mosaics, ego_states: np.ndarray, seeds: list[int],
             abort: Callable[[str], bool] | None = None, explain: Sequence[bool | str] = (),
             imagine: Sequence[bool] = ()) -> list[Plan]:
        """mosaics uint8 (B, history, view_h, mosaic_w, 3) -- or B requests, each an array (history, ...) or a
        sequence of history frames (view_h, mosaic_w, 3) -- and ego_states (B, history, 8) raw units -> B plans.

        abort(stage) is asked before each stage ("vis_enc", "prefix", then "step" before every Euler step; once
        before the captured unit in engine "cuda-graph"); when it answers True the remaining work is dropped and
        `PlanAborted(stage)` raised (the worker's deadline and cancellation check). explain: per request, False,
        True or "layers" (empty: none asks); imagine: per request, whether to add the imagined future (`imagines`)."""
        def check(stage: str) -> None:
            if abort is not None and abort(stage):
                raise PlanAborted(stage)

        cfg, dev = self.cfg, self.device
        b = len(seeds)
        clock = StageClock(dev)
        clock.start()
        mosaics = pack(mosaics)  # (B, T, H, W, 3); the paper counts packing in "other"
        want = (b, cfg.history, cfg.view_height, cfg.mosaic_width, 3)
        if mosaics.shape != want or mosaics.dtype != np.uint8:
            raise ConfigError(f"mosaics must be uint8 {want}, got {mosaics.dtype} {mosaics.shape}")
        if np.shape(ego_states) != (b, cfg.history, cfg.state_dim):
            raise ConfigError(f"ego_states must be ({b}, {cfg.history}, {cfg.state_dim}), got {np.shape(ego_states)}")
        state = normalize_state(torch.as_tensor(ego_states, dtype=torch.float32), cfg).to(dev)  # (B, T, 8)
        noise = action_noise(cfg, seeds, dev)  # (B, A, 3) at t = 1
        clock.mark("other")
        check("vis_enc")
        vae = self.model.vae
        clip = reference_patches(mosaics, vae.dtype, device=dev)  # (B, 12, 1 + T, H/2, W/2): the clip patchified
        z_ref = vae.encode_patches(clip)  # (B, z_dim, ref_latent_frames, h, w)
        del clip  # free the large buffers inside the stage that made them, so their cost is counted there
        clock.mark("vis_enc")
        shares = None
        if any(explain):
            a0, shares = self.engine.generate_explained(state, z_ref, noise, check)  # + (B, steps, layers, groups)
            shares = shares.cpu()
        else:
            a0 = self.engine.generate(state, z_ref, noise, check)  # (B, A, 3) normalized, t = 0
        clock.mark("core_gen")
        rows = [i for i, how in enumerate(imagine) if how]
        if rows:
            future, future_poses = self._imagine(state[rows], z_ref[rows], [seeds[i] for i in rows], check, clock)
        del z_ref
        poses = integrate_se2(denormalize_actions(a0.float().cpu(), cfg)).numpy()  # (B, A, 3)
        attention = [explanation.attention_answer(shares[i], cfg, layers=how == explanation.EXPLAIN_LAYERS)
                     if how else None for i, how in enumerate(explain)] if shares is not None else []
        clock.mark("other")
        timing = clock.read()
        plans = [Plan(poses=poses[i], times=self.times, navsim=poses[i, :cfg.navsim_poses], seed=s,
                      timing_ms=timing, attention=attention[i] if attention else None) for i, s in enumerate(seeds)]
        for j, i in enumerate(rows):
            plans[i].future, plans[i].future_poses = future[j], future_poses[j]
        return plans

    def _imagine(self, state, z_ref, seeds, check, clock) -> tuple[np.ndarray, np.ndarray]:
        """The joint path for these rows: imagined frames (R, future_frames, H, W, 3) uint8 and its poses (R, A, 3);
        the joint pass counted in core_gen, the decode in vae_dec."""
        if not self.imagines:
            raise ConfigError("imagine needs a planner over a two-branch model (from_checkpoint(imagine=True))")
        check("step")
        noise_a, noise_z = imagination.joint_noise(self.cfg, seeds, self.device)
        a0, z_fut = imagination.joint_sample(self.model, state, z_ref, noise_a, noise_z)
        clock.mark("core_gen")
        check("step")
        frames = imagination.decode_future(self.model, z_ref, z_fut)
        clock.mark("vae_dec")
        return frames, integrate_se2(denormalize_actions(a0.float().cpu(), self.cfg)).numpy()

    @property
    def imagines(self) -> bool:
        """Whether plans here can imagine: the model holds the video branch."""
        return "video" in self.model.branches

    @property
    def explains(self) -> bool:
        """Whether plans here can explain (`Engine.explains`: the eager engine)."""
        return self.engine.explains

    def warm_up(self, iters: int = 2, batch_sizes: tuple[int, ...] = (1,)) -> list[float]:
        """Compile or capture every engine graph size, then run full plans on random inputs (allocator, kernel
        selection, lazy caches); returns each plan's total ms."""
        self.engine.warm_up()
        out = []
        for b in batch_sizes:
            x = self.cfg.dummy_inputs(batch=b, seed=0)
            for _ in range(iters):
                plans = self.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), list(range(b)))
                out.append(plans[0].timing_ms["total"])
        return out

    # -- self-description ------------------------------------------------------------------------------------
    @property
    def dtype_name(self) -> str:
        return dtype_name(self.model.compute_dtype)

    def card(self) -> dict:
        """The model card the service reports: identity (name, version, sha256, trained), config summary, device,
        dtype, branches, parameters, engine. A model built in memory is named after its preset, version "0",
        sha256 a digest of its weights, trained false."""
        if self._card is None:
            cfg, info = self.cfg, self.info
            if info is not None:
                ident = {"name": info.name, "version": str(info.version), "sha256": info.sha256,
                         "trained": bool(info.trained)}
            else:
                ident = {"name": f"sv-wam-{cfg.name}-in-memory", "version": IN_MEMORY_VERSION,
                         "sha256": weights_digest(self.model), "trained": False}
            self._card = {
                **ident,
                "preset": cfg.name,
                "config": {"preset": cfg.name, "cameras": list(cfg.cameras), "view": [cfg.view_width, cfg.view_height],
                           "history": cfg.history, "action_tokens": cfg.action_tokens, "action_dt": cfg.action_dt,
                           "num_steps": cfg.num_steps, "flow_shift": cfg.flow_shift},
                "device": str(self.device), "dtype": self.dtype_name, "branches": list(self.model.branches),
                "parameters": sum(t.numel() for t in self.model.parameters()),
                "engine": self.engine.mode, "max_batch_size": self.engine.max_batch_size,
                "step_kernels": self.step_kernels(),
                "prompt_keys": self.model.prompt_keys,  # its cross-attention's keys: text_len, fewer where padded
            }
        return dict(self._card)

    def step_kernels(self) -> str:
        """Which kernels run the action steps' few-row GEMMs and attention: the hand-written AVX2 ones of
        `planner_service/kernels` (CPU float32 on an AVX2 CPU with them built and installed; on the block weights held
        in bf16 where the loader or the engine kept them so, `kernels.hold_bf16`), else torch's."""
        fp32_cpu = self.device.type == "cpu" and self.model.compute_dtype == torch.float32
        installed = kernels.installed(self.model)
        if not (fp32_cpu and installed is not None and installed.options.cpu_kernels and kernel_build.available()):
            return "torch"
        bf16 = all(getattr(m, "held", False) for block in self.model.dit.blocks for m in step_layers(block))
        return "cpu_kernels (avx2, bf16 block weights)" if bf16 else "cpu_kernels (avx2)"

    @torch.inference_mode()
    def self_check(self, tolerance: float = SELF_CHECK_TOLERANCE, seed: int = 0) -> dict:
        """The start-up check, on the loaded weights and device, random inputs:
        1. the engine's cached action path vs the uncached forward over [S, V_ref, A_t] with the explicit mask
           tensor: relative max difference of the action velocities at the first step;
        2. for a non-eager engine, its trajectories (normalized actions at t = 0, a full batch) vs the eager
           reference sampler `model.sample_actions`.
        `tolerance` is the float32 base (x100 for 16-bit weights, `config.self_check_tolerance`); `ok` when every
        relative difference is within it. max_rel_diff is the largest of them."""
        tol = self_check_tolerance(self.dtype_name, tolerance)
        model, cfg = self.model, self.cfg
        x = cfg.dummy_inputs(batch=1, seed=seed, device=self.device)
        t = cfg.schedule()[0]
        state, z_ref, a_t = x["state"], x["z_ref"], x["a_t"]
        cached = self.engine.prefix_velocity(state, z_ref, a_t, t).float()
        masked = model.joint_velocity(state, z_ref, a_t, None, t, mask="tensor")[0].float()  # explicit mask
        out = {"engine": self.engine.mode, "tolerance": tol, **_diff(cached, masked, "velocity_scale")}
        if self.engine.mode != "eager":
            b = self.engine.max_batch_size
            y = cfg.dummy_inputs(batch=b, seed=seed + 1, device=self.device)
            got = self.engine.generate(y["state"], y["z_ref"], y["a_t"]).float()
            want = model.sample_actions(y["state"], y["z_ref"], y["a_t"]).float()
            out["engine_vs_eager"] = _diff(got, want, "action_scale")
            out["max_rel_diff"] = max(out["max_rel_diff"], out["engine_vs_eager"]["max_rel_diff"])
        out["ok"] = out["max_rel_diff"] <= tol
        return out


def _diff(got: torch.Tensor, want: torch.Tensor, scale_name: str) -> dict:
    diff = float((got - want).abs().max())
    scale = float(want.abs().max())
    return {"max_abs_diff": diff, "max_rel_diff": diff / max(scale, 1e-12), scale_name: scale}


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of every parameter and buffer (an in-memory model's id)."""
    h = hashlib.sha256()
    for name, t in sorted({**dict(model.named_parameters()), **dict(model.named_buffers())}.items()):
        t = (t.to_dense() if t.is_mkldnn else t).detach().contiguous().cpu()  # a packed weight: its plain matrix
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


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
