"""The DiT's attention forms: a few float32 query rows on the hand-written kernel, and q, k, v as one GEMM.

`KernelSelfAttention` / `KernelCrossAttention` are the `dit` attentions that `install` swaps in: `attend_all` (every
key visible, the action steps' self-attention to the cache and every cross-attention) runs on `cpu.attention` where
`few_query_kernel` holds, else the plain form; with `fuse_qkv` the self-attention's q, k and v run as one (3D, D)
GEMM whose row blocks are the three weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from planner_service.kernels import build, cpu
from planner_service.kernels.linear import KERNEL_ROWS, pack_linear
from planner_service.model import dit


def few_query_kernel(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> bool:
    """Whether an attention to every key runs on `cpu.attention`: at most KERNEL_ROWS float32 query rows on CPU (an
    action step's), no gradients, layouts it takes, and the kernel built for this CPU."""
    return (q.shape[2] <= KERNEL_ROWS and cpu.attention_fits(q, k, v, bias)
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v)))
            and not torch.compiler.is_compiling() and build.available())


def attend_all(attn: dit.SelfAttention, q: Tensor, k: Tensor, v: Tensor, log_count: Tensor | None = None) -> Tensor:
    """`dit.SelfAttention.attend_all` on the kernel where it fits (`c_kernel` set by `install`)."""
    if attn.c_kernel and few_query_kernel(q, k, v, log_count):
        return cpu.attention(q, k, v, log_count)  # (B, H, Lq, Dh)
    return dit.SelfAttention.attend_all(attn, q, k, v, log_count)


class KernelSelfAttention(dit.SelfAttention):
    """Self-attention with the few-query kernel and, once `fuse_qkv` set them, one (3D, D) q/k/v matrix and bias."""

    c_kernel: bool = False  # (set by `install`)
    qkv_weight: Tensor | None = None  # (3D, D): q, k, v's weights are views of its row blocks
    qkv_bias: Tensor | None = None  # (3D,)
    attend_all = attend_all

    def project(self, h: Tensor, need_q: bool = True) -> tuple[Tensor | None, Tensor, Tensor]:
        w = self.qkv_weight
        if w is None or not need_q or self.q.weight.data_ptr() != w.data_ptr():  # (a cast gave q its own storage)
            return super().project(h, need_q)
        q, k, v = F.linear(h.to(self.compute_dtype), w, self.qkv_bias).chunk(3, dim=-1)  # (B, L, D) each
        return q, k, v


class KernelCrossAttention(dit.CrossAttention):
    c_kernel: bool = False  # (set by `install`)
    attend_all = attend_all


@torch.no_grad()
def fuse_qkv(attn: KernelSelfAttention, on: bool = True) -> bool:
    """Run q, k and v as one (3D, D) GEMM: the three weights (biases) are copied once into one matrix and become
    views of its row blocks, so memory is unchanged and the state dict keeps the official keys and shapes (a state
    dict of a fused model shares storage between them: clone before saving). A later `load_state_dict` (no assign)
    writes through the views. `on=False` gives each its own storage back. Returns whether it changed."""
    lin = (attn.q, attn.k, attn.v)
    for m in lin:
        pack_linear(m, False)  # the fused matrix is dense
    if on and (attn.qkv_weight is not None or attn.v.held):  # held bf16 weights run one by one
        return False
    if not on:
        if attn.qkv_weight is None:
            return False
        for m in lin:
            m.weight.data, m.bias.data = m.weight.data.clone(), m.bias.data.clone()
        del attn.qkv_weight, attn.qkv_bias  # (the class's None again)
        return True
    attn.qkv_weight = torch.cat([m.weight.data for m in lin])  # (3D, D)
    attn.qkv_bias = torch.cat([m.bias.data for m in lin])  # (3D,)
    for m, w, b in zip(lin, attn.qkv_weight.chunk(3), attn.qkv_bias.chunk(3)):
        m.weight.data, m.bias.data = w, b
    return True
