"""Wan2.2 diffusion transformer (the TI2V-5B `WanModel`), with the official state-dict key names.

What it is: patch embedding, text and time embeddings, `num_layers` blocks of modulated self-attention (q/k
RMSNorm across all heads, interleaved-pair 3D RoPE), affine-LN cross-attention to a `text_len`-row text
context, modulated GELU FFN, and the modulated video head. `WanDiT.forward_video` is the plain Wan2.2 forward
on video latents (it is also SV-WAM's future-video branch); the block and embedding pieces are public so the
SV-WAM action path (`sv_wam.py`) can run masked, prefix-cached and action-only variants on the same weights.

What it does not know: SV-WAM tokens, masks or caches beyond "write this call's K/V into a buffer". All
self-attention goes through the one `attention` function (key ranges, an explicit mask, or none; optional
cache buffers).

Conventions:
- timesteps are on Wan's 0..1000 scale (flow time t maps to 1000 t); the sinusoid takes the raw value.
- the residual stream, time embeddings, modulation, every LayerNorm and the head run in float32, as the
  official model does; the big Linear layers run in their weight dtype (bf16 for deployment). There is no
  autocast: each matmul casts its input to its weight's dtype.
- tokens are (f, h, w) row-major over the patchified grid; shapes use B batch, L tokens, D dim, H heads,
  Dh head_dim.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from planner_service.config import DiTConfig, require
from planner_service.model import cpu_kernels


# The row count oneDNN's weight layout is chosen for: an action step's 12 rows (the prefix's 1180 rows run as
# fast on it; benchmarks/core.py --fusion-ab measures both).
PACK_ROWS = 12


@functools.cache
def onednn_bf16() -> bool:
    """Whether oneDNN runs bf16 GEMMs natively on this CPU (AVX512-BF16/AMX, or AVX-NE-CONVERT): its blocked
    weight layout and GEMM post-ops need it. On a CPU without it (an AVX2-only one) torch's dense bf16 matmul
    still runs, so the packed and fused forms are simply not used there."""
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def held(layer: nn.Linear) -> bool:
    """Whether a Linear's bf16 weight belongs to a float32 model (`WanDiT.hold_bf16`): it computes in float32."""
    return layer.__dict__.get("held_bf16", False)


def compute_dtype(layer: nn.Linear) -> torch.dtype:
    return torch.float32 if held(layer) else layer.weight.dtype


def linear(layer: nn.Linear, x: Tensor) -> Tensor:
    """Run a Linear in its compute dtype (bf16 weights get bf16 inputs; fp32 weights fp32 inputs; a held bf16
    weight, `held`, float32 inputs); a packed weight (`pack_linear`) runs as oneDNN's GEMM on its blocked layout; a
    few float32 rows on an AVX2 CPU (the action steps) as the hand-written kernel of `cpu_kernels`
    (`small_m_kernel`, on a held weight straight from bf16), elsewhere against a large float32 weight on CPU as
    oneDNN's GEMM on the plain weight (`small_m_onednn`); a held weight otherwise widened for the call."""
    w = layer.weight
    if held(layer):
        x = x.float()
        if small_m_kernel(w, x, held=True):
            return cpu_kernels.linear(x, w, layer.bias)
        w = w.float()  # (N, K): the prefix's rows amortize the pass (~2% of a 5B-width FFN GEMM)
        if small_m_onednn(w, x):
            return torch.ops.mkldnn._linear_pointwise(x, w, layer.bias, "none", [], "")
        return F.linear(x, w, layer.bias)
    if small_m_kernel(w, x):
        return cpu_kernels.linear(x, w, layer.bias)
    if w.is_mkldnn or small_m_onednn(w, x):
        return torch.ops.mkldnn._linear_pointwise(x.to(w.dtype), w, layer.bias, "none", [], "")
    return layer(x.to(w.dtype))


# On a 2-core AVX2 AMD CPU, torch's float32 GEMM (MKL) with 12-48 rows reads a weight of 4 MB or more at 4-8 GB/s;
# oneDNN's, on the same dense weight (no packing, no extra memory), runs 1.4-2.4x faster there. Below 4 MB and at
# prefix sizes (1180 rows: 0.92-1.03x) the two are even, so those stay on F.linear. SMALL_M_ONEDNN: a switch for
# benchmarks/core.py's A/B.
SMALL_M_ROWS = 64
SMALL_M_WEIGHT = 1 << 20  # elements
SMALL_M_ONEDNN = torch.backends.mkldnn.is_available()
# The hand-written kernel against oneDNN's, same AVX2 CPU (benchmarks/gemm_small_m.py, the 5B and small widths):
# 1.5-1.9x at 12 rows, 1.24-1.6x at 24, 1.05-1.36x at 48, 0.96x at 64 (its time grows with the rows, oneDNN's less).
KERNEL_ROWS = 48


def _inference_fp32_cpu(w: Tensor, x: Tensor, held: bool = False) -> bool:
    """CPU float32 inference on w (or on held bf16 w: `held`), no gradients, not compiling."""
    return (w.device.type == "cpu" and w.dtype == (torch.bfloat16 if held else torch.float32)
            and x.dtype == torch.float32
            and not (torch.is_grad_enabled() and (w.requires_grad or x.requires_grad))
            and not torch.compiler.is_compiling())


def small_m_kernel(w: Tensor, x: Tensor, held: bool = False) -> bool:
    """Whether `linear` runs x @ w.T with `cpu_kernels`'s kernel: CPU float32 inference (it has no backward) on a
    float32 weight (or a held bf16 one: `held`), at most KERNEL_ROWS rows, a dense weight, and the kernel built for
    this CPU (`cpu_kernels.available`)."""
    return (x.numel() <= KERNEL_ROWS * x.shape[-1] and not w.is_mkldnn and _inference_fp32_cpu(w, x, held)
            and cpu_kernels.available())


def few_query_kernel(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> bool:
    """Whether `attention` (`weighted_attention` with bias) runs on `cpu_kernels`' kernel: at most KERNEL_ROWS float32
    query rows on CPU (an action step's), no mask, no gradients, layouts it takes, and the kernel built for this
    CPU."""
    return (q.shape[2] <= KERNEL_ROWS and cpu_kernels.attention_fits(q, k, v, bias)
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v)))
            and not torch.compiler.is_compiling() and cpu_kernels.available())


# A switch for benchmarks/core.py's A/B: False runs an action step's blocks op by op (still on the kernels above).
BLOCK_KERNEL = True


def block_kernel(block: "Block", x: Tensor, e0: Tensor, cache: tuple[Tensor, Tensor, int],
                 text_kv: PromptKV) -> tuple[Tensor, ...] | None:
    """The block's tensors where `Block.forward` runs as one call of `cpu_kernels.block_step` (at most KERNEL_ROWS
    float32 rows of an action step against the cache on CPU, no gradients, the layouts it takes, the kernels built
    for this CPU); else None."""
    w = block.ffn[0].weight
    if not (BLOCK_KERNEL and x.dim() == 3 and x.shape[0] * x.shape[1] <= KERNEL_ROWS and not w.is_mkldnn
            and _inference_fp32_cpu(w, x, held(block.ffn[0])) and cpu_kernels.available()):
        return None
    tensors = block.kernel_tensors()
    fits = cpu_kernels.block_fits(tensors, block.self_attn.num_heads, x, e0, *cache, *text_kv)
    return tensors if fits else None


def small_m_onednn(w: Tensor, x: Tensor) -> bool:
    """Whether `linear` runs x @ w.T with oneDNN on the dense weight: CPU float32 inference (the kernel has no
    backward), at most SMALL_M_ROWS rows against a weight of at least SMALL_M_WEIGHT elements."""
    return (SMALL_M_ONEDNN and w.numel() >= SMALL_M_WEIGHT and x.numel() <= SMALL_M_ROWS * x.shape[-1]
            and _inference_fp32_cpu(w, x))


def linear_gelu(layer: nn.Linear, x: Tensor, fused: bool = False) -> Tensor:
    """GELU(tanh)(layer(x)) in the weight dtype. fused: on CPU with bf16 weights, one oneDNN GEMM that applies the
    GELU to its float32 accumulator (one rounding to bf16 instead of two, no second pass over the (L, ffn_dim)
    activation) where oneDNN has native bf16 (`onednn_bf16`); on CPU with float32 weights, the GEMM and then the
    GELU's sigmoid form in place (`gelu_tanh_`); elsewhere the same two ops as unfused."""
    w, dtype = layer.weight, compute_dtype(layer)
    if fused and w.device.type == "cpu" and dtype == torch.bfloat16 and onednn_bf16():
        return torch.ops.mkldnn._linear_pointwise(x.to(w.dtype), w, layer.bias, "gelu", [], "tanh")
    if fused and w.device.type == "cpu" and dtype == torch.float32:
        return gelu_tanh_(linear(layer, x))
    return F.gelu(linear(layer, x), approximate="tanh")


GELU_K = 2 * math.sqrt(2 / math.pi)
GELU_BLOCK = 1 << 19  # elements (2 MiB float32) per block: the form's five passes stay in cache


def gelu_tanh_(h: Tensor) -> Tensor:
    """GELU(tanh) of h in place (no autograd), as h * sigmoid(2u), u = sqrt(2/pi) (h + 0.044715 h^3): the same
    function, since 0.5 (1 + tanh u) = sigmoid(2u), and torch's float32 tanh on CPU is several times slower than its
    sigmoid. Over blocks of rows, so that the five passes do not each go through memory (2-core AVX2 CPU, 1180 rows
    of 1024 / 4096 / 14336: F.gelu 2.2 / 9.0 / 31 ms, this 1.2 / 4.5 / 18 ms)."""
    if not h.is_contiguous():
        h = h.contiguous()
    rows = h.view(-1, h.shape[-1])
    step = max(1, GELU_BLOCK // h.shape[-1])
    tmp = torch.empty((min(step, rows.shape[0]), h.shape[-1]), dtype=h.dtype, device=h.device)
    for i in range(0, rows.shape[0], step):
        hb = rows[i:i + step]
        s = torch.mul(hb, hb, out=tmp[:hb.shape[0]])
        s.mul_(0.044715 * GELU_K).add_(GELU_K).mul_(hb)
        hb.mul_(s.sigmoid_())
    return h


def can_pack(weight: Tensor) -> bool:
    """Whether `pack_linear` applies: a bf16 weight on a CPU where oneDNN has native bf16 (`onednn_bf16`)."""
    return weight.device.type == "cpu" and weight.dtype == torch.bfloat16 and onednn_bf16()


@torch.no_grad()
def pack_linear(layer: nn.Linear, on: bool = True) -> None:
    """Hold a Linear's bf16 CPU weight in oneDNN's blocked layout, reordered once here instead of inside every
    GEMM call (at 12 rows that reorder costs as much as the product): bitwise the same outputs, in place of the
    dense weight (no second copy). The parameter keeps its name, shape and dtype; `.to_dense()` gives the plain
    matrix back, as `on=False` does. Only `linear`/`linear_gelu` can run a packed layer (not `layer(x)`)."""
    w = layer.weight
    if on and not w.is_mkldnn and can_pack(w) and not held(layer):
        layer.weight = nn.Parameter(torch.ops.mkldnn._reorder_linear_weight(w.detach(), PACK_ROWS),
                                    requires_grad=False)
    elif not on and w.is_mkldnn:
        layer.weight = nn.Parameter(w.to_dense(), requires_grad=False)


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
    def __init__(self, cfg: DiTConfig):
        super().__init__()
        d = cfg.dim
        self.num_heads = cfg.num_heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.norm_q = RMSNorm(d, cfg.eps)
        self.norm_k = RMSNorm(d, cfg.eps)
        # With `fuse_qkv`, one (3D, D) matrix whose row blocks are q, k, v (non-persistent: never saved).
        self.register_buffer("qkv_weight", None, persistent=False)
        self.register_buffer("qkv_bias", None, persistent=False)

    def fuse_qkv(self, on: bool = True) -> None:
        """Run q, k and v as one (3D, D) GEMM: the three weights (biases) are copied once into one matrix and
        become views of its row blocks, so memory is unchanged and the state dict keeps the official keys and
        shapes (a state dict of a fused model shares storage between them: clone before saving). A later
        `load_state_dict` (no assign) writes through the views. `on=False` gives each its own storage back."""
        lin = (self.q, self.k, self.v)
        for m in lin:
            pack_linear(m, False)  # the fused matrix is dense (`WanDiT.pack_weights`)
        if on and held(self.v):  # a float32 model's bf16 weights run one by one (`linear`)
            return
        if not on:
            for m in lin:
                m.weight.data, m.bias.data = m.weight.data.clone(), m.bias.data.clone()
            self.qkv_weight = self.qkv_bias = None
            return
        self.qkv_weight = torch.cat([m.weight.data for m in lin])  # (3D, D)
        self.qkv_bias = torch.cat([m.bias.data for m in lin])  # (3D,)
        for m, w, b in zip(lin, self.qkv_weight.chunk(3), self.qkv_bias.chunk(3)):
            m.weight.data, m.bias.data = w, b

    def heads(self, x: Tensor) -> Tensor:
        return x.unflatten(-1, (self.num_heads, -1))  # (B, L, D) -> (B, L, H, Dh)

    @property
    def compute_dtype(self) -> torch.dtype:
        return compute_dtype(self.v)

    def qkv(self, h: Tensor, rope: Tensor | None, need_q: bool = True):
        """q, k, v as (B, H, L, Dh) in the compute dtype; RoPE on q and k when given (None: identity)."""
        dtype = self.compute_dtype
        if self.qkv_weight is not None and need_q:
            q, k, v = F.linear(h.to(dtype), self.qkv_weight, self.qkv_bias).chunk(3, dim=-1)  # (B, L, D) each
            q, k, v = self.heads(self.norm_q(q)), self.heads(self.norm_k(k)), self.heads(v)
        else:
            k = self.heads(self.norm_k(linear(self.k, h)))
            q = self.heads(self.norm_q(linear(self.q, h))) if need_q else None
            v = self.heads(linear(self.v, h))
        if rope is not None:
            k = apply_rope(k, rope)
            q = apply_rope(q, rope) if need_q else None
        q = q.to(dtype).transpose(1, 2) if need_q else None
        return q, k.to(dtype).transpose(1, 2), v.transpose(1, 2)

    def out(self, y: Tensor) -> Tensor:
        return linear(self.o, y.transpose(1, 2).flatten(2))  # (B, H, L, Dh) -> (B, L, D)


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
    k, v (B, H, Lk, Dh). Few float32 queries on an AVX2 CPU run on the kernel; else the scores are float32 (a bf16
    bias could not hold log(count): 6.2 for 480 pads, off by up to 0.016)."""
    if few_query_kernel(q, k, v, log_count):
        return cpu_kernels.attention(q, k, v, log_count)  # (B, H, Lq, Dh)
    scores = q.float() @ k.float().transpose(-1, -2) * q.shape[-1] ** -0.5 + log_count  # (B, H, Lq, Lk)
    return (scores.softmax(-1) @ v.float()).to(q.dtype)


class CrossAttention(SelfAttention):
    def kv(self, context: Tensor) -> PromptKV:
        """Text keys/values (B, H, L_txt, Dh), each head's rows contiguous: computed once per prompt, then read by
        every query (a 12-query action step streams them from memory, faster head by head than at a stride)."""
        k = self.heads(self.norm_k(linear(self.k, context))).to(self.compute_dtype)
        v = self.heads(linear(self.v, context))
        return PromptKV(k.transpose(1, 2).contiguous(), v.transpose(1, 2).contiguous())

    def forward(self, x: Tensor, kv: PromptKV) -> Tensor:
        q = self.heads(self.norm_q(linear(self.q, x))).to(self.compute_dtype).transpose(1, 2)
        k, v, log_count = kv
        if k.shape[0] != q.shape[0]:
            k, v = k.expand(q.shape[0], -1, -1, -1), v.expand(q.shape[0], -1, -1, -1)
        if log_count is not None:
            return self.out(weighted_attention(q, k, v, log_count))
        return self.out(attention(q, k, v))


def attention(q: Tensor | None, k: Tensor, v: Tensor, *, key_ends: tuple[tuple[int, int], ...] | None = None,
              mask: Tensor | None = None, cache: tuple[Tensor, Tensor, int] | None = None) -> Tensor | None:
    """The one self-attention of the model: query rows q (B, H, Lq, Dh) against keys/values (B, H, Lk, Dh).

    Which keys each query row sees, one of:
    - key_ends = ((q_end, k_end), ...), block-causal key ranges: the query rows from the previous q_end up to
      q_end attend keys [0, k_end) (unmasked kernels; the fast form of the action-centered mask);
    - mask (Lq, Lk) bool, True = may attend: the explicit mask tensor (the reference form that proves the mask);
    - neither: every query sees every key.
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
    if key_ends is None and mask is None and few_query_kernel(q, k, v):
        return cpu_kernels.attention(q, k, v)  # (B, H, Lq, Dh)
    if key_ends is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, H, Lq, Dh)
    parts, q_start = [], 0
    for q_end, k_end in key_ends:
        parts.append(F.scaled_dot_product_attention(q[:, :, q_start:q_end], k[:, :, :k_end], v[:, :, :k_end]))
        q_start = q_end
    return torch.cat(parts, dim=2)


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
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(cfg.ffn_dim, d))
        self.fused_gelu = False  # `WanDiT.fuse_gelu`: the FFN's GELU inside its first GEMM (see `linear_gelu`)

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
        """x (B, L, D) fp32; e0 (B, L or 1, 6, D) fp32 time projection; key_ends / mask / cache as `attention`
        takes them. kv_only stops after the cache write (the prefix's last layer) and returns x unchanged. An action
        step's block on an AVX2 CPU runs as one call of `cpu_kernels.block_step` (`block_kernel`)."""
        if (cache is not None and rope is None and key_ends is None and mask is None and not kv_only
                and (tensors := block_kernel(self, x, e0, cache, text_kv)) is not None):
            return cpu_kernels.block_step(tensors, self.self_attn.num_heads, self.norm1.eps, x, e0, *cache, *text_kv)
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (self.modulation + e0).unbind(2)  # (B, L, D)
        h = torch.addcmul(shift_sa, self.norm1(x), 1 + scale_sa)
        q, k, v = self.self_attn.qkv(h, rope, need_q=not kv_only)
        y = attention(q, k, v, key_ends=key_ends, mask=mask, cache=cache)  # (B, H, L, Dh)
        if y is None:
            return x
        x = torch.addcmul(x, gate_sa, self.self_attn.out(y))
        x = x + self.cross_attn(self.norm3(x), text_kv)
        h = torch.addcmul(shift_ff, self.norm2(x), 1 + scale_ff)
        return torch.addcmul(x, gate_ff, linear(self.ffn[2], linear_gelu(self.ffn[0], h, self.fused_gelu)))

    def step_layers(self) -> tuple[nn.Linear, ...]:
        """The Linears an action step's block multiplies its rows by (the prompt's K/V are cached), in
        `cpu_kernels.block_step`'s order."""
        sa, ca = self.self_attn, self.cross_attn
        return sa.q, sa.k, sa.v, sa.o, ca.q, ca.o, self.ffn[0], self.ffn[2]

    def linears(self) -> tuple[nn.Linear, ...]:
        """Every Linear of the block: the step's (`step_layers`) and the prompt's K/V projections."""
        return (*self.step_layers(), self.cross_attn.k, self.cross_attn.v)

    def kernel_tensors(self) -> tuple[Tensor, ...]:
        """The tensors `cpu_kernels.block_step` reads, in its order (the enum in cpu_kernels.c); the GEMM weights
        float32, or bf16 where they are held (`WanDiT.hold_bf16`)."""
        sa, ca, ffn = self.self_attn, self.cross_attn, self.ffn
        wq, wk, wv, wo, cq, co, w1, w2 = (m.weight for m in self.step_layers())
        return (self.modulation, wq, sa.q.bias, wk, sa.k.bias, wv, sa.v.bias,
                wo, sa.o.bias, sa.norm_q.weight, sa.norm_k.weight, self.norm3.weight, self.norm3.bias,
                cq, ca.q.bias, co, ca.o.bias, ca.norm_q.weight,
                w1, ffn[0].bias, w2, ffn[2].bias)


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
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, d), nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.num_layers))
        out = math.prod(cfg.patch_size) * cfg.out_dim
        self.head = Head(d, out, cfg.eps) if video_head else None

    # -- embeddings ---------------------------------------------------------------------------------
    def embed_time(self, timesteps: Tensor) -> tuple[Tensor, Tensor]:
        """timesteps (...,) on the 0..1000 scale -> e (..., D), e0 (..., 6, D), both fp32."""
        te = self.time_embedding
        e = linear(te[2], te[1](linear(te[0], sinusoidal_embedding(timesteps, self.cfg.freq_dim)))).float()
        e0 = linear(self.time_projection[1], F.silu(e)).float().unflatten(-1, (6, -1))
        return e, e0

    def embed_text(self, context: Tensor, pad: bool = True) -> Tensor:
        """context (B, L_txt <= text_len, text_dim), zero-padded to text_len rows before embedding (as official;
        pad=False: a prompt's distinct rows, `distinct_rows`, embedded as they are)."""
        b, n, _ = context.shape
        require(n <= self.cfg.text_len, f"text context has {n} rows, the model takes at most {self.cfg.text_len}")
        if pad:
            context = F.pad(context, (0, 0, 0, self.cfg.text_len - n))
        te = self.text_embedding
        return linear(te[2], te[1](linear(te[0], context))).float()  # (B, text_len, D)

    def fuse_qkv(self, on: bool = True) -> None:
        """Every block's self-attention q, k, v as one GEMM (`SelfAttention.fuse_qkv`); for serving."""
        for block in self.blocks:
            block.self_attn.fuse_qkv(on)

    def fuse_gelu(self, on: bool = True) -> None:
        """Every block's FFN GELU inside its first GEMM where the backend can (`linear_gelu`); for serving."""
        for block in self.blocks:
            block.fused_gelu = on

    def pack_weights(self, on: bool = True) -> None:
        """Every block Linear's bf16 weight in oneDNN's layout (`pack_linear`), for serving on CPU; the fused
        q/k/v matrix stays dense (its three parameters are views of it, and packing it would need a second copy)."""
        for block in self.blocks:
            attn = block.self_attn
            layers = [attn.o, block.cross_attn.q, block.cross_attn.k, block.cross_attn.v, block.cross_attn.o,
                      block.ffn[0], block.ffn[2]]
            if attn.qkv_weight is None:
                layers += [attn.q, attn.k, attn.v]
            for layer in layers:
                pack_linear(layer, on)

    @torch.no_grad()
    def hold_bf16(self, on: bool = True) -> int:
        """Hold every block Linear's weight in bf16 while the model computes in float32: a bf16 checkpoint served
        in float32 on a CPU without native bf16 (`planner.serving_dtype`). Widening is exact, so the outputs are the
        float32 model's, bitwise: the action steps' kernels widen a tile's block at a time in L1 (half the bytes a
        step streams), the prefix widens each weight for its GEMM (`linear`). The block weights take half their
        float32 memory.

        Only where the kernels run (`cpu_kernels.available`: elsewhere every step would widen every weight) and
        every such weight is bf16 already (a loader that kept them for float32, `sv_wam.held_key`) or float32 holding
        bf16 values.
        Returns the held bytes (0 where it does not apply); `on=False` widens them back to float32."""
        layers = [layer for block in self.blocks for layer in block.linears()]
        if not on:
            for layer in layers:
                if held(layer):
                    layer.weight = nn.Parameter(layer.weight.float(), requires_grad=False)
                    layer.held_bf16 = False
            return 0
        bf16 = lambda w: (w.dtype == torch.bfloat16  # noqa: E731
                          or w.dtype == torch.float32 and torch.equal(w.bfloat16().float(), w))
        if not (layers and cpu_kernels.available()
                and all(m.weight.is_cpu and not m.weight.is_mkldnn and bf16(m.weight) for m in layers)
                and all(m.bias is None or m.bias.dtype == torch.float32 for m in layers)):
            return 0
        for layer in layers:
            if layer.weight.dtype != torch.bfloat16:
                layer.weight = nn.Parameter(layer.weight.bfloat16(), requires_grad=False)
            layer.held_bf16 = True
        return sum(m.weight.numel() * 2 for m in layers)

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
