"""Latency harness: the paper's three inference paths timed stage by stage, beside the paper and the hardware floor.

What it measures, from preprocessed inputs (uint8 mosaics + raw ego states on the host) to each path's outputs,
batch `--batch`, `--warmup` runs excluded, `--samples` runs kept, the device synchronized before any clock is read
(CUDA events between stages on a GPU, one synchronize at the end of a run; `time.perf_counter` on a CPU):
1. action-only, deployed ("Ours"): reference clip -> VAE encode -> prefix pass (K/V cache) -> `steps` Euler
   action steps against the cache -> denormalize -> SE(2);
2. joint action-video with the action-centered mask: the same encode, then `steps` masked joint forwards over
   [S, V_ref, A_t, V_fut_t] (future video denoised alongside the actions), SE(2), then the VAE decode of the
   predicted future latents;
3. w/o mask ("Ours (w/o mask)"): the joint sequence with full attention, so the video branch stays active;
   future-video decoding excluded, as in the paper.
Stages use the paper's vocabulary (DESIGN.md section 6): vis_enc (reference clip + VAE encode), core_gen (prefix
+ denoising steps), other (state normalization, noise, transfers, action decoding, SE(2)), vae_dec (path 2 only),
total (first clock to last). Each stage is also held against its floor: FLOPs (reference/wan22.md section 4,
from the config's dims) over a bf16 matmul peak, and bytes it must read over a copy bandwidth, both measured in
the same run; the floor is the sum over the stage's parts of max(compute time, read time).

Future-video decode: the causal decoder's first latent decodes to a single frame and every later one to 4 frames
continuing the ones before it, so the 3 future latents only mean "the next 12 frames" after the reference
latents. The harness decodes [z_ref, z_fut] (2 + 3 latents -> 17 frames: the 5-frame reference clip, then the
future) and keeps the last 12 frames. Decoding the 3 future latents as a fresh sequence would give 9 frames,
the first of them an image-latent reading of a 4-frame latent.

Model: seeded random weights (latency does not depend on their values) built on the meta device and materialized
straight in the target dtype (never a float32 copy of 5B parameters), or a checkpoint. Compile/CUDA-graph wrappers
of the fixed-shape action path live on `ActionSampler`; the model code is unchanged by them.

    planner-service bench --preset small --warmup 1 --samples 5
    python benchmarks/latency.py --preset wan2.2-ti2v-5b --paths action --warmup 1 --samples 3
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor, nn

from planner_service.config import PlannerConfig, preset
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.model.sv_wam import SVWAM, PrefixCache, cast_for_inference, init_weights
from planner_service.model.vae import WanVAE
from planner_service.preprocess import reference_clip

log = logging.getLogger(__name__)

DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32, "float16": torch.float16}
STAGES = ("vis_enc", "core_gen", "other", "vae_dec")
PATHS = {  # name -> (label in the H20 table, label in the H800 table)
    "action": ("Ours", "Action-only (deployed)"),
    "joint": (None, "Joint action-video"),
    "nomask": ("Ours (w/o mask)", None),
}
# DESIGN.md section 6: the paper's figures, ms; None where the paper gives none.
PAPER = {
    "h20": {"device": "NVIDIA H20", "rows": {
        "nomask": {"vis_enc": 438.4, "core_gen": 392.5, "other": 17.1, "total": 848.0, "total_std": 1.8},
        "action": {"vis_enc": 174.7, "core_gen": 151.4, "other": 15.5, "total": 341.6, "total_std": 2.1}},
        "future_decode_ms": 1394.3},
    "h800": {"device": "NVIDIA H800", "rows": {
        "action": {"vis_enc": 53.0, "core_gen": 123.0, "vae_dec": None, "total": 176.0, "speedup": 4.4},
        "joint": {"vis_enc": 135.0, "core_gen": 201.0, "vae_dec": 428.0, "total": 776.0, "speedup": 1.0}}},
}
DECODE_CHOICE = ("[z_ref, z_fut] decoded as one causal sequence (ref + fut latents -> 1 + 4(n-1) frames), "
                 "last future_frames kept")


# -- devices, clocks, measured ceilings ------------------------------------------------------------------

def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model} ({torch.get_num_threads()} threads)"


def device_slug(device: torch.device) -> str:
    """Short file-name form: 'cpu', 'h100', 'h200', ..."""
    if device.type != "cuda":
        return "cpu"
    name = torch.cuda.get_device_name(device).lower()
    for tag in ("h200", "h100", "h800", "h20", "a100", "l40s", "l4"):
        if tag in name:
            return tag
    return name.replace(" ", "-")


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class StageClock:
    """Per-stage times of one pipeline run. `mark(stage)` closes the stage that ran since the previous mark;
    stages may recur (other = before + after). CUDA events are recorded in stream order, so the run is never
    stalled by a clock; `read()` synchronizes once and returns ms per stage plus 'total'."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.device = device
        self._marks: list[tuple[str | None, Any]] = []

    def _now(self):
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def start(self) -> None:
        self._marks = [(None, self._now())]

    def mark(self, stage: str) -> None:
        self._marks.append((stage, self._now()))

    def read(self) -> dict[str, float]:
        sync(self.device)
        elapsed = (lambda a, b: a.elapsed_time(b)) if self.cuda else (lambda a, b: (b - a) * 1e3)
        out: dict[str, float] = {}
        for (_, a), (stage, b) in zip(self._marks[:-1], self._marks[1:]):
            out[stage] = out.get(stage, 0.0) + elapsed(a, b)
        out["total"] = elapsed(self._marks[0][1], self._marks[-1][1])
        return out


def stats(samples: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(samples), "std": statistics.pstdev(samples) if len(samples) > 1 else 0.0,
            "median": statistics.median(samples), "min": min(samples), "n": len(samples)}


def _best_ms(fn: Callable[[], Any], device: torch.device, iters: int) -> float:
    fn()
    fn()
    best = math.inf
    for _ in range(iters):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        best = min(best, (time.perf_counter() - t0) * 1e3)
    return best


@torch.no_grad()
def matmul_peak_flops(device: torch.device, dtype: torch.dtype, n: int | None = None, iters: int = 5) -> float:
    """Best achieved FLOP/s of a square matmul in `dtype`: the ceiling of compute-bound stages."""
    n = n or (8192 if device.type == "cuda" else 2048)
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n**3 / (_best_ms(lambda: a @ b, device, iters) / 1e3)


@torch.no_grad()
def memory_bandwidth(device: torch.device, mbytes: int | None = None, iters: int = 5) -> float:
    """Best achieved bytes/s of a large copy (read + write counted): the ceiling of weight-bound stages."""
    mbytes = mbytes or (2048 if device.type == "cuda" else 512)
    src = torch.ones(mbytes * 2**20, dtype=torch.uint8, device=device)
    dst = torch.empty_like(src)
    return 2 * src.numel() / (_best_ms(lambda: dst.copy_(src), device, iters) / 1e3)


# -- FLOPs and bytes per stage (reference/wan22.md section 4, from the config's dims) ----------------------

def _layer_flops(cfg: PlannerConfig, lq: int, lk: int) -> float:
    """One block for lq queries against lk self-attention keys: self q/k/v/o, cross q/o and FFN linears,
    self-attention scores + AV, cross-attention to text_len keys (the text K/V are cached per prompt)."""
    d, f, lt = cfg.dit.dim, cfg.dit.ffn_dim, cfg.dit.text_len
    return lq * 2 * (6 * d * d + 2 * d * f) + 4 * lq * lk * d + 4 * lq * lt * d


def _mlp_flops(tokens: int, din: int, d: int) -> float:
    return tokens * 2 * (din * d + d * d)  # Linear(din, d) - SiLU - Linear(d, d)


def _patch_flops(cfg: PlannerConfig, tokens: int) -> float:
    return tokens * 2 * math.prod(cfg.dit.patch_size) * cfg.dit.in_dim * cfg.dit.dim


def prefix_flops(cfg: PlannerConfig) -> float:
    """Prefix pass as implemented: tokenizers, full blocks for all but the last layer, K/V only in the last."""
    d, lp = cfg.dit.dim, cfg.prefix_tokens
    return (_mlp_flops(cfg.history, cfg.state_dim, d) + _patch_flops(cfg, cfg.ref_tokens)
            + (cfg.dit.num_layers - 1) * _layer_flops(cfg, lp, lp) + lp * 2 * 2 * d * d)


def step_flops(cfg: PlannerConfig) -> float:
    """One cached action step: the action tokens through every block against prefix + action keys, and the head."""
    d, a = cfg.dit.dim, cfg.action_tokens
    return (_mlp_flops(a, cfg.action_dim, d) + cfg.dit.num_layers * _layer_flops(cfg, a, cfg.prefix_tokens + a)
            + a * 2 * d * cfg.action_dim)


def joint_step_flops(cfg: PlannerConfig, masked: bool = True) -> float:
    """One joint forward over [S, V_ref, A, V_fut]. Masked, the mask runs as block-causal key ranges (prefix
    queries score prefix keys, actions prefix + actions, future video all keys); unmasked, every pair is scored."""
    d, lp, a, lf = cfg.dit.dim, cfg.prefix_tokens, cfg.action_tokens, cfg.fut_tokens
    n = lp + a + lf
    pairs = lp * lp + a * (lp + a) + lf * n if masked else n * n
    layer = _layer_flops(cfg, n, 0) + 4 * pairs * d
    video_out = math.prod(cfg.dit.patch_size) * cfg.dit.out_dim
    return (_mlp_flops(cfg.history, cfg.state_dim, d) + _patch_flops(cfg, cfg.ref_tokens + lf)
            + _mlp_flops(a, cfg.action_dim, d) + cfg.dit.num_layers * layer
            + a * 2 * d * cfg.action_dim + lf * 2 * d * video_out)


def _nbytes(module: nn.Module | None, keep: Callable[[str], bool] = lambda name: True) -> int:
    if module is None:
        return 0
    return sum(p.numel() * p.element_size() for name, p in module.named_parameters() if keep(name))


def _not_text_kv(name: str) -> bool:
    """Every block weight but the cross-attention K/V projections (their outputs are cached per prompt)."""
    return "cross_attn.k." not in name and "cross_attn.v." not in name


def _cache_bytes(model: SVWAM, rows: int, batch: int) -> int:
    d = model.cfg.dit
    return 2 * d.num_layers * batch * rows * d.dim * torch.empty((), dtype=model.compute_dtype).element_size()


def prefix_bytes(model: SVWAM, batch: int = 1) -> int:
    """Weights the prefix pass reads (all but the last block without the text K/V projections; the last block's
    K/V path) and the K/V cache it writes."""
    blocks = model.dit.blocks
    last = lambda n: n.startswith(("modulation", "self_attn.k.", "self_attn.v.", "self_attn.norm_k."))  # noqa: E731
    return (sum(_nbytes(b, _not_text_kv) for b in blocks[:-1]) + _nbytes(blocks[-1], last)
            + _nbytes(model.dit.patch_embedding) + _nbytes(model.sv.state_embedder)
            + _cache_bytes(model, model.cfg.prefix_tokens, batch))


def step_bytes(model: SVWAM, batch: int = 1) -> int:
    """Bytes one cached action step reads: every block weight but the text K/V projections, the action
    tokenizer and head, and the K/V cache (prefix + action rows)."""
    return (_nbytes(model.dit.blocks, _not_text_kv) + _nbytes(model.sv.action_embedder)
            + _nbytes(model.sv.action_head) + _cache_bytes(model, model.cfg.prefix_tokens + model.cfg.action_tokens,
                                                          batch))


def joint_step_bytes(model: SVWAM) -> int:
    """Weights one joint forward reads (activations not counted)."""
    return (_nbytes(model.dit.blocks, _not_text_kv) + _nbytes(model.dit.patch_embedding) + _nbytes(model.dit.head)
            + _nbytes(model.sv.state_embedder) + _nbytes(model.sv.action_embedder) + _nbytes(model.sv.action_head))


@torch.no_grad()
def vae_flops(cfg: PlannerConfig, batch: int = 1) -> dict[str, float]:
    """Encode of the reference clip and decode of [z_ref, z_fut], counted with FlopCounterMode on the meta device
    (convolutions and attention matmuls; norms and activations not counted), as wan22.md section 4.2 counts."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        vae = WanVAE(cfg.vae, decoder=True)
    lh, lw = cfg.latent_hw
    clip = torch.empty(batch, 3, cfg.clip_frames, cfg.view_height, cfg.mosaic_width, device="meta")
    z = torch.empty(batch, cfg.vae.z_dim, cfg.ref_latent_frames + cfg.fut_latent_frames, lh, lw, device="meta")
    out = {}
    for key, fn in (("encode", lambda: vae.encode(clip)), ("decode", lambda: vae.decode(z))):
        with FlopCounterMode(display=False) as counter:
            fn()
        out[key] = float(counter.get_total_flops())
    return out


def stage_work(model: SVWAM, path: str, batch: int) -> dict[str, list[tuple[float, float]]]:
    """Per stage, its parts as (FLOPs, bytes read): the floor of a part is max(FLOPs / peak, bytes / bandwidth)."""
    cfg, b, n = model.cfg, batch, cfg_steps(model.cfg)
    vae = vae_flops(cfg, b)
    enc_bytes = (_nbytes(model.vae.encoder) + _nbytes(model.vae.conv1)) * (1 + cfg.history // cfg.vae.temporal_stride)
    work = {"vis_enc": [(vae["encode"], enc_bytes)], "other": [(0.0, 0.0)]}
    if path == "action":
        work["core_gen"] = [(b * prefix_flops(cfg), prefix_bytes(model, b))] + [
            (b * step_flops(cfg), step_bytes(model, b))] * n
    else:
        work["core_gen"] = [(b * joint_step_flops(cfg, masked=path == "joint"), joint_step_bytes(model))] * n
    if path == "joint":
        dec = getattr(model.vae, "decoder", None)
        frames = cfg.ref_latent_frames + cfg.fut_latent_frames
        work["vae_dec"] = [(vae["decode"], (_nbytes(dec) + _nbytes(getattr(model.vae, "conv2", None))) * frames)]
    return work


def cfg_steps(cfg: PlannerConfig) -> int:
    return len(cfg.schedule()) - 1


def floors(work: dict[str, list[tuple[float, float]]], measured: dict[str, dict], peak: float, bw: float) -> dict:
    out = {}
    for stage, parts in work.items():
        flops, nbytes = sum(p[0] for p in parts), sum(p[1] for p in parts)
        compute_ms, read_ms = flops / peak * 1e3, nbytes / bw * 1e3
        floor_ms = sum(max(f / peak, m / bw) for f, m in parts) * 1e3
        mean = measured[stage]["mean"] if measured.get(stage) else None
        out[stage] = {"gflop": flops / 1e9, "weight_mb": nbytes / 1e6, "compute_floor_ms": compute_ms,
                      "bandwidth_floor_ms": read_ms, "floor_ms": floor_ms,
                      "fraction_of_limit": floor_ms / mean if mean and floor_ms > 0 else None,
                      "achieved_tflops": flops / (mean / 1e3) / 1e12 if mean and flops > 0 else None}
    total = sum(v["floor_ms"] for v in out.values())
    mean = measured["total"]["mean"]
    out["total"] = {"gflop": sum(v["gflop"] for v in out.values()),
                    "weight_mb": sum(v["weight_mb"] for v in out.values()),
                    "floor_ms": total, "fraction_of_limit": total / mean}
    return out


# -- the model and the action engine -------------------------------------------------------------------------

def build_model(cfg: PlannerConfig, dtype: torch.dtype, device: torch.device, branches: tuple[str, ...],
                seed: int = 0) -> SVWAM:
    """Seeded random weights: built on meta, cast on meta (so materialized straight in `dtype`, fp32 only where
    `keep_fp32` says), filled by `init_weights`, moved and prepared."""
    with torch.device("meta"):
        model = SVWAM(cfg, branches)
    cast_for_inference(model, dtype)
    init_weights(model, seed)
    model.requires_grad_(False)
    return model.to(device).eval().prepare()


class ActionSampler:
    """The deployed core generation (prefix pass + Euler steps over `cfg.schedule()`), run eagerly, with
    `torch.compile` on the fixed-shape prefix pass and action step, and/or as one captured CUDA graph.

    Same arithmetic as `SVWAM.sample_actions`; only the callables differ, and they live here, not in the model.
    A CUDA graph fixes the input addresses: `__call__` copies the inputs into static buffers and replays; the
    returned tensor is the graph's output buffer, overwritten by the next call.
    """

    def __init__(self, model: SVWAM, compile: bool = False, cuda_graph: bool = False):
        self.model = model
        self.schedule = model.cfg.schedule()
        self.encode_prefix: Callable[..., PrefixCache] = model.encode_prefix
        self.velocity: Callable[..., Tensor] = model.action_velocity
        if compile:
            self.encode_prefix = torch.compile(model.encode_prefix, dynamic=False)
            self.velocity = torch.compile(model.action_velocity, dynamic=False)
        if cuda_graph and model.device.type != "cuda":
            raise ValueError("CUDA graphs need a CUDA device")
        self.cuda_graph = cuda_graph
        self._graph: torch.cuda.CUDAGraph | None = None
        self._static: tuple[Tensor, ...] = ()
        self._out: Tensor | None = None

    @torch.inference_mode()
    def eager(self, state: Tensor, z_ref: Tensor, noise: Tensor) -> Tensor:
        cache = self.encode_prefix(state, z_ref)
        a = noise.to(self.model.device, torch.float32)  # (B, A, action_dim)
        ts = self.schedule
        for t, t_next in zip(ts[:-1], ts[1:]):
            a = a + (t_next - t) * self.velocity(cache, a, t)
        return a

    @torch.inference_mode()
    def setup(self, state: Tensor, z_ref: Tensor, noise: Tensor) -> None:
        """Compile (first calls) and capture, on inputs of the shapes that will be served. The inputs are cloned
        under inference mode, as the pipeline's own tensors are, so a compiled graph's guards hold when serving."""
        static = (state.clone(), z_ref.clone(), noise.to(torch.float32).clone())
        if not self.cuda_graph:
            self.eager(*static)
            return
        self._static = static
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm up (and compile) off the capture stream, as capture requires
            for _ in range(2):
                self.eager(*self._static)
        torch.cuda.current_stream().wait_stream(side)
        self._graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self._graph):
            self._out = self.eager(*self._static)

    def __call__(self, state: Tensor, z_ref: Tensor, noise: Tensor) -> Tensor:
        if self._graph is None:
            return self.eager(state, z_ref, noise)
        for buf, x in zip(self._static, (state, z_ref, noise)):
            buf.copy_(x, non_blocking=True)
        self._graph.replay()
        return self._out


# -- the three paths ----------------------------------------------------------------------------------------

def decode_future(model: SVWAM, z_ref: Tensor, z_fut: Tensor) -> Tensor:
    """Future video (B, 3, future_frames, H, W) in [-1, 1] from predicted future latents (module docstring)."""
    cfg = model.cfg
    video = model.vae.decode(torch.cat([z_ref, z_fut.float()], dim=2))  # (B, 3, 1 + 4 (Fr + Ff - 1), H, W)
    assert video.shape[2] == cfg.clip_frames + cfg.future_frames
    return video[:, :, -cfg.future_frames:]


class Pipelines:
    """The three inference paths on one model and one set of host inputs, each run under a `StageClock`."""

    def __init__(self, model: SVWAM, sampler: ActionSampler, batch: int):
        self.model, self.sampler, self.cfg = model, sampler, model.cfg
        self.device = model.device
        x = self.cfg.dummy_inputs(batch=batch, seed=0)  # host tensors, as the planner receives them
        self.mosaics, self.ego_states = x["mosaics"], x["ego_states"]
        if self.device.type == "cuda":
            self.mosaics, self.ego_states = self.mosaics.pin_memory(), self.ego_states.pin_memory()
        self.seeds = list(range(batch))
        self.outputs: dict[str, Any] = {}

    def _inputs(self, video: bool) -> tuple[Tensor, Tensor, Tensor | None]:
        cfg, dev = self.cfg, self.device
        state = normalize_state(self.ego_states, cfg).to(dev)  # (B, history, 8)
        gens = [torch.Generator().manual_seed(s) for s in self.seeds]
        noise = torch.stack([torch.randn(cfg.action_tokens, cfg.action_dim, generator=g) for g in gens]).to(dev)
        z_fut = None
        if video:
            lh, lw = cfg.latent_hw
            z_fut = torch.stack([torch.randn(cfg.vae.z_dim, cfg.fut_latent_frames, lh, lw, generator=g)
                                 for g in gens]).to(dev)  # (B, z_dim, Ff, h, w) at t = 1
        return state, noise, z_fut

    def _encode(self) -> Tensor:
        clip = reference_clip(self.mosaics, device=self.device)  # (B, 3, 1 + history, H, W) in [-1, 1]
        return self.model.vae.encode(clip)  # (B, z_dim, ref_latent_frames, h, w)

    def _trajectory(self, a0: Tensor) -> Tensor:
        return integrate_se2(denormalize_actions(a0.float().cpu(), self.cfg))  # (B, A, 3) on the host

    @torch.inference_mode()
    def action(self, clock: StageClock) -> None:
        clock.start()
        state, noise, _ = self._inputs(video=False)
        clock.mark("other")
        z_ref = self._encode()
        clock.mark("vis_enc")
        a0 = self.sampler(state, z_ref, noise)
        clock.mark("core_gen")
        self.outputs["action"] = self._trajectory(a0)
        clock.mark("other")

    def _joint(self, clock: StageClock, masked: bool, decode: bool) -> tuple[Tensor, Tensor | None]:
        clock.start()
        state, a, z = self._inputs(video=True)
        clock.mark("other")
        z_ref = self._encode()
        clock.mark("vis_enc")
        ts = self.cfg.schedule()
        for t, t_next in zip(ts[:-1], ts[1:]):
            v_a, v_z = self.model.joint_velocity(state, z_ref, a, z, t, mask="ranges" if masked else "none")
            a, z = a + (t_next - t) * v_a, z + (t_next - t) * v_z
        clock.mark("core_gen")
        poses = self._trajectory(a)
        clock.mark("other")
        video = None
        if decode:
            video = decode_future(self.model, z_ref, z)
            clock.mark("vae_dec")
        return poses, video

    @torch.inference_mode()
    def joint(self, clock: StageClock) -> None:
        self.outputs["joint"] = self._joint(clock, masked=True, decode=True)

    @torch.inference_mode()
    def nomask(self, clock: StageClock) -> None:
        self.outputs["nomask"] = self._joint(clock, masked=False, decode=False)


def time_path(run: Callable[[StageClock], None], device: torch.device, warmup: int, samples: int) -> dict:
    clock = StageClock(device)
    for _ in range(warmup):
        run(clock)
        clock.read()
    runs = []
    for _ in range(samples):
        run(clock)
        runs.append(clock.read())
    return {stage: stats([r[stage] for r in runs]) if stage in runs[0] else None for stage in (*STAGES, "total")}


# -- tables ---------------------------------------------------------------------------------------------------

def md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _ms(x: float | None) -> str:
    return "-" if x is None else (f"{x:.1f}" if x < 1000 else f"{x:.0f}")


def _mean(stage: dict | None) -> float | None:
    return None if stage is None else stage["mean"]


def _total(stage: dict) -> str:
    return f"{stage['mean']:.1f} ± {stage['std']:.1f}"


def table_h20(paths: dict[str, dict]) -> str:
    """The paper's H20 table layout, measured rows beside the paper's."""
    paper = PAPER["h20"]["rows"]
    rows = []
    base = paths.get("action", {}).get("stages")
    for key in ("nomask", "action"):
        label, p = PATHS[key][0], paper[key]
        s = paths.get(key, {}).get("stages")
        ratio = f"{s['total']['mean'] / base['total']['mean']:.2f}x" if s and base else "-"
        if s:
            rows.append([label, _ms(_mean(s["vis_enc"])), _ms(_mean(s["core_gen"])), _ms(_mean(s["other"])),
                         _total(s["total"]), ratio])
        else:
            rows.append([label, "not run", "", "", "", ""])
        rows.append([f"{label}, paper (H20)", _ms(p["vis_enc"]), _ms(p["core_gen"]), _ms(p["other"]),
                     f"{p['total']:.1f} ± {p['total_std']:.1f}", f"{p['total'] / paper['action']['total']:.2f}x"])
    return md_table(["Method", "Vis. Enc.", "Core Gen.", "Other", "Total (ms) mean ± std", "Total vs Ours"], rows)


def table_h800(paths: dict[str, dict]) -> str:
    """The paper's H800 table layout (action-only vs joint action-video, speedup = joint total / row total)."""
    paper = PAPER["h800"]["rows"]
    joint = paths.get("joint", {}).get("stages")
    rows = []
    for key in ("action", "joint"):
        label, p = PATHS[key][1], paper[key]
        s = paths.get(key, {}).get("stages")
        if s:
            speed = f"{joint['total']['mean'] / s['total']['mean']:.2f}x" if joint else "-"
            rows.append([label, _ms(_mean(s["vis_enc"])), _ms(_mean(s["core_gen"])), _ms(_mean(s["vae_dec"])),
                         _ms(_mean(s["other"])), _total(s["total"]), speed])
        else:
            rows.append([label, "not run", "", "", "", "", ""])
        rows.append([f"{label}, paper (H800)", f"~{p['vis_enc']:.0f}", f"~{p['core_gen']:.0f}",
                     "-" if p["vae_dec"] is None else f"~{p['vae_dec']:.0f}", "-", f"~{p['total']:.0f}",
                     f"~{p['speedup']:.1f}x"])
    return md_table(["Inference path", "Input Enc.", "Core Gen.", "VAE Dec.", "Other", "Total (ms)", "Speedup"], rows)


def _part(floor: dict, key: str) -> str:
    return f"{floor[key]:.2f}" if key in floor else ""  # the total row has no compute/read split


def table_floor(paths: dict[str, dict]) -> str:
    rows = []
    for key, res in paths.items():
        for stage in (*STAGES, "total"):
            f, s = res["floor"].get(stage), res["stages"].get(stage)
            if f is None or s is None:
                continue
            frac = f["fraction_of_limit"]
            rows.append([key, stage, _ms(s["mean"]), f"{f['gflop']:.1f}", f"{f['weight_mb']:.0f}",
                         _part(f, "compute_floor_ms"), _part(f, "bandwidth_floor_ms"),
                         f"{f['floor_ms']:.2f}", "-" if frac is None else f"{frac:.1%}",
                         f"{f['achieved_tflops']:.2f}" if f.get("achieved_tflops") else "-"])
    return md_table(["path", "stage", "measured ms", "GFLOP", "MB read", "compute floor ms", "read floor ms",
                     "floor ms", "floor / measured", "achieved TFLOP/s"], rows)


def markdown(result: dict) -> str:
    r = result
    c = r["ceilings"]
    lines = [
        f"# Latency, preset `{r['preset']}` on {r['device']}", "",
        f"{r['dtype']}, batch {r['batch']}, {r['steps']} Euler steps, {r['warmup']} warm-up and {r['samples']} "
        f"timed runs per path, compile {'on' if r['compile'] else 'off'}, CUDA graph "
        f"{'on' if r['cuda_graph'] else 'off'}, VAE layout {r['vae_layout']}"
        f"{' with compiled norms' if r['vae_compile_norms'] else ''}; {r['weights']}. "
        "Stage means in ms; total mean ± std. "
        "Paper rows from DESIGN.md section 6.", "",
        "## Trajectory latency (the paper's H20 table layout; future-video decoding excluded)", "",
        table_h20(r["paths"]), "",
        "## Action-only vs joint action-video (the paper's H800 table layout)", "",
        table_h800(r["paths"]), "",
        f"Future-video decode: {r['decode']}.", "",
        f"## Against the hardware, same run: matmul peak {c['matmul_peak_tflops']:.2f} TFLOP/s ({r['dtype']}), "
        f"copy bandwidth {c['bandwidth_gbs']:.1f} GB/s", "",
        "Floor of a stage = sum over its parts (VAE, prefix, each step) of max(FLOPs / peak, bytes / bandwidth); "
        "bytes are weights read (and the K/V cache), activations not counted; VAE FLOPs counted on meta.", "",
        table_floor(r["paths"]), "",
        f"Set-up (excluded from the timings): {', '.join(f'{k} {v:.1f} s' for k, v in r['setup_s'].items())}. "
        f"Code: commit {str(r['source']['commit'])[:10]}, uncommitted {r['source']['uncommitted'] or 'none'}.",
    ]
    engines = {k: v for k, v in r["paths"].items() if k.startswith("action")}
    if len(engines) > 1 or r["engine_max_abs_diff"]:
        lines += ["", "## Action-path engines (same model, same run)", "", table_engines(r)]
    return "\n".join(lines)


def table_engines(r: dict) -> str:
    rows = []
    for key, res in r["paths"].items():
        if not key.startswith("action"):
            continue
        engine = key[len("action["):-1] if "[" in key else _engine_name(r["compile"], r["cuda_graph"])
        s = res["stages"]
        diff = r["engine_max_abs_diff"].get(engine)
        rows.append([engine, f"{r['setup_s'][f'engine {engine}']:.1f}", _total(s["core_gen"]), _total(s["total"]),
                     "-" if diff is None else f"{diff:.2e}"])
    return md_table(["engine", "set-up s", "Core Gen. ms", "Total ms", "max abs diff vs eager"], rows)


def plot(result: dict, path: Path) -> Path:
    """Stacked stage bars: the measured paths beside the paper's rows."""
    try:
        import matplotlib
    except ImportError as e:
        raise SystemExit("--plot needs matplotlib: pip install 'planner-service[plot]'") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = [(f"{key}\n(this run)", {s: _mean(v) or 0.0 for s, v in res["stages"].items() if s != "total"})
            for key, res in result["paths"].items()]
    for dev in ("h20", "h800"):
        for key, p in PAPER[dev]["rows"].items():
            bars.append((f"{key}\n(paper {dev.upper()})", {s: p.get(s) or 0.0 for s in STAGES}))
    fig, ax = plt.subplots(figsize=(1.4 * len(bars) + 2, 4.5))
    bottom = [0.0] * len(bars)
    for stage in STAGES:
        vals = [b[1].get(stage, 0.0) for b in bars]
        ax.bar([b[0] for b in bars], vals, bottom=bottom, label=stage)
        bottom = [x + y for x, y in zip(bottom, vals)]
    ax.set_ylabel("ms")
    ax.set_title(f"{result['preset']} on {result['device']}", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -- command line --------------------------------------------------------------------------------------------

def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="planner-service bench", description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default="wan2.2-ti2v-5b", help="config preset with seeded random weights")
    src.add_argument("--checkpoint", default=None, help="checkpoint directory instead of random weights")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default=None, choices=sorted(DTYPES),
                   help="default bfloat16 where the device supports it, else float32")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--samples", type=int, default=30)
    p.add_argument("--steps", type=int, default=2, help="Euler steps (the config's num_steps)")
    p.add_argument("--paths", default="action,joint,nomask", help="comma list of action, joint, nomask")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                   help="torch.compile the prefix pass and the action step")
    p.add_argument("--cuda-graph", action=argparse.BooleanOptionalAction, default=False,
                   help="capture the action path's core generation (prefix + steps) as one CUDA graph")
    p.add_argument("--engines", default=None,
                   help="also time the action path with these engines on the same model, comma list of "
                        "eager, compile, graph, compile+graph (rows action[<engine>])")
    p.add_argument("--vae-layout", default="auto", choices=["auto", "contiguous", "channels_last_3d"],
                   help="VAE activation layout (auto: the VAE's own choice for the weight dtype)")
    p.add_argument("--vae-compile-norms", action="store_true", help="fuse the VAE's RMS_norm + SiLU (torch.compile)")
    p.add_argument("--peak-n", type=int, default=None, help="matmul size of the peak measurement (default 8192 GPU, "
                   "2048 CPU)")
    p.add_argument("--bandwidth-mb", type=int, default=None, help="copy size of the bandwidth measurement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results", help="results folder")
    p.add_argument("--name", default=None, help="result file stem (default <device>-<preset>)")
    p.add_argument("--plot", action="store_true", help="also write <name>.png (needs matplotlib)")
    return p


def _source_version() -> dict[str, Any]:
    """The commit the package was run from and its uncommitted files, so a figure can be traced to code."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        git = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True, text=True,  # noqa: E731
                                        timeout=10, check=True).stdout
        dirty = [line[3:] for line in git("status", "--porcelain", "--", "planner_service").splitlines()]
        return {"commit": git("rev-parse", "HEAD").strip(), "uncommitted": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "uncommitted": None}


def _default_dtype(device: torch.device) -> str:
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return "float32"
    return "bfloat16"


VAE_LAYOUTS = {"contiguous": torch.contiguous_format, "channels_last_3d": torch.channels_last_3d}
ENGINES = {"eager": (False, False), "compile": (True, False), "graph": (False, True), "compile+graph": (True, True)}


def _engine_name(compile: bool, cuda_graph: bool) -> str:
    return {v: k for k, v in ENGINES.items()}[(compile, cuda_graph)]


def _time_and_count(pipes: Pipelines, model: SVWAM, path: str, key: str, args: argparse.Namespace) -> dict:
    log.info("timing %s: %d warm-up, %d samples", key, args.warmup, args.samples)
    t0 = time.perf_counter()
    stages = time_path(getattr(pipes, path), model.device, args.warmup, args.samples)
    log.info("%s: %s (%.1f s)", key, json.dumps({k: round(v["mean"], 2) for k, v in stages.items() if v}),
             time.perf_counter() - t0)
    return {"stages": stages, "work": stage_work(model, path, args.batch)}


def run(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    paths = [p for p in args.paths.split(",") if p]
    unknown = set(paths) - set(PATHS)
    if unknown:
        raise SystemExit(f"--paths: unknown {sorted(unknown)}; known: {list(PATHS)}")
    extra = [e for e in (args.engines or "").split(",") if e]
    if set(extra) - set(ENGINES):
        raise SystemExit(f"--engines: unknown {sorted(set(extra) - set(ENGINES))}; known: {list(ENGINES)}")
    if device.type != "cuda" and (args.cuda_graph or any("graph" in e for e in extra)):
        raise SystemExit("CUDA graphs need a CUDA device")
    dtype_name = args.dtype or _default_dtype(device)
    dtype = DTYPES[dtype_name]
    branches = ("action", "video") if set(paths) & {"joint", "nomask"} else ("action",)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed shapes: let cuDNN pick the fastest conv algorithms
    setup: dict[str, float] = {}
    t0 = time.perf_counter()
    if args.checkpoint:
        from planner_service.checkpoint import load_checkpoint

        model, info = load_checkpoint(args.checkpoint, device=device, dtype=dtype, branches=branches, verify=True)
        weights = f"checkpoint {info.name} ({info.sha256[:12]})"
    else:
        cfg = preset(args.preset)
        model = build_model(cfg, dtype, device, branches, args.seed)
        weights = f"seeded random weights (seed {args.seed})"
    if args.steps != model.cfg.num_steps:
        model.cfg = model.cfg.replace(num_steps=args.steps)
        model.prepare()
    cfg = model.cfg
    if args.vae_layout != "auto":
        model.vae.memory_format = VAE_LAYOUTS[args.vae_layout]
    if args.vae_compile_norms:
        model.vae.compile_norms()
    setup["build"] = time.perf_counter() - t0
    log.info("built %s (%s, %s) on %s in %.1f s", cfg.name, dtype_name, "+".join(branches), device, setup["build"])

    peak = matmul_peak_flops(device, dtype, n=args.peak_n)  # the ceilings, same run and device
    bw = memory_bandwidth(device, mbytes=args.bandwidth_mb)
    log.info("matmul peak %.2f TFLOP/s (%s), copy bandwidth %.1f GB/s", peak / 1e12, dtype_name, bw / 1e9)
    result = {
        "preset": cfg.name, "device": device_name(device), "device_slug": device_slug(device), "dtype": dtype_name,
        "batch": args.batch, "warmup": args.warmup, "samples": args.samples, "steps": cfg_steps(cfg),
        "compile": args.compile, "cuda_graph": args.cuda_graph, "vae_layout": args.vae_layout,
        "vae_compile_norms": args.vae_compile_norms,
        "weights": weights, "branches": list(branches), "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "decode": DECODE_CHOICE,
        "ceilings": {"matmul_peak_tflops": peak / 1e12, "bandwidth_gbs": bw / 1e9},
        "setup_s": setup, "engine_max_abs_diff": {}, "engine_errors": {}, "source": _source_version(),
        "paths": {}, "paper": PAPER,
    }
    pipes = Pipelines(model, ActionSampler(model), args.batch)
    primary = _engine_name(args.compile, args.cuda_graph)
    # The main engine's action path and the other paths first, then the extra engines: the tables are written
    # after every path, so a run cut short (a time limit, an engine that fails to compile) keeps what it measured.
    order = [("action", primary)] if "action" in paths else []
    order += [(key, None) for key in paths if key != "action"]
    order += [("action", e) for e in extra if e != primary and "action" in paths]
    for path, engine in order:
        key = path if engine in (None, primary) else f"action[{engine}]"
        if engine is not None:
            try:
                pipes.sampler = _engine(model, engine, args.batch, result)
            except Exception as e:  # noqa: BLE001  an extra engine's failure must not lose the other figures
                if engine == primary:
                    raise
                log.exception("engine %s failed; skipped", engine)
                result["engine_errors"][engine] = repr(e)
                continue
        res = _time_and_count(pipes, model, path, key, args)
        res["floor"] = floors(res.pop("work"), res["stages"], peak, bw)
        result["paths"][key] = res
        _write(result, args, device)
    return result


def _engine(model: SVWAM, engine: str, batch: int, result: dict) -> ActionSampler:
    """Build, compile/capture and check one action engine; its set-up time and max abs diff go into result."""
    t0 = time.perf_counter()
    sampler = ActionSampler(model, *ENGINES[engine])
    x = model.cfg.dummy_inputs(batch=batch, seed=0, device=model.device)
    sampler.setup(x["state"], x["z_ref"], x["a_t"])
    sync(model.device)
    result["setup_s"][f"engine {engine}"] = time.perf_counter() - t0
    if engine != "eager":  # a wrapped engine must compute what the model computes
        with torch.inference_mode():
            got = sampler(x["state"], x["z_ref"], x["a_t"]).float()
            want = model.sample_actions(x["state"], x["z_ref"], x["a_t"]).float()
        result["engine_max_abs_diff"][engine] = diff = float((got - want).abs().max())
        log.info("engine %s vs eager sample_actions: max abs diff %.3g", engine, diff)
    return sampler


def _write(result: dict, args: argparse.Namespace, device: torch.device) -> None:
    paths = result["paths"]
    a = paths.get("action")
    if a:
        result["ratios"] = {f"{k} total / action total": v["stages"]["total"]["mean"] / a["stages"]["total"]["mean"]
                            for k, v in paths.items() if k != "action"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.name or f"{device_slug(device)}-{result['preset']}"
    (out / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"{name}.md").write_text(markdown(result) + "\n")
    if args.plot:
        plot(result, out / f"{name}.png")
    log.info("wrote %s", out / f"{name}.json")


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = run(parser().parse_args(argv))
    print(markdown(result))
    print(json.dumps(result))
    return result
