"""The DiT's Linear forms on CPU: which GEMM runs for which rows, dtypes and CPU, and the weight layouts they read.

`KernelLinear` is the `dit.Linear` that `install` swaps in (the same parameters, so the same state-dict keys): a few
float32 rows on an AVX2 CPU run on the hand-written kernel (`small_m_kernel`), a few against a large float32 weight
on oneDNN's GEMM on the plain weight (`small_m_onednn`), a weight packed in oneDNN's blocked layout (`pack_linear`)
on oneDNN's GEMM, a bf16 weight held for a float32 model (`hold_bf16`) in float32 (widened a tile at a time by the
kernel, or whole for the call); else `dit.Linear`'s own F.linear. `FusedGeluFFN` runs the FFN's tanh GELU inside
or right after its first GEMM (`linear_gelu`). Every form gives the plain model's results to float32 rounding; the
packed, held and fused-bf16 forms bitwise.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from planner_service.kernels import build, cpu
from planner_service.model import dit

# The row count oneDNN's weight layout is chosen for: an action step's 12 rows (the prefix's 1180 rows run as
# fast on it; benchmarks/core.py --fusion-ab measures both).
PACK_ROWS = 12
# On a 2-core AVX2 AMD CPU, torch's float32 GEMM (MKL) with 12-48 rows reads a weight of 4 MB or more at 4-8 GB/s;
# oneDNN's, on the same dense weight (no packing, no extra memory), runs 1.4-2.4x faster there. Below 4 MB and at
# prefix sizes (1180 rows: 0.92-1.03x) the two are even, so those stay on F.linear.
SMALL_M_ROWS = 64
SMALL_M_WEIGHT = 1 << 20  # elements
# The hand-written kernel against oneDNN's, same AVX2 CPU (benchmarks/experiments/gemm_small_m.py, the 5B and small
# widths): 1.5-1.9x at 12 rows, 1.24-1.6x at 24, 1.05-1.36x at 48, 0.96x at 64 (its time grows with the rows,
# oneDNN's less).
KERNEL_ROWS = 48


@functools.cache
def onednn_bf16() -> bool:
    """Whether oneDNN runs bf16 GEMMs natively on this CPU (AVX512-BF16/AMX, or AVX-NE-CONVERT): its blocked
    weight layout and GEMM post-ops need it. On a CPU without it (an AVX2-only one) torch's dense bf16 matmul
    still runs, so the packed and fused forms are simply not used there."""
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def inference_fp32_cpu(w: Tensor, x: Tensor, held: bool = False) -> bool:
    """CPU float32 inference on w (or on held bf16 w: `held`), no gradients, not compiling."""
    return (w.device.type == "cpu" and w.dtype == (torch.bfloat16 if held else torch.float32)
            and x.dtype == torch.float32
            and not (torch.is_grad_enabled() and (w.requires_grad or x.requires_grad))
            and not torch.compiler.is_compiling())


def small_m_kernel(w: Tensor, x: Tensor, held: bool = False) -> bool:
    """Whether x @ w.T runs on the hand-written kernel (`cpu.linear`): CPU float32 inference (it has no backward)
    on a float32 weight (or a held bf16 one: `held`), at most KERNEL_ROWS rows, a dense weight, and the kernel built
    for this CPU."""
    return (x.numel() <= KERNEL_ROWS * x.shape[-1] and not w.is_mkldnn and inference_fp32_cpu(w, x, held)
            and build.available())


def small_m_onednn(w: Tensor, x: Tensor) -> bool:
    """Whether x @ w.T runs with oneDNN on the dense weight: CPU float32 inference (the kernel has no backward), at
    most SMALL_M_ROWS rows against a weight of at least SMALL_M_WEIGHT elements."""
    return (torch.backends.mkldnn.is_available() and w.numel() >= SMALL_M_WEIGHT
            and x.numel() <= SMALL_M_ROWS * x.shape[-1] and inference_fp32_cpu(w, x))


def onednn_linear(x: Tensor, w: Tensor, bias: Tensor | None, post: str = "none", algorithm: str = "") -> Tensor:
    """oneDNN's GEMM x @ w.T + bias (w dense or packed), with a pointwise post-op on its float32 accumulator."""
    return torch.ops.mkldnn._linear_pointwise(x, w, bias, post, [], algorithm)


class KernelLinear(dit.Linear):
    """`dit.Linear` with the CPU forms (module docstring). Set by `install`: `c_kernel` (the hand-written kernel may
    run), `onednn` (oneDNN's small-M GEMM may run); by `hold_bf16`: `hold` (a bf16 weight computes in float32).
    Until `install` sets them, neither GEMM form runs: a loader's held layer computes as the plain float32 one."""

    c_kernel: bool = False
    onednn: bool = False
    hold: bool = False

    @property
    def held(self) -> bool:
        """Whether the bf16 weight belongs to a float32 model (a cast to float32 ends it)."""
        return self.hold and self.weight.dtype == torch.bfloat16

    @property
    def compute_dtype(self) -> torch.dtype:
        return torch.float32 if self.held else self.weight.dtype

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight
        if self.held:
            x = x.float()
            if self.c_kernel and small_m_kernel(w, x, held=True):
                return cpu.linear(x, w, self.bias)
            w = w.float()  # (N, K): the prefix's rows amortize the pass (~2% of a 5B-width FFN GEMM)
            if self.onednn and small_m_onednn(w, x):
                return onednn_linear(x, w, self.bias)
            return F.linear(x, w, self.bias)
        if self.c_kernel and small_m_kernel(w, x):
            return cpu.linear(x, w, self.bias)
        if w.is_mkldnn or self.onednn and small_m_onednn(w, x):
            return onednn_linear(x.to(w.dtype), w, self.bias)
        return F.linear(x.to(w.dtype), w, self.bias)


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


def linear_gelu(layer: dit.Linear, x: Tensor) -> Tensor:
    """GELU(tanh)(layer(x)) in the compute dtype: on CPU with bf16 weights, one oneDNN GEMM that applies the GELU to
    its float32 accumulator (one rounding to bf16 instead of two, no second pass over the (L, ffn_dim) activation)
    where oneDNN has native bf16 (`onednn_bf16`); on CPU in float32, the GEMM and then the GELU's sigmoid form in
    place (`gelu_tanh_`); elsewhere the same two ops as the plain FFN."""
    w, dtype = layer.weight, layer.compute_dtype
    if w.device.type == "cpu" and dtype == torch.bfloat16 and onednn_bf16():
        return onednn_linear(x.to(w.dtype), w, layer.bias, "gelu", "tanh")
    if w.device.type == "cpu" and dtype == torch.float32:
        return gelu_tanh_(layer(x))
    return F.gelu(layer(x), approximate="tanh")


class FusedGeluFFN(nn.Sequential):
    """The block's FFN (Linear, GELU, Linear) with its GELU in the first GEMM's form (`linear_gelu`)."""

    def forward(self, x: Tensor) -> Tensor:
        return self[2](linear_gelu(self[0], x))  # (B, L, D) -> (B, L, ffn_dim) -> (B, L, D)


def can_pack(weight: Tensor) -> bool:
    """Whether `pack_linear` applies: a bf16 weight on a CPU where oneDNN has native bf16 (`onednn_bf16`)."""
    return weight.device.type == "cpu" and weight.dtype == torch.bfloat16 and onednn_bf16()


@torch.no_grad()
def pack_linear(layer: KernelLinear, on: bool = True) -> bool:
    """Hold a Linear's bf16 CPU weight in oneDNN's blocked layout, reordered once here instead of inside every
    GEMM call (at 12 rows that reorder costs as much as the product): bitwise the same outputs, in place of the
    dense weight (no second copy). The parameter keeps its name, shape and dtype; `.to_dense()` gives the plain
    matrix back, as `on=False` does. Only a `KernelLinear` can run a packed layer. Returns whether it changed."""
    w = layer.weight
    if on and not w.is_mkldnn and can_pack(w) and not layer.held:
        layer.weight = nn.Parameter(torch.ops.mkldnn._reorder_linear_weight(w.detach(), PACK_ROWS),
                                    requires_grad=False)
        return True
    if not on and w.is_mkldnn:
        layer.weight = nn.Parameter(w.to_dense(), requires_grad=False)
        return True
    return False


def bf16_values(w: Tensor) -> bool:
    """Whether w is bf16, or float32 holding bf16 values (widening them back is exact)."""
    return w.dtype == torch.bfloat16 or w.dtype == torch.float32 and torch.equal(w.bfloat16().float(), w)


@torch.no_grad()
def hold_bf16(layers: list[KernelLinear], on: bool = True) -> int:
    """Hold the Linears' weights in bf16 while the model computes in float32: a bf16 checkpoint served in float32 on
    a CPU without native bf16 (`planner.serving_dtype`). Widening is exact, so the outputs are the float32 model's,
    bitwise: the action steps' kernels widen a tile's block at a time in L1 (half the bytes a step streams), the
    prefix widens each weight for its GEMM (`KernelLinear.forward`). The weights take half their float32 memory.

    Only where the kernels run (`build.available`: elsewhere every step would widen every weight) and every such
    weight is bf16 already (a loader that kept them for float32, `sv_wam.held_key`) or float32 holding bf16 values.
    Returns the held bytes (0 where it does not apply); `on=False` widens them back to float32."""
    if not on:
        for layer in layers:
            if layer.held:
                layer.weight = nn.Parameter(layer.weight.float(), requires_grad=False)
            layer.hold = False
        return 0
    if not (layers and build.available()
            and all(m.weight.is_cpu and not m.weight.is_mkldnn and bf16_values(m.weight) for m in layers)
            and all(m.bias is None or m.bias.dtype == torch.float32 for m in layers)):
        return 0
    for layer in layers:
        if layer.weight.dtype != torch.bfloat16:
            layer.weight = nn.Parameter(layer.weight.bfloat16(), requires_grad=False)
        layer.hold = True
    return sum(m.weight.numel() * 2 for m in layers)
