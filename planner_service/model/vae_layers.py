"""The Wan2.2 VAE's layers under the official state-dict names: causal 3D convs with their chunk cache, RMS_norm,
the residual and attention blocks, the resample convs and the parameter-free shortcuts (`vae.WanVAE` builds them).

Conventions are `vae`'s: activations (B, C, T, H, W); a causal conv pads 2 (k_t - 1) frames in front, the cached
frames of the previous chunk or zeros, and skips the taps that see only zeros. Each conv runs through its `conv3d`
attribute and each norm through its `impl`: the plain forms here (F.conv3d, `rms_norm`), the reference; the CPU
forms of `planner_service.kernels` are set there on install.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from planner_service.config import require

CACHE_FRAMES = 2  # a k_t = 3 causal conv needs the last 2 input frames of the previous chunk


class FeatureCache(dict):
    """State carried between the chunks of one encode or decode call, keyed by the module that owns it.

    A causal conv stores its last <= 2 input frames (B, C, <=2, H, W); a temporal downsample stores the last
    frame after its spatial conv; a temporal upsample stores a marker that the first chunk has passed.
    Set `final` before the last chunk: layers still read the cache but no longer copy frames into it.
    A fresh cache per call keeps the model re-entrant.
    """

    final: bool = False


class CausalConv3d(nn.Conv3d):
    """Conv3d padded 2*p_t frames in front only (none behind) and p_h/p_w on both sides; optionally chunked.

    Spatial padding is the conv's own; the time padding is applied at run time, its frames replaced by the
    cached frames of the previous chunk when a cache is given. With `norm`, the conv's input is
    SiLU(norm(x)), computed in the same pass that prepends the cached and zero frames.
    """

    def __init__(self, cin: int, cout: int, kernel, stride=1, padding=0):
        kernel = _triple(kernel)
        padding = _triple(padding)
        super().__init__(cin, cout, kernel, stride=stride, padding=(0, padding[1], padding[2]))
        self.time_pad = 2 * padding[0]
        require(self.time_pad == 0 or (self.stride[0] == 1 and self.time_pad == self.kernel_size[0] - 1),
                "a causal conv pads kernel - 1 frames in front at stride 1")
        self.conv3d = conv3d

    def forward(self, x: torch.Tensor, cache: FeatureCache | None = None, norm: RMSNorm | None = None,
                residual: torch.Tensor | None = None) -> torch.Tensor:
        """The conv of x (of SiLU(norm(x)) with `norm`), plus `residual` (its output's shape) when given."""
        if self.time_pad == 0:
            out = self.conv3d(x if norm is None else norm(x, silu=True), self.weight, self.bias, self.stride,
                              self.padding)
            return out if residual is None else out.add_(residual)
        prev = cache.get(self) if cache is not None else None
        n_zero = self.time_pad - (0 if prev is None else prev.shape[2])
        # A single output frame's first n_zero taps see only zero padding: skip those taps instead of the zeros.
        skip = n_zero if x.shape[2] == 1 else 0
        prefix = [] if prev is None else [prev]
        if n_zero > skip:
            b, c, _, h, w = x.shape
            zeros = torch.empty((b, c, n_zero - skip, h, w), dtype=x.dtype, device=x.device, memory_format=_format(x))
            prefix.insert(0, zeros.zero_())
        prefix = torch.cat(prefix, 2) if len(prefix) > 1 else (prefix[0] if prefix else None)
        if norm is not None:
            frames = norm(x, silu=True, prefix=prefix)
        else:
            frames = x if prefix is None else torch.cat([prefix, x], 2)  # (B, C, pad + T, H, W)
        if cache is not None and not cache.final:
            cache[self] = frames[:, :, -CACHE_FRAMES:].clone()  # the last 2 input frames seen so far
        weight = self.weight if skip == 0 else self.weight[:, :, skip:]
        out = self.causal_conv3d(frames, weight)
        return out if residual is None else out.add_(residual)

    def causal_conv3d(self, frames: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The conv of frames that already hold their time padding (B, C, pad + T, H, W) -> (B, C_out, T', H', W')."""
        return self.conv3d(frames, weight, self.bias, self.stride, self.padding)


def conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride=1, padding=0) -> torch.Tensor:
    """F.conv3d: the model's every conv (its time padding already in the frames). A module's `conv3d` attribute is
    this; `planner_service.kernels` sets its CPU forms there on install."""
    return F.conv3d(x, weight, bias, stride, padding)


def rms_norm(x: torch.Tensor, g: torch.Tensor, silu: bool, prefix: torch.Tensor | None = None) -> torch.Tensor:
    """x / max(||x||_2 over channels, 1e-12) * g, then SiLU if asked; math in float32, result in x's dtype.

    g is the float32 per-channel factor gamma * sqrt(C) (C, 1, 1, 1). `prefix` (B, C, p, H, W) is prepended in
    time (a causal conv's cached frames). The reference form: whole-tensor float32 temporaries; the one that
    `WanVAE.compile_norms` fuses into a single kernel.
    """
    norm = torch.linalg.vector_norm(x, dim=1, keepdim=True, dtype=torch.float32).clamp_min(1e-12)  # not in place
    y = (x / norm).mul_(g)  # float32 by promotion
    if silu:
        F.silu(y, inplace=True)
    y = y.to(x.dtype)
    return y if prefix is None else torch.cat([prefix, y], 2)


class RMSNorm(nn.Module):
    """Official RMS_norm: y = x / max(||x||_2 over channels, 1e-12) * sqrt(C) * gamma (no bias); + optional SiLU.

    gamma is (C, 1, 1, 1) for 5-D input, (C, 1, 1) in the attention block (`images=True`), as the official keys.
    `impl` is `rms_norm` (the reference), or a faster form of it that the kernels or `WanVAE.compile_norms` set.
    """

    def __init__(self, dim: int, images: bool = False):
        super().__init__()
        self.scale = dim**0.5
        self.gamma = nn.Parameter(torch.ones(dim, 1, 1) if images else torch.ones(dim, 1, 1, 1))
        self.impl = rms_norm

    def forward(self, x: torch.Tensor, silu: bool = False, prefix: torch.Tensor | None = None) -> torch.Tensor:
        return self.impl(x, self.gamma.float() * self.scale, silu, prefix)


class ResidualBlock(nn.Module):
    """out = shortcut(x) + conv(SiLU(norm(conv(SiLU(norm(x)))))); residual.{0,2,3,6} are the official indices."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.residual = nn.Sequential(
            RMSNorm(cin), nn.SiLU(), CausalConv3d(cin, cout, 3, padding=1),
            RMSNorm(cout), nn.SiLU(), nn.Dropout(0.0), CausalConv3d(cout, cout, 3, padding=1),
        )
        self.shortcut = CausalConv3d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        r = self.residual  # [norm, SiLU, conv, norm, SiLU, dropout (inference: identity), conv]
        h = r[2](x, cache, norm=r[0])
        return r[6](h, cache, norm=r[3], residual=self.shortcut(x))


class AttentionBlock(nn.Module):
    """Single-head global spatial attention within each frame, scale 1/sqrt(C); adds the block input."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = RMSNorm(dim, images=True)
        self.to_qkv = nn.Conv2d(dim, 3 * dim, 1)
        self.proj = nn.Conv2d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t, h, w = x.shape
        y = self.norm.impl(x, (self.norm.gamma.float() * self.norm.scale).view(c, 1, 1, 1), False)
        # The 1x1 convs as linears over (B*T, 1, HW, C) tokens, a view of channels-last activations: q, k, v keep
        # a unit last stride, which SDPA's flash kernel needs (a strided head dim falls back to the math path).
        tokens = y.permute(0, 2, 3, 4, 1).reshape(b * t, 1, h * w, c)  # (B*T, 1, HW, C)
        qkv = F.linear(tokens, self.to_qkv.weight.view(3 * c, c), self.to_qkv.bias)  # (B*T, 1, HW, 3C)
        q, k, v = qkv.chunk(3, dim=-1)  # each (B*T, 1, HW, C)
        y = F.scaled_dot_product_attention(q, k, v)  # (B*T, 1, HW, C)
        y = F.linear(y, self.proj.weight.view(c, c), self.proj.bias)
        return x + y.view(b, t, h, w, c).permute(0, 4, 1, 2, 3)  # (B, C, T, H, W)


class AvgDown3D(nn.Module):
    """Parameter-free shortcut: space/time-to-depth by (f_t, f_s, f_s), then average groups of channels.

    Output channel o averages flattened (c, f_t, f_s(h), f_s(w)) entries [o*g, (o+1)*g); time is zero-padded
    in front to a multiple of f_t (the first 1-frame chunk averages against a zero frame).
    """

    def __init__(self, cin: int, cout: int, factor_t: int, factor_s: int):
        super().__init__()
        self.cin, self.cout, self.ft, self.fs = cin, cout, factor_t, factor_s
        self.group = cin * factor_t * factor_s**2 // cout
        require(self.group * cout == cin * factor_t * factor_s**2, "avg-down channels must split into groups")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.group == 1 and self.ft == self.fs == 1:
            return x
        if self.cout == self.cin * self.ft:
            return self._pooled(x)
        pad_t = (-x.shape[2]) % self.ft
        if pad_t:
            x = F.pad(x, (0, 0, 0, 0, pad_t, 0))
        b, c, t, h, w = x.shape
        ft, fs = self.ft, self.fs
        x = x.reshape(b, c, t // ft, ft, h // fs, fs, w // fs, fs)
        x = x.permute(0, 1, 3, 5, 7, 2, 4, 6)  # (B, C, f_t, f_s, f_s, T', H', W')
        x = x.reshape(b, self.cout, self.group, t // ft, h // fs, w // fs)
        return x.mean(dim=2)  # (B, C_out, T', H', W')

    def _pooled(self, x: torch.Tensor) -> torch.Tensor:
        """The same numbers when each group is one (channel, time offset)'s f_s x f_s block (all Wan2.2 stages):
        pool first, then move the time offset into channels (o = c * f_t + t_off), on a 4x smaller tensor."""
        ft, fs = self.ft, self.fs
        if fs > 1:
            b, c, t, h, w = x.shape
            # Per frame as 2-D: avg_pool2d keeps channels-last and has bf16 kernels (avg_pool3d on CPU has neither).
            x = F.avg_pool2d(x.transpose(1, 2).reshape(b * t, c, h, w), fs)  # (B*T, C, H', W')
            x = x.reshape(b, t, c, h // fs, w // fs).transpose(1, 2)  # (B, C, T, H', W')
        if ft == 1:
            return x
        pad_t = (-x.shape[2]) % ft
        if pad_t:
            x = F.pad(x, (0, 0, 0, 0, pad_t, 0))
        b, c, t, h, w = x.shape
        out = torch.empty((b, c * ft, t // ft, h, w), dtype=x.dtype, device=x.device, memory_format=_format(x))
        out.view(b, c, ft, t // ft, h, w).copy_(x.view(b, c, t // ft, ft, h, w).transpose(2, 3))
        return out  # (B, C * f_t, T', H', W')


class DupUp3D(nn.Module):
    """Parameter-free shortcut, the inverse layout of AvgDown3D: repeat each channel r times, depth-to-space/time.

    On the first chunk the first f_t - 1 frames are dropped (one latent frame decodes to one video frame).
    """

    def __init__(self, cin: int, cout: int, factor_t: int, factor_s: int):
        super().__init__()
        self.cout, self.ft, self.fs = cout, factor_t, factor_s
        self.repeats = cout * factor_t * factor_s**2 // cin
        require(self.repeats * cin == cout * factor_t * factor_s**2, "dup-up channels must split into repeats")

    def forward(self, x: torch.Tensor, first_chunk: bool) -> torch.Tensor:
        b, _, t, h, w = x.shape
        ft, fs = self.ft, self.fs
        x = x.repeat_interleave(self.repeats, dim=1)
        x = x.view(b, self.cout, ft, fs, fs, t, h, w)
        x = x.permute(0, 1, 5, 2, 6, 3, 7, 4)  # (B, C_out, T, f_t, H, f_s, W, f_s)
        x = x.reshape(b, self.cout, t * ft, h * fs, w * fs)
        return x[:, :, ft - 1:] if first_chunk and ft > 1 else x


class Downsample(nn.Module):
    """Resample 'downsample2d/3d': per frame pad right/bottom by 1 and Conv2d 3x3 stride 2 (`resample.1`);
    with `temporal`, then `time_conv` (k_t 3, stride 2, no padding) over [previous chunk's last frame, chunk],
    skipped on the first chunk."""

    def __init__(self, dim: int, temporal: bool):
        super().__init__()
        self.resample = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.Conv2d(dim, dim, 3, stride=2))
        self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1)) if temporal else None
        self.conv3d = conv3d  # the per-frame conv as a (1, 3, 3) conv3d

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        conv = self.resample[1]
        x = self.conv3d(_pad_right_bottom(x), conv.weight.unsqueeze(2), conv.bias, stride=(1, 2, 2))
        if self.time_conv is None:
            return x
        prev = cache.get(self)
        if not cache.final:
            cache[self] = x[:, :, -1:].clone()
        if prev is None:
            return x  # first chunk: frame count unchanged
        return self.time_conv(torch.cat([prev, x], 2))  # (B, C, T/2, H, W)


class Upsample(nn.Module):
    """Resample 'upsample2d/3d': with `temporal`, first `time_conv` (C -> 2C, causal k_t 3) and the 2x frame
    interleave (channels [0:C] -> frame 2t, [C:2C] -> 2t+1), skipped on the first chunk; then per frame
    nearest-exact x2 and Conv2d 3x3 padding 1 (`resample.1`)."""

    def __init__(self, dim: int, temporal: bool):
        super().__init__()
        self.resample = nn.Sequential(nn.Upsample(scale_factor=(2.0, 2.0), mode="nearest-exact"),
                                      nn.Conv2d(dim, dim, 3, padding=1))
        self.time_conv = CausalConv3d(dim, 2 * dim, (3, 1, 1), padding=(1, 0, 0)) if temporal else None
        self.conv3d = conv3d  # the per-frame conv as a (1, 3, 3) conv3d

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        if self.time_conv is not None:
            if self not in cache:
                cache[self] = True  # first chunk passed; the time_conv's own cache starts at the next one
            else:
                b, c, t, h, w = x.shape
                y = self.time_conv(x, cache)  # (B, 2C, T, H, W)
                x = torch.empty((b, c, 2 * t, h, w), dtype=y.dtype, device=y.device, memory_format=_format(y))
                x[:, :, 0::2], x[:, :, 1::2] = y[:, :c], y[:, c:]  # (B, C, 2T, H, W)
        x = F.interpolate(x, scale_factor=(1.0, 2.0, 2.0), mode="nearest-exact")
        conv = self.resample[1]
        return self.conv3d(x, conv.weight.unsqueeze(2), conv.bias, padding=(0, 1, 1))


def _pad_right_bottom(x: torch.Tensor) -> torch.Tensor:
    """F.pad(x, (0, 1, 0, 1)) in x's layout: (B, C, T, H, W) -> (B, C, T, H + 1, W + 1), zeroing only the new row
    and column (F.pad fills the whole tensor with zeros first, and drops channels-last)."""
    b, c, t, h, w = x.shape
    out = torch.empty((b, c, t, h + 1, w + 1), dtype=x.dtype, device=x.device, memory_format=_format(x))
    out[..., :h, :w].copy_(x)
    out[..., h, :].zero_()
    out[..., :h, w].zero_()
    return out


def _format(x: torch.Tensor) -> torch.memory_format:
    """The layout of a 5-D activation, so that ops which rebuild a tensor keep it."""
    if x.is_contiguous():
        return torch.contiguous_format
    return torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) else torch.contiguous_format


def _triple(v: Any) -> tuple[int, int, int]:
    return tuple(v) if isinstance(v, (tuple, list)) else (v, v, v)
