"""Installing the kernels into a model: one explicit step, its options as arguments, and its exact undo.

`install(model, mode=..., fuse=...)` swaps the kernel forms into an SVWAM (or a bare WanDiT / WanVAE): every
`dit.Linear` becomes a `KernelLinear`, the attentions `KernelSelfAttention` / `KernelCrossAttention`, with
`block_kernel` every block a `KernelBlock`, with the fused GELU every FFN a `FusedGeluFFN`, every causal conv a
`KernelCausalConv3d` and the VAE's resample convs and norms their CPU forms; then it fuses q/k/v, packs weights and
holds bf16 weights as the options ask. Modules keep their parameters (the same state-dict keys and shapes). Each
form decides per call from shapes, dtypes and the CPU (`linear`, `attention`, `block`, `vae`).

Ownership: a model holds at most one installation. `install` on a model that already holds one with the same options
returns that one (nothing changes; `users` counts its holders); with other options it is refused (ConfigError):
the model is another engine's, set up for it, and changing it under that engine would change its plans. `release`
lets go of a holder's share; the last one's `uninstall` sets back exactly what the installation changed (classes,
packed, fused, held or widened weights), so the model is the plain-PyTorch reference again.

`hold_bf16(model)` is the loader's step, not an installation: a float32 model whose block weights a checkpoint keeps
in bf16 gets them held (their Linears `KernelLinear`s that compute in float32), or nothing where that cannot run.
"""

from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import nn

from planner_service.config import ConfigError
from planner_service.kernels import build, linear, vae as vae_forms
from planner_service.kernels.attention import KernelCrossAttention, KernelSelfAttention, fuse_qkv
from planner_service.kernels.block import KernelBlock, block_linears
from planner_service.kernels.linear import FusedGeluFFN, KernelLinear, pack_linear
from planner_service.model import dit, vae_layers

log = logging.getLogger(__name__)

# The swaps: each plain class and its kernel form (exact types: a kernel form is never swapped again).
KERNEL_CLASSES: dict[type, type] = {
    dit.Linear: KernelLinear, dit.SelfAttention: KernelSelfAttention, dit.CrossAttention: KernelCrossAttention,
    vae_layers.CausalConv3d: vae_forms.KernelCausalConv3d,
}


@dataclass(frozen=True)
class Options:
    """What an installation sets up. None: derived from mode and fuse (`resolve`)."""

    mode: str = "eager"
    fuse: bool = True
    fuse_qkv: bool | None = None  # 16-bit weights: q, k, v as one GEMM (float32 measured ~6% slower fused)
    fuse_gelu: bool | None = None  # eager: the FFN's GELU inside its first GEMM (inductor fuses it itself)
    pack: bool | None = None  # eager, bf16 on CPU: block weights in oneDNN's layout (inductor cannot lower it)
    hold_bf16: bool | None = None  # eager, float32: block weights of bf16 values held in bf16; False widens them
    block_kernel: bool = True  # an action step's block as one C call
    cpu_kernels: bool = True  # the hand-written C kernels (GEMM, attention, block, VAE norm)
    small_m_onednn: bool = True  # oneDNN's GEMM for a few float32 rows against a large weight

    def resolve(self, float32: bool) -> "Options":
        eager = self.fuse and self.mode == "eager"
        pick = lambda v, default: default if v is None else v  # noqa: E731
        return Options(self.mode, self.fuse, pick(self.fuse_qkv, self.fuse and not float32),
                       pick(self.fuse_gelu, eager), pick(self.pack, eager and not float32),
                       pick(self.hold_bf16, (self.mode == "eager") if self.fuse and float32 else None),
                       self.block_kernel, self.cpu_kernels, self.small_m_onednn)


@dataclass(eq=False)
class Installation:
    """One model's kernels: its options, how many holders share it, and the steps that undo it (last first)."""

    model: nn.Module
    options: Options
    held_bytes: int = 0
    users: int = 1
    undo: list[Callable[[], None]] = field(default_factory=list)

    def release(self) -> None:
        """One holder lets go; the last one uninstalls."""
        self.users -= 1
        if self.users == 0:
            self.uninstall()

    def uninstall(self) -> None:
        """Set back everything this installation changed; the model is plain PyTorch again."""
        with torch.no_grad():
            while self.undo:
                self.undo.pop()()
        _INSTALLED.pop(self.model, None)
        reprepare(self.model)


_INSTALLED: "weakref.WeakKeyDictionary[nn.Module, Installation]" = weakref.WeakKeyDictionary()


def installed(model: nn.Module) -> Installation | None:
    """The model's installation, or None where it is the plain model."""
    return _INSTALLED.get(model)


def uninstall(model: nn.Module) -> None:
    """Set a model back to plain PyTorch whoever installed its kernels (a benchmark's A/B between forms)."""
    if (inst := installed(model)) is not None:
        inst.uninstall()


def install(model: nn.Module, mode: str = "eager", fuse: bool = True, **options) -> Installation:
    """Install the kernels into model (an SVWAM, WanDiT or WanVAE) for an engine of `mode`; `fuse` and `options`
    as `Options` names them. Returns the installation (shared where the model holds one with the same options);
    refused with ConfigError where it holds one with other options (module docstring)."""
    float32 = compute_dtype(model) == torch.float32
    opts = Options(mode, fuse, **options).resolve(float32)
    if (inst := installed(model)) is not None:
        if inst.options != opts:
            raise ConfigError(f"this model's kernels are installed for another engine ({inst.options}); it cannot "
                              f"also be set up as {opts}: release that engine first, or load another model")
        inst.users += 1
        return inst
    inst = Installation(model, opts)
    _INSTALLED[model] = inst
    with torch.no_grad():
        swap_classes(model, opts, inst.undo)
        set_forms(model, opts, inst.undo)
        inst.held_bytes = set_weights(model, opts, inst.undo)
    if inst.held_bytes:
        log.info("block weights held in bf16 for float32 compute (%.0f MB)", inst.held_bytes / 2**20)
    reprepare(model)
    return inst


def compute_dtype(model: nn.Module) -> torch.dtype | None:
    net = getattr(model, "dit", model)
    return net.blocks[0].self_attn.compute_dtype if isinstance(net, dit.WanDiT) and len(net.blocks) else None


def reprepare(model: nn.Module) -> None:
    """What an SVWAM prepared (prompt K/V, time embeddings) made again with the forms now in place."""
    if hasattr(model, "reprepare"):
        model.reprepare()


def swap(module: nn.Module, cls: type, undo: list) -> None:
    old = type(module)
    module.__class__ = cls
    undo.append(lambda: setattr(module, "__class__", old))


def set_attr(obj, name: str, value, undo: list) -> None:
    had, old = name in obj.__dict__, obj.__dict__.get(name)
    setattr(obj, name, value)
    undo.append(lambda: setattr(obj, name, old) if had else delattr(obj, name))


def swap_classes(model: nn.Module, opts: Options, undo: list) -> None:
    c_kernel = opts.cpu_kernels and build.available()
    for m in model.modules():
        if (cls := KERNEL_CLASSES.get(type(m))) is not None:
            swap(m, cls, undo)
        elif type(m) is dit.Block and opts.block_kernel and c_kernel:
            swap(m, KernelBlock, undo)
        if isinstance(m, dit.Block) and opts.fuse_gelu:
            swap(m.ffn, FusedGeluFFN, undo)


def set_forms(model: nn.Module, opts: Options, undo: list) -> None:
    """Each kernel module's options, and the VAE's conv and norm forms."""
    c_kernel = opts.cpu_kernels and build.available()
    for m in model.modules():
        if isinstance(m, KernelLinear):
            set_attr(m, "c_kernel", c_kernel, undo)
            set_attr(m, "onednn", opts.small_m_onednn, undo)
        elif isinstance(m, (KernelSelfAttention, KernelCrossAttention)):
            set_attr(m, "c_kernel", c_kernel, undo)
        if isinstance(m, (vae_layers.CausalConv3d, vae_layers.Downsample, vae_layers.Upsample)):
            set_attr(m, "conv3d", vae_forms.conv3d, undo)
        elif isinstance(m, vae_layers.RMSNorm) and m.impl is vae_layers.rms_norm:  # (compiled norms stay)
            set_attr(m, "impl", vae_forms.norm_form(c_kernel), undo)


def set_weights(model: nn.Module, opts: Options, undo: list) -> int:
    """Held, fused and packed weights as the options ask; returns the bytes held here."""
    net = getattr(model, "dit", model)
    if not isinstance(net, dit.WanDiT):
        return 0
    held = 0
    layers = [m for block in net.blocks for m in block_linears(block)]
    if opts.hold_bf16 is False and (was := [m for m in layers if m.held]):
        linear.hold_bf16(was, on=False)  # the compiled engines' graphs would widen every weight every call
        undo.append(lambda: linear.hold_bf16(was))
    elif opts.hold_bf16 and not any(m.held for m in layers) and (held := linear.hold_bf16(layers)):
        undo.append(lambda: linear.hold_bf16(layers, on=False))
    for block in net.blocks:
        attn = block.self_attn
        if opts.fuse_qkv and fuse_qkv(attn):
            undo.append(lambda attn=attn: fuse_qkv(attn, False))
        if opts.pack:
            rest = [] if attn.qkv_weight is not None else [attn.q, attn.k, attn.v]
            for layer in [attn.o, block.cross_attn.q, block.cross_attn.k, block.cross_attn.v, block.cross_attn.o,
                          block.ffn[0], block.ffn[2], *rest]:
                if pack_linear(layer):
                    undo.append(lambda layer=layer: pack_linear(layer, False))
    return held


def hold_bf16(model: nn.Module) -> int:
    """The loader's step (module docstring): hold a float32 model's bf16 block weights; returns the bytes held (0:
    nothing changed, the caller widens them)."""
    net = getattr(model, "dit", model)
    layers = [m for block in net.blocks for m in block_linears(block)]
    undo: list = []
    for m in layers:
        if type(m) is dit.Linear:
            swap(m, KernelLinear, undo)
    with torch.no_grad():
        held = linear.hold_bf16(layers)
    if not held:
        for step in reversed(undo):
            step()
    return held
