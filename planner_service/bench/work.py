"""The work model: FLOPs and bytes each stage must do (reference/wan22.md section 4, from the config's dims), and
the floor of a stage = sum over its parts of max(FLOPs / matmul peak, bytes read / copy bandwidth). The imagine
path's work is the action path's and then the joint path's core generation and decode.

Counts follow the code as implemented (the prefix's last layer computes K/V only; the text K/V are cached per
prompt; the masked joint forward scores only the key ranges the mask allows). Tests hold the DiT formulas
equal to `FlopCounterMode`'s count. What it does not know: clocks, devices, the report.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from planner_service.config import PlannerConfig
from planner_service.model.sv_wam import SVWAM
from planner_service.model.vae import WanVAE


def _layer_flops(cfg: PlannerConfig, lq: int, lk: int, prompt_keys: int | None) -> float:
    """One block for lq queries against lk self-attention keys: self q/k/v/o, cross q/o and FFN linears,
    self-attention scores + AV, cross-attention to the prompt's keys (the text K/V are cached per prompt):
    text_len, or where its repeated rows are merged its distinct ones (`SVWAM.prompt_keys`)."""
    d, f, lt = cfg.dit.dim, cfg.dit.ffn_dim, prompt_keys or cfg.dit.text_len
    return lq * 2 * (6 * d * d + 2 * d * f) + 4 * lq * lk * d + 4 * lq * lt * d


def _mlp_flops(tokens: int, din: int, d: int) -> float:
    return tokens * 2 * (din * d + d * d)  # Linear(din, d) - SiLU - Linear(d, d)


def _patch_flops(cfg: PlannerConfig, tokens: int) -> float:
    return tokens * 2 * math.prod(cfg.dit.patch_size) * cfg.dit.in_dim * cfg.dit.dim


def prefix_flops(cfg: PlannerConfig, prompt_keys: int | None = None) -> float:
    """Prefix pass as implemented: tokenizers, full blocks for all but the last layer, K/V only in the last."""
    d, lp = cfg.dit.dim, cfg.prefix_tokens
    return (_mlp_flops(cfg.history, cfg.state_dim, d) + _patch_flops(cfg, cfg.ref_tokens)
            + (cfg.dit.num_layers - 1) * _layer_flops(cfg, lp, lp, prompt_keys) + lp * 2 * 2 * d * d)


def step_flops(cfg: PlannerConfig, prompt_keys: int | None = None) -> float:
    """One cached action step: the action tokens through every block against prefix + action keys, and the head."""
    d, a = cfg.dit.dim, cfg.action_tokens
    layer = _layer_flops(cfg, a, cfg.prefix_tokens + a, prompt_keys)
    return _mlp_flops(a, cfg.action_dim, d) + cfg.dit.num_layers * layer + a * 2 * d * cfg.action_dim


def joint_step_flops(cfg: PlannerConfig, masked: bool = True, prompt_keys: int | None = None) -> float:
    """One joint forward over [S, V_ref, A, V_fut]. Masked, the mask runs as block-causal key ranges (prefix
    queries score prefix keys, actions prefix + actions, future video all keys); unmasked, every pair is scored."""
    d, lp, a, lf = cfg.dit.dim, cfg.prefix_tokens, cfg.action_tokens, cfg.fut_tokens
    n = lp + a + lf
    pairs = lp * lp + a * (lp + a) + lf * n if masked else n * n
    layer = _layer_flops(cfg, n, 0, prompt_keys) + 4 * pairs * d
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


def _prompt_kv_bytes(model: SVWAM, layers: int) -> int:
    """The prompt's cached K/V that `layers` cross-attentions read (one prompt for every batch row)."""
    d = model.cfg.dit
    return 2 * layers * model.prompt_keys * d.dim * torch.empty((), dtype=model.compute_dtype).element_size()


def prefix_bytes(model: SVWAM, batch: int = 1) -> int:
    """Weights the prefix pass reads (all but the last block without the text K/V projections; the last block's
    K/V path), the prompt's K/V its cross-attentions read and the K/V cache it writes."""
    blocks = model.dit.blocks
    last = lambda n: n.startswith(("modulation", "self_attn.k.", "self_attn.v.", "self_attn.norm_k."))  # noqa: E731
    return (sum(_nbytes(b, _not_text_kv) for b in blocks[:-1]) + _nbytes(blocks[-1], last)
            + _nbytes(model.dit.patch_embedding) + _nbytes(model.sv.state_embedder)
            + _prompt_kv_bytes(model, len(blocks) - 1) + _cache_bytes(model, model.cfg.prefix_tokens, batch))


def step_bytes(model: SVWAM, batch: int = 1) -> int:
    """Bytes one cached action step reads: every block weight but the text K/V projections (as held: float32,
    or bf16 where `kernels.hold_bf16` holds them), the action tokenizer and head, the prompt's K/V and the K/V cache
    (prefix + action rows)."""
    blocks = model.dit.blocks
    return (sum(_nbytes(b, _not_text_kv) for b in blocks) + _nbytes(model.sv.action_embedder)
            + _nbytes(model.sv.action_head) + _prompt_kv_bytes(model, len(blocks))
            + _cache_bytes(model, model.cfg.prefix_tokens + model.cfg.action_tokens, batch))


def joint_step_bytes(model: SVWAM) -> int:
    """Weights one joint forward reads and the prompt's K/V (activations not counted)."""
    return (_nbytes(model.dit.blocks, _not_text_kv) + _nbytes(model.dit.patch_embedding) + _nbytes(model.dit.head)
            + _nbytes(model.sv.state_embedder) + _nbytes(model.sv.action_embedder) + _nbytes(model.sv.action_head)
            + _prompt_kv_bytes(model, len(model.dit.blocks)))


@torch.no_grad()
def vae_flops(cfg: PlannerConfig, batch: int = 1) -> dict[str, float]:
    """Encode of the reference clip and decode of [z_ref, z_fut], counted with FlopCounterMode on the meta device
    (convolutions and attention matmuls; norms and activations not counted), as wan22.md section 4.2 counts."""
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
    work = {"vis_enc": [(vae["encode"], enc_bytes)], "other": [(0.0, 0.0)], "core_gen": []}
    if path in ("action", "imagine"):  # imagine: the deployed plan, then the joint pass
        keys = model.prompt_keys
        work["core_gen"] += [(b * prefix_flops(cfg, keys), prefix_bytes(model, b))] + [
            (b * step_flops(cfg, keys), step_bytes(model, b))] * n
    if path != "action":
        work["core_gen"] += [(b * joint_step_flops(cfg, path != "nomask", model.prompt_keys),
                              joint_step_bytes(model))] * n
    if path in ("joint", "imagine"):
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
