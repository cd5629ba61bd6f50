"""An action step's transformer block in one C call (`cpu.block_step`), and the block's Linears in that call's order.

`KernelBlock` is the `dit.Block` that `install(block_kernel=True)` swaps in: a block with a cache, no RoPE, no mask
or key ranges (an action step's) on at most KERNEL_ROWS float32 rows on CPU runs as one call; everything else runs
the plain `dit.Block.forward` (on the installed Linear and attention forms).
"""

from __future__ import annotations

from torch import Tensor, nn

from planner_service.kernels import build, cpu
from planner_service.kernels.linear import KERNEL_ROWS, inference_fp32_cpu
from planner_service.model import dit


def step_layers(block: dit.Block) -> tuple[nn.Linear, ...]:
    """The Linears an action step's block multiplies its rows by (the prompt's K/V are cached), in
    `cpu.block_step`'s order."""
    sa, ca = block.self_attn, block.cross_attn
    return sa.q, sa.k, sa.v, sa.o, ca.q, ca.o, block.ffn[0], block.ffn[2]


def block_linears(block: dit.Block) -> tuple[nn.Linear, ...]:
    """Every Linear of the block: the step's (`step_layers`) and the prompt's K/V projections."""
    return (*step_layers(block), block.cross_attn.k, block.cross_attn.v)


def block_tensors(block: dit.Block) -> tuple[Tensor, ...]:
    """The tensors `cpu.block_step` reads, in its order (the enum in cpu_kernels.c); the GEMM weights float32, or
    bf16 where they are held (`linear.hold_bf16`)."""
    sa, ca, ffn = block.self_attn, block.cross_attn, block.ffn
    wq, wk, wv, wo, cq, co, w1, w2 = (m.weight for m in step_layers(block))
    return (block.modulation, wq, sa.q.bias, wk, sa.k.bias, wv, sa.v.bias,
            wo, sa.o.bias, sa.norm_q.weight, sa.norm_k.weight, block.norm3.weight, block.norm3.bias,
            cq, ca.q.bias, co, ca.o.bias, ca.norm_q.weight,
            w1, ffn[0].bias, w2, ffn[2].bias)


def block_kernel(block: dit.Block, x: Tensor, e0: Tensor, cache: tuple[Tensor, Tensor, int],
                 text_kv: dit.PromptKV) -> tuple[Tensor, ...] | None:
    """The block's tensors where its forward runs as one call of `cpu.block_step` (at most KERNEL_ROWS float32 rows
    of an action step against the cache on CPU, no gradients, the layouts it takes, the kernels built for this
    CPU); else None."""
    layer = block.ffn[0]
    w = layer.weight
    if not (x.dim() == 3 and x.shape[0] * x.shape[1] <= KERNEL_ROWS and not w.is_mkldnn
            and inference_fp32_cpu(w, x, getattr(layer, "held", False)) and build.available()):
        return None
    tensors = block_tensors(block)
    fits = cpu.block_fits(tensors, block.self_attn.num_heads, x, e0, *cache, *text_kv)
    return tensors if fits else None


class KernelBlock(dit.Block):
    def forward(self, x: Tensor, e0: Tensor, rope: Tensor | None, text_kv: dit.PromptKV, *,
                key_ends: tuple[tuple[int, int], ...] | None = None, mask: Tensor | None = None,
                cache: tuple[Tensor, Tensor, int] | None = None, kv_only: bool = False) -> Tensor:
        """`dit.Block.forward`; an action step's block on an AVX2 CPU as one call of `cpu.block_step`."""
        if (cache is not None and rope is None and key_ends is None and mask is None and not kv_only
                and (tensors := block_kernel(self, x, e0, cache, text_kv)) is not None):
            return cpu.block_step(tensors, self.self_attn.num_heads, self.norm1.eps, x, e0, *cache, *text_kv)
        return super().forward(x, e0, rope, text_kv, key_ends=key_ends, mask=mask, cache=cache, kv_only=kv_only)
