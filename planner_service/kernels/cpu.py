"""The ctypes calls of the hand-written float32 kernels (`cpu_kernels.c`, built by `build`), with the layouts each
takes: a few rows against a large weight (`linear`), a few query rows against the prefix cache or the prompt
(`attention`), a whole transformer block of an action step in one call (`block_step`: those GEMMs and attentions
with the norms, modulation, gates, cache writes and GELU between them, its GEMM weights float32 or, held in bf16 for a
float32 model, bf16: half the bytes, the same bits), and the VAE encoder's RMS_norm + SiLU over channels-last pixel
rows in one pass (`rms_norm_rows`).

Why: at an action step's 12 rows, oneDNN's and MKL's float32 GEMMs reach ~45% of a 2-core AVX2 CPU's peak, so a
step ran at 2.6x its weight-read floor; the kernel runs the same GEMMs 1.3-2x faster, and the attention 1.3-1.45x
faster than torch's flash kernel (benchmarks/experiments/gemm_small_m.py; the step A/B in benchmarks/core.py
--fusion-ab). Run op by op from Python, a block's ~30 small ops and ~10 kernel calls on 12 rows then cost about as
much as its arithmetic at the demo's widths and a fifth of a step at the small preset's; `block_step` runs them in C.

Each call needs `build.available()`; none has a backward (the selection in `linear`, `attention`, `block`, `vae`
keeps gradients on torch's ops)."""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor

from planner_service.kernels.build import library

def linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """x @ weight.T + bias for float32 CPU tensors (x: (..., K), weight: (N, K) float32, or bf16 computed as its
    exact float32 widening: the same bits) with the kernel; `build.available()` must hold. No autograd."""
    n, k = weight.shape
    rows = x.reshape(-1, k)
    if rows.stride(-1) != 1:
        rows = rows.contiguous()
    w, b = weight.contiguous(), None if bias is None else bias.contiguous()  # (no copy when they already are)
    y = torch.empty(rows.shape[0], n, dtype=torch.float32)  # (M, N)
    gemm = library().cpu_gemm_small_m_bf16 if w.dtype == torch.bfloat16 else library().cpu_gemm_small_m
    gemm(rows.data_ptr(), rows.stride(0), w.data_ptr(), None if b is None else b.data_ptr(), y.data_ptr(),
         rows.shape[0], n, k, torch.get_num_threads())
    return y.view(*x.shape[:-1], n)


def attention(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(D) + bias) v, every key visible, for float32 CPU tensors q (B, H, M, D), k and v
    (B, H, L, D) with contiguous rows and D % 32 == 0, and bias None or (L,) float32 contiguous, added to every
    row's scores (`attention_fits`); `build.available()` must hold. Returns (B, H, M, D) as a view of a (B, M, H, D)
    buffer, so that the output projection's transpose(1, 2).flatten(2) copies nothing."""
    b, h, m, d = q.shape
    out = torch.empty(b, m, h, d, dtype=torch.float32).transpose(1, 2)  # (B, H, M, D)
    strides = lambda t: t.stride()[:3]  # noqa: E731
    rc = library().cpu_attention_few_queries(q.data_ptr(), *strides(q), k.data_ptr(), *strides(k), v.data_ptr(),
                                             *strides(v), out.data_ptr(), *strides(out),
                                             None if bias is None else bias.data_ptr(), b, h, m, k.shape[2], d,
                                             d ** -0.5, torch.get_num_threads())
    if rc != 0:
        raise MemoryError(f"cpu_attention_few_queries: no memory for {b * h} x {m} x {k.shape[2]} scores")
    return out


def attention_fits(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> bool:
    """The layouts `attention` takes: float32 CPU, rows contiguous, the channels a multiple of 32, keys present, a
    bias (where given) one contiguous float32 per key."""
    return (all(t.device.type == "cpu" and t.dtype == torch.float32 and t.dim() == 4 and t.stride(-1) == 1
                for t in (q, k, v))
            and q.shape[-1] % 32 == 0 and k.shape[2] > 0 and k.shape == v.shape
            and k.shape[-1] == q.shape[-1] and k.shape[:2] == q.shape[:2]
            and (bias is None or bias_fits(bias, k.shape[2])))


def bias_fits(bias: Tensor, keys: int) -> bool:
    return bias.shape == (keys,) and bias.dtype == torch.float32 and bias.is_cpu and bias.is_contiguous()


def block_step(tensors: tuple[Tensor, ...], heads: int, eps: float, x: Tensor, e0: Tensor, k_buf: Tensor,
               v_buf: Tensor, start: int, text_k: Tensor, text_v: Tensor, text_bias: Tensor | None) -> Tensor:
    """One transformer block of an action step in one call, `dit.Block.forward` with a cache: x (B, M, D) ->
    (B, M, D) float32. tensors: the block's, in `block.block_tensors`' order; e0 (B|1, 1, 6, D) the time
    projection; k_buf, v_buf (B, H, T, Dh) this layer's cache, whose rows [start, start + M) take the rows' keys and
    values; text_k, text_v (B|1, H, Lt, Dh) the prompt's, text_bias their (Lt,) score biases or None
    (`dit.PromptKV`). `block_fits` and `build.available()` must hold. No autograd."""
    b, m, d = x.shape
    out = x.clone(memory_format=torch.contiguous_format)  # (B, M, D), updated in place by the kernel
    ptrs = (ctypes.c_void_p * len(tensors))(*(t.data_ptr() for t in tensors))
    batch_stride = lambda t: t.stride(0) if t.shape[0] > 1 else 0  # noqa: E731  (0: one for every batch row)
    caches = [a for t in (k_buf, v_buf) for a in (t.data_ptr(), *t.stride()[:3])]
    prompt = [a for t in (text_k, text_v) for a in (t.data_ptr(), batch_stride(t), t.stride(1), t.stride(2))]
    bf16 = int(tensors[BLOCK_WEIGHTS[0]].dtype == torch.bfloat16)  # held bf16 GEMM weights (`linear.hold_bf16`)
    rc = library().cpu_block_step(ptrs, bf16, d, tensors[BLOCK_FFN_W1].shape[0], heads, eps, out.data_ptr(), b, m,
                                  e0.data_ptr(), batch_stride(e0), *caches, start, *prompt,
                                  None if text_bias is None else text_bias.data_ptr(), text_k.shape[2],
                                  torch.get_num_threads())
    if rc != 0:
        raise MemoryError(f"cpu_block_step: no memory for the scratch of {b * m} rows")
    return out


BLOCK_FFN_W1 = 18  # the FFN's first weight in `block.block_tensors` (cpu_kernels.c's FFN_W1)
BLOCK_WEIGHTS = (1, 3, 5, 7, 13, 15, 18, 20)  # its GEMM weights: all float32, or all bf16


def block_fits(tensors: tuple[Tensor, ...], heads: int, x: Tensor, e0: Tensor, k_buf: Tensor, v_buf: Tensor,
               start: int, text_k: Tensor, text_v: Tensor, text_bias: Tensor | None) -> bool:
    """The layouts `block_step` takes: float32 CPU throughout, dense contiguous block tensors, head channels a
    multiple of 32, e0 one (6, D) matrix per batch row, the cache and prompt with contiguous rows and the cache
    room for the rows after start."""
    if x.dim() != 3 or x.dtype != torch.float32 or not x.is_cpu:
        return False
    b, m, d = x.shape
    dh = d // heads
    rows_ok = lambda t, n: (t.dim() == 4 and t.dtype == torch.float32 and t.is_cpu  # noqa: E731
                            and t.shape[0] in (1, n) and t.shape[1] == heads and t.shape[3] == dh
                            and t.stride(-1) == 1)
    return (d % heads == 0 and dh % 32 == 0
            and e0.shape == (e0.shape[0], 1, 6, d) and e0.shape[0] in (1, b) and e0.stride(3) == 1
            and e0.stride(2) == d and e0.dtype == torch.float32
            and rows_ok(k_buf, b) and rows_ok(v_buf, b) and k_buf.shape[0] == v_buf.shape[0] == b
            and k_buf.shape[2] == v_buf.shape[2] >= start + m
            and rows_ok(text_k, b) and rows_ok(text_v, b) and text_k.shape[:3] == text_v.shape[:3]
            and text_k.shape[2] > 0 and (text_bias is None or bias_fits(text_bias, text_k.shape[2]))
            and len({tensors[i].dtype for i in BLOCK_WEIGHTS}) == 1
            and all(t.dtype in ((torch.float32, torch.bfloat16) if i in BLOCK_WEIGHTS else (torch.float32,))
                    and t.is_cpu and not t.is_mkldnn and t.is_contiguous() for i, t in enumerate(tensors)))


def rms_norm_rows(x: Tensor, y: Tensor, g: Tensor, silu: bool) -> None:
    """y = x / max(||x||, 1e-12) * g (then SiLU where silu) over the rows of x (R, C) into y (R, C): the VAE's RMS_norm
    on channels-last float32 pixel rows, one pass. Both contiguous float32 CPU, C % 8 == 0, g (C,) contiguous
    (`rms_norm_fits`); `build.available()` must hold. No autograd."""
    library().cpu_rms_norm_rows(x.data_ptr(), y.data_ptr(), x.shape[0], x.shape[1], g.data_ptr(), int(silu),
                                torch.get_num_threads())


def rms_norm_fits(x: Tensor, y: Tensor, g: Tensor) -> bool:
    return (all(t.dtype == torch.float32 and t.is_cpu and t.is_contiguous() for t in (x, y, g))
            and x.dim() == 2 and x.shape == y.shape and x.shape[1] % 8 == 0 and g.numel() == x.shape[1])
