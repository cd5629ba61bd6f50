"""Wan2.2 diffusion transformer (the TI2V-5B `WanModel`), with the official state-dict key names.

What it is: patch embedding, text and time embeddings, `num_layers` blocks of modulated self-attention (q/k
RMSNorm across all heads, interleaved-pair 3D RoPE), affine-LN cross-attention to a `text_len`-row text
context, modulated GELU FFN, and the modulated video head. `WanDiT.forward_video` is the plain Wan2.2 forward
on video latents (it is also SV-WAM's future-video branch); the block and embedding pieces are public so the
SV-WAM action path (`sv_wam.py`) can run masked, prefix-cached and action-only variants on the same weights.

What it does not know: SV-WAM tokens, masks or caches beyond "write this call's K/V into a buffer"; the hardware.
All self-attention goes through the one `SelfAttention.attend` (key ranges, an explicit mask, or none; optional
cache buffers). This is plain PyTorch, the reference the CPU kernels are checked against: `planner_service.kernels`
swaps its forms in at explicit points on install (the classes of `Linear`, `SelfAttention`, `CrossAttention`,
`Block` and the FFN; `SelfAttention.project` and `attend_all` are the attention's hook points).

Conventions:
- timesteps are on Wan's 0..1000 scale (flow time t maps to 1000 t); the sinusoid takes the raw value.
- the residual stream, time embeddings, modulation, every LayerNorm and the head run in float32, as the
  official model does; the big Linear layers run in their compute dtype (their weight's; bf16 for deployment).
  There is no autocast: each matmul casts its input to its compute dtype (`Linear`).
- tokens are (f, h, w) row-major over the patchified grid; shapes use B batch, L tokens, D dim, H heads,
  Dh head_dim.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from planner_service.config import DiTConfig, require


class Linear(nn.Linear):
    """nn.Linear in its compute dtype: the input is cast to it (there is no autocast), the weight's dtype here. The
    DiT's big Linears and the SV tokenizers' are these; `planner_service.kernels` swaps in its forms on install
    (`KernelLinear`: few-row GEMM kernels, packed weights, bf16 weights held for float32 compute)."""

    @property
    def compute_dtype(self) -> torch.dtype:
        return self.weight.dtype

    def forward(self, x: Tensor) -> Tensor:
        return F.linear(x.to(self.compute_dtype), self.weight, self.bias)  # (..., in) -> (..., out)


def sinusoidal_embedding(timesteps: Tensor, dim: int) -> Tensor:
    """Wan's timestep sinusoid: [cos(t w_i), sin(t w_i)], w_i = 10000^(-i/half), computed in float64."""
    half = dim // 2
    freqs = torch.pow(10000.0, -torch.arange(half, dtype=torch.float64, device=timesteps.device) / half)
    angles = timesteps.to(torch.float64)[..., None] * freqs  # (..., half)
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1).float()


def rope_inv_freqs(cfg: DiTConfig) -> list[Tensor]:
    """Per-axis inverse frequencies (frame, row, column), each with its own base dimension, float64."""
    return [1.0 / cfg.rope_theta ** (torch.arange(0, d, 2, dtype=torch.float64) / d) for d in cfg.rope_axis_dims]


def rope_tables(cfg: DiTConfig, positions: Tensor) -> Tensor:
    """Unit complex rotations e^{i phi} of shape (L, Dh/2) for integer (f, h, w) positions (L, 3): angles in
    float64, table complex64. Position (0, 0, 0) is the identity, which is how state and action tokens get
    "no rotation"."""
    require(positions.ndim == 2 and positions.shape[1] == 3, f"positions must be (L, 3), got {tuple(positions.shape)}")
    require(int(positions.max()) < cfg.rope_max_positions,
            f"RoPE table holds {cfg.rope_max_positions} positions per axis, got {int(positions.max())}")
    pos = positions.to(torch.float64).cpu()
    angles = torch.cat([pos[:, i, None] * f for i, f in enumerate(rope_inv_freqs(cfg))], dim=1)  # (L, Dh/2)
    return torch.polar(torch.ones_like(angles), angles).to(torch.complex64)


def grid_positions(frames: int, height: int, width: int, first_frame: int = 0) -> Tensor:
    """(f, h, w) indices of a token grid in row-major order: (frames * height * width, 3)."""
    f, h, w = torch.meshgrid(
        torch.arange(first_frame, first_frame + frames), torch.arange(height), torch.arange(width), indexing="ij")
    return torch.stack([f, h, w], dim=-1).reshape(-1, 3)


def apply_rope(x: Tensor, freqs: Tensor) -> Tensor:
    """Rotate consecutive pairs (2i, 2i+1) of x (B, L, H, Dh) by the complex table freqs (L, Dh/2); fp32 out.
    One complex multiply: the pair (x0, x1) is the complex number x0 + i x1."""
    xc = torch.view_as_complex(x.float().unflatten(-1, (-1, 2)))  # (B, L, H, Dh/2)
    return torch.view_as_real(xc * freqs[:, None]).flatten(-2)


class RMSNorm(nn.Module):
    """RMS norm over the last dim (all heads jointly), computed in fp32, cast back, then scaled by weight."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return F.rms_norm(x.float(), (x.shape[-1],), eps=self.eps).type_as(x) * self.weight


class LayerNorm(nn.LayerNorm):
    """LayerNorm computed in fp32 and cast back to the input dtype (parameters, if any, stay fp32)."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.float()).type_as(x)


class SelfAttention(nn.Module):
    """Multi-head attention with q/k RMSNorm across all heads; `attend` is the one self-attention of the model."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        d = cfg.dim
        self.num_heads = cfg.num_heads
        self.q, self.k, self.v, self.o = (Linear(d, d) for _ in range(4))
        self.norm_q = RMSNorm(d, cfg.eps)
        self.norm_k = RMSNorm(d, cfg.eps)

    def heads(self, x: Tensor) -> Tensor:
        return x.unflatten(-1, (self.num_heads, -1))  # (B, L, D) -> (B, L, H, Dh)

    @property
    def compute_dtype(self) -> torch.dtype:
        return self.v.compute_dtype

    def project(self, h: Tensor, need_q: bool = True) -> tuple[Tensor | None, Tensor, Tensor]:
        """The q (None unless need_q), k and v projections of h (B, L, D), each (B, L, D) in the compute dtype."""
        return (self.q(h) if need_q else None), self.k(h), self.v(h)

    def qkv(self, h: Tensor, rope: Tensor | None, need_q: bool = True):
        """q, k, v as (B, H, L, Dh) in the compute dtype; RoPE on q and k when given (None: identity)."""
        dtype = self.compute_dtype
        q, k, v = self.project(h, need_q)
        k = self.heads(self.norm_k(k))
        q = self.heads(self.norm_q(q)) if need_q else None
        v = self.heads(v)
        if rope is not None:
            k = apply_rope(k, rope)
            q = apply_rope(q, rope) if need_q else None
        q = q.to(dtype).transpose(1, 2) if need_q else None
        return q, k.to(dtype).transpose(1, 2), v.transpose(1, 2)

    def out(self, y: Tensor) -> Tensor:
        return self.o(y.transpose(1, 2).flatten(2))  # (B, H, L, Dh) -> (B, L, D)

    def attend(self, q: Tensor | None, k: Tensor, v: Tensor, *, key_ends: tuple[tuple[int, int], ...] | None = None,
               mask: Tensor | None = None, cache: tuple[Tensor, Tensor, int] | None = None) -> Tensor | None:
        """The one self-attention of the model: query rows q (B, H, Lq, Dh) against keys/values (B, H, Lk, Dh).

        Which keys each query row sees, one of:
        - key_ends = ((q_end, k_end), ...), block-causal key ranges: the query rows from the previous q_end up to
          q_end attend keys [0, k_end) (unmasked kernels; the fast form of the action-centered mask);
        - mask (Lq, Lk) bool, True = may attend: the explicit mask tensor (the reference form that proves the mask);
        - neither: every query sees every key (`attend_all`).
        cache = (k_buf, v_buf, start), buffers (B, H, T, Dh): this call's k, v are written at rows [start, start + Lk)
        and the queries attend buffer rows [0, start + Lk) (all cached rows before them, then their own). With
        q None the call only writes the cache and returns None (the prefix's last layer: nothing reads its output).
        """
        if cache is not None:
            k_buf, v_buf, start = cache
            end = start + k.shape[2]
            k_buf[:, :, start:end] = k
            v_buf[:, :, start:end] = v
            if q is None:
                return None
            k, v = k_buf[:, :, :end], v_buf[:, :, :end]
        if key_ends is None and mask is None:
            return self.attend_all(q, k, v)  # (B, H, Lq, Dh)
        if key_ends is None:
            return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, H, Lq, Dh)
        parts, q_start = [], 0
        for q_end, k_end in key_ends:
            parts.append(F.scaled_dot_product_attention(q[:, :, q_start:q_end], k[:, :, :k_end], v[:, :, :k_end]))
            q_start = q_end
        return torch.cat(parts, dim=2)

    def attend_all(self, q: Tensor, k: Tensor, v: Tensor, log_count: Tensor | None = None) -> Tensor:
        """q (B, H, Lq, Dh) attending every key of k, v (B, H, Lk, Dh); with log_count (Lk,) added to the scores
        (`weighted_attention`). The kernels replace this on install (a few float32 query rows on an AVX2 CPU)."""
        if log_count is None:
            return F.scaled_dot_product_attention(q, k, v)  # (B, H, Lq, Dh)
        return weighted_attention(q, k, v, log_count)


class PromptKV(NamedTuple):
    """A prompt's cross-attention keys and values (B, H, Lt, Dh), and where its repeated rows were merged
    (`distinct_rows`) each key's log multiplicity (Lt,) float32, added to its scores; else None."""

    k: Tensor
    v: Tensor
    log_count: Tensor | None = None


def distinct_rows(context: Tensor) -> tuple[Tensor, Tensor | None]:
    """A prompt context (Lt, C) as its distinct rows (U, C), in the order they first occur, and each one's log
    multiplicity (U,) float32; (context, None) where every row is distinct. Keys and values are row-wise functions of
    the context, so a repeated row's are its first occurrence's: attending the U rows with log(count) added to their
    scores (softmax then weighs each as count keys, `PromptKV`) is the attention to all Lt rows. A prompt zero-padded
    to text_len, as Wan pads one, is its tokens and one padding row: a 32-token prompt attends 33 keys instead of
    512. Exact in real arithmetic; in floating point the padding's terms are one product instead of a sum of equal
    terms (within float32 rounding of the unmerged attention)."""
    n = context.shape[0]
    distinct, group, counts = torch.unique(context, dim=0, return_inverse=True, return_counts=True)
    if len(distinct) == n:
        return context, None
    first = torch.full((len(distinct),), n, device=context.device).scatter_reduce(
        0, group, torch.arange(n, device=context.device), "amin")  # (U,) each row's first occurrence
    order = first.argsort()  # the distinct rows in the order they first occur
    return context[first[order]], counts[order].float().log()


def weighted_attention(q: Tensor, k: Tensor, v: Tensor, log_count: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(Dh) + log_count) v: attention to merged prompt keys (`distinct_rows`), q (B, H, Lq, Dh),
    k, v (B, H, Lk, Dh). The scores are float32 (a bf16 bias could not hold log(count): 6.2 for 480 pads, off by up
    to 0.016)."""
    scores = q.float() @ k.float().transpose(-1, -2) * q.shape[-1] ** -0.5 + log_count  # (B, H, Lq, Lk)
    return (scores.softmax(-1) @ v.float()).to(q.dtype)


class CrossAttention(SelfAttention):
    def kv(self, context: Tensor) -> PromptKV:
        """Text keys/values (B, H, L_txt, Dh), each head's rows contiguous: computed once per prompt, then read by
        every query (a 12-query action step streams them from memory, faster head by head than at a stride)."""
        k = self.heads(self.norm_k(self.k(context))).to(self.compute_dtype)
        v = self.heads(self.v(context))
        return PromptKV(k.transpose(1, 2).contiguous(), v.transpose(1, 2).contiguous())

    def forward(self, x: Tensor, kv: PromptKV) -> Tensor:
        q = self.heads(self.norm_q(self.q(x))).to(self.compute_dtype).transpose(1, 2)  # (B, H, L, Dh)
        k, v, log_count = kv
        if k.shape[0] != q.shape[0]:
            k, v = k.expand(q.shape[0], -1, -1, -1), v.expand(q.shape[0], -1, -1, -1)
        return self.out(self.attend_all(q, k, v, log_count))


class Block(nn.Module):
    """One Wan block: modulated self-attn, affine-LN cross-attn (no modulation, no gate), modulated FFN."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        d = cfg.dim
        self.modulation = nn.Parameter(torch.zeros(1, 6, d))
        self.norm1 = LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.self_attn = SelfAttention(cfg)
        self.norm3 = LayerNorm(d, eps=cfg.eps, elementwise_affine=True)
        self.cross_attn = CrossAttention(cfg)
        self.norm2 = LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.ffn = nn.Sequential(Linear(d, cfg.ffn_dim), nn.GELU(approximate="tanh"), Linear(cfg.ffn_dim, d))

    def forward(
        self,
        x: Tensor,
        e0: Tensor,
        rope: Tensor | None,
        text_kv: PromptKV,
        *,
        key_ends: tuple[tuple[int, int], ...] | None = None,
        mask: Tensor | None = None,
        cache: tuple[Tensor, Tensor, int] | None = None,
        kv_only: bool = False,
    ) -> Tensor:
        """x (B, L, D) fp32; e0 (B, L or 1, 6, D) fp32 time projection; key_ends / mask / cache as
        `SelfAttention.attend` takes them. kv_only stops after the cache write (the prefix's last layer) and returns x
        unchanged."""
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (self.modulation + e0).unbind(2)  # (B, L, D)
        h = torch.addcmul(shift_sa, self.norm1(x), 1 + scale_sa)
        q, k, v = self.self_attn.qkv(h, rope, need_q=not kv_only)
        y = self.self_attn.attend(q, k, v, key_ends=key_ends, mask=mask, cache=cache)  # (B, H, L, Dh)
        if y is None:
            return x
        x = torch.addcmul(x, gate_sa, self.self_attn.out(y))
        x = x + self.cross_attn(self.norm3(x), text_kv)
        h = torch.addcmul(shift_ff, self.norm2(x), 1 + scale_ff)
        return torch.addcmul(x, gate_ff, self.ffn(h))  # (B, L, D)


class Head(nn.Module):
    """Modulated non-affine LN + Linear; (shift, scale) = modulation + e, with e the time embedding (not e0)."""

    def __init__(self, dim: int, out_dim: int, eps: float):
        super().__init__()
        self.norm = LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out_dim)
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))

    def forward(self, x: Tensor, e: Tensor) -> Tensor:
        shift, scale = (self.modulation + e.unsqueeze(2)).unbind(2)  # e (B, L|1, D) -> (B, L|1, D) each
        return self.head(torch.addcmul(shift, self.norm(x), 1 + scale).to(self.head.weight.dtype)).float()


class WanDiT(nn.Module):
    """The Wan2.2 DiT. `video_head=False` builds the deployed form without `head.*` (the video output)."""

    def __init__(self, cfg: DiTConfig, video_head: bool = True):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.patch_embedding = nn.Conv3d(cfg.in_dim, d, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.text_embedding = nn.Sequential(Linear(cfg.text_dim, d), nn.GELU(approximate="tanh"), Linear(d, d))
        self.time_embedding = nn.Sequential(Linear(cfg.freq_dim, d), nn.SiLU(), Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), Linear(d, 6 * d))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.num_layers))
        out = math.prod(cfg.patch_size) * cfg.out_dim
        self.head = Head(d, out, cfg.eps) if video_head else None

    # -- embeddings ---------------------------------------------------------------------------------
    def embed_time(self, timesteps: Tensor) -> tuple[Tensor, Tensor]:
        """timesteps (...,) on the 0..1000 scale -> e (..., D), e0 (..., 6, D), both fp32."""
        e = self.time_embedding(sinusoidal_embedding(timesteps, self.cfg.freq_dim)).float()
        e0 = self.time_projection(e).float().unflatten(-1, (6, -1))
        return e, e0

    def embed_text(self, context: Tensor, pad: bool = True) -> Tensor:
        """context (B, L_txt <= text_len, text_dim), zero-padded to text_len rows before embedding (as official;
        pad=False: a prompt's distinct rows, `distinct_rows`, embedded as they are)."""
        b, n, _ = context.shape
        require(n <= self.cfg.text_len, f"text context has {n} rows, the model takes at most {self.cfg.text_len}")
        if pad:
            context = F.pad(context, (0, 0, 0, self.cfg.text_len - n))
        return self.text_embedding(context).float()  # (B, text_len, D)

    def text_kv(self, context: Tensor, log_count: Tensor | None = None) -> list[PromptKV]:
        """Per-layer cross-attention K/V for a text context (B, Lt, text_dim); computed once per prompt. log_count:
        the rows' log multiplicities where they are a prompt's distinct rows (`distinct_rows`)."""
        ctx = self.embed_text(context, pad=log_count is None)
        return [block.cross_attn.kv(ctx)._replace(log_count=log_count) for block in self.blocks]

    def patchify(self, latents: Tensor) -> tuple[Tensor, tuple[int, int, int]]:
        """latents (B, C, F, H, W) -> tokens (B, L, D) fp32 and the token grid (F, Hp, Wp)."""
        x = self.patch_embedding(latents.to(self.patch_embedding.weight.dtype))  # (B, D, F, Hp, Wp)
        grid = tuple(x.shape[2:])
        return x.flatten(2).transpose(1, 2).float(), grid

    def unpatchify(self, out: Tensor, grid: tuple[int, int, int]) -> Tensor:
        """out (B, L, pt*ph*pw*C), c fastest -> velocity (B, C, F*pt, Hp*ph, Wp*pw) fp32."""
        b = out.shape[0]
        (pt, ph, pw), (f, h, w) = self.cfg.patch_size, grid
        u = out.view(b, f, h, w, pt, ph, pw, -1)
        u = u.permute(0, 7, 1, 4, 2, 5, 3, 6)  # (B, C, F, pt, Hp, ph, Wp, pw)
        return u.reshape(b, -1, f * pt, h * ph, w * pw).float()

    # -- the plain Wan2.2 video forward ---------------------------------------------------------------
    def forward_video(self, latents: Tensor, timesteps: Tensor, context: Tensor) -> Tensor:
        """Velocity for video latents (B, C, F, H, W); timesteps (B,) or per-token (B, L), 0..1000 scale;
        context (B, L_txt, text_dim). Numerically the official Wan2.2 forward."""
        require(self.head is not None, "this model was built without the video head")
        x, grid = self.patchify(latents)
        b, n, _ = x.shape
        timesteps = timesteps.to(x.device)
        if timesteps.ndim == 1:
            timesteps = timesteps[:, None].expand(b, n)
        require(timesteps.shape == (b, n), f"per-token timesteps must be (B, L) = {(b, n)}")
        # The time MLP is row-wise: run it once per distinct timestep value and gather.
        values, inverse = torch.unique(timesteps, return_inverse=True)
        e, e0 = self.embed_time(values)
        e, e0 = e[inverse], e0[inverse]  # (B, L, D), (B, L, 6, D)
        kv = self.text_kv(context)
        rope = rope_tables(self.cfg, grid_positions(*grid)).to(x.device)
        for block, block_kv in zip(self.blocks, kv):
            x = block(x, e0, rope, block_kv)
        return self.unpatchify(self.head(x, e), grid)
