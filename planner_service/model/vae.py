"""The Wan2.2 VAE (z_dim 48, 4x16x16 compression) under the official state-dict names.

What it is: the causal 3D-conv encoder and decoder of Wan2.2-TI2V-5B (reference/wan22.md sections 2 and 7),
`WanVAE(cfg).encode(video) -> normalized latents` and `.decode(latents) -> video`. Keys are exactly the
official ones (`encoder.*`, `conv1.*`, `decoder.*`, `conv2.*`), so an official state dict loads unchanged;
there are no buffers (the 48 latent mean/std constants come from the config, on the device of the call).

What it does not know: cameras, mosaics, image decoding, the DiT. It takes pixels in [-1, 1] and gives latents.

Conventions:
- Video is (B, 3, T, H, W) in [-1, 1]; latents are (B, z_dim, 1 + (T-1)/4, H/16, W/16), normalized per
  channel as (mu - mean) * (1/std), returned in float32 whatever the weight dtype.
- Causal padding: a k_t = 3 conv sees 2 zero frames before frame 0 and nothing after. Video is encoded in
  chunks (frame 0 alone, then 4 frames at a time) and decoded one latent frame at a time; a `FeatureCache`
  carries each causal conv's last 2 input frames from one chunk to the next, so chunked processing equals
  one causal pass over the whole sequence. The temporal downsample skips its conv on the first chunk and the
  temporal upsample skips its conv on the first latent frame, as the official model does: that is what makes
  latent 0 the encoding of frame 0 alone, and decoded frame 0 the decoding of latent 0 alone.
- Per-frame 2D ops (the spatial resample convs) run as 3D convs with a (1, k, k) kernel on the official 2D
  weights: the same sums without moving time into the batch axis.
- Where a causal conv's output frame sees only leading zero frames in some taps (the first chunk), those taps
  are skipped: the same sum without multiplying zeros, a third of the first frame's conv work.
- Speed (benchmarks/vae.py, benchmarks/experiments/vae_ab.py): activations are channels_last_3d end to end (16-bit weights,
  and float32 on CPU, where every conv runs frame-wise as conv2d per time tap, `conv3d`; a causal conv then
  adds each tap into frame ranges of its output with oneDNN's fused add, never building [zeros, cache, chunk],
  and takes the residual block's shortcut in its last tap); each RMS_norm + SiLU runs over L2-sized blocks of
  pixel rows (`rms_norm_rows`) and writes the next conv's input (the 16-bit path: with its cached frames
  already in front, no separate cat); the attention block's 1x1 convs run as linears on the channels-last token
  view, so SDPA takes its flash kernel; the last chunk does not refill the cache; `compile_norms()` fuses the
  norms into single kernels with torch.compile.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from planner_service.config import VAEConfig, require
from planner_service.model import cpu_kernels

log = logging.getLogger(__name__)

CACHE_FRAMES = 2  # a k_t = 3 causal conv needs the last 2 input frames of the previous chunk
# oneDNN's 16-bit 3x3x3 conv kernels run at ~0.2 TFLOP/s with >= 512 input channels on 28x336 frames (the
# encoder's last stages, the decoder), ~8x below one (1, 3, 3) conv per time tap; narrower layers are fine.
SPLIT_TAPS_CHANNELS = 512
# Rows x channels per block of the eager RMS_norm: its float32 temporaries (1 MiB) stay in a core's L2.
NORM_BLOCK = 1 << 18
PATCH = 2  # the 2x2 space-to-depth before the encoder / after the decoder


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

    def forward(self, x: torch.Tensor, cache: FeatureCache | None = None, norm: RMSNorm | None = None,
                residual: torch.Tensor | None = None) -> torch.Tensor:
        """The conv of x (of SiLU(norm(x)) with `norm`), plus `residual` (its output's shape) when given."""
        if self.time_pad == 0:
            out = conv3d(x if norm is None else norm(x, silu=True), self.weight, self.bias, self.stride, self.padding)
            return out if residual is None else out.add_(residual)
        prev = cache.get(self) if cache is not None else None
        if _framewise(x):
            frames = x if norm is None else norm(x, silu=True)
            if cache is not None and not cache.final:
                cache[self] = _last_frames(prev, frames)
            return self._framewise(prev, frames, residual)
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
        if weight.shape[2] > 1 and weight.shape[1] >= SPLIT_TAPS_CHANNELS and _split_taps(frames):
            out = self._tap_sum(frames, weight)
        else:
            out = conv3d(frames, weight, self.bias, self.stride, self.padding)
        return out if residual is None else out.add_(residual)

    def _framewise(self, prev: torch.Tensor | None, x: torch.Tensor, residual: torch.Tensor | None) -> torch.Tensor:
        """The causal conv as frame-wise conv2d (CPU float32, see `conv3d`), without building [zeros, prev, x].

        Output frame t is the sum over taps k of tap k's conv2d of frame t + k of that sequence. Zero frames add
        nothing and are never computed; the last tap's frames are exactly x, so its conv (with the bias and the
        residual) writes the whole output, and each earlier tap adds its conv into the output frames it reaches
        of prev and of x (oneDNN's sum post-op: no temporaries, no cat).
        """
        last = self.kernel_size[0] - 1
        t = x.shape[2]
        # (frames, index of their first frame in [zeros, prev, x]); x starts after the kt - 1 padding frames
        segments = ([] if prev is None else [(prev, last - prev.shape[2])]) + [(x, last)]
        pad, stride, weight = self.padding[1:], self.stride[1:], self.weight
        outs = []
        for i in range(x.shape[0]):  # (1, C, T, H, W) views: their frames are a batch without copies
            res = None if residual is None else _frames(residual[i:i + 1])
            out = _conv2d(_frames(x[i:i + 1]), weight[:, :, last], self.bias, pad, res, stride)  # (T, C_out, H', W')
            for k in range(last):
                for seg, start in segments:
                    t0, t1 = max(0, start - k), min(t, start - k + seg.shape[2])
                    if t0 < t1:
                        _conv2d_add_(out[t0:t1], _frames(seg[i:i + 1, :, t0 + k - start:t1 + k - start]),
                                     weight[:, :, k], pad, stride)
            outs.append(out.view(1, t, *out.shape[1:]).transpose(1, 2))
        return outs[0] if len(outs) == 1 else torch.cat(outs)  # (B, C_out, T, H, W), channels-last

    def _tap_sum(self, frames: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The same conv as a float32 sum of one (1, k, k) conv per time tap, over shifted frame windows."""
        kt = weight.shape[2]
        t_out = frames.shape[2] - kt + 1
        out = F.conv3d(frames[:, :, :t_out], weight[:, :, :1], self.bias, padding=self.padding).float()
        for k in range(1, kt):
            out += F.conv3d(frames[:, :, k:k + t_out], weight[:, :, k:k + 1], None, padding=self.padding)
        return out.to(frames.dtype)  # (B, C_out, T_out, H, W)


def conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride=1, padding=0) -> torch.Tensor:
    """F.conv3d (no time padding: the caller's frames already hold it). float32 on CPU runs as one 2-D conv per
    time tap over the frames instead: torch has no fast float32 conv3d kernel on CPU (an 8-channel 3x3x3 conv
    over 4 frames of 112x1344 takes 477 ms, the three channels-last conv2d 17 ms, on a 2-core AVX2 CPU)."""
    if not _framewise(x):
        return F.conv3d(x, weight, bias, stride, padding)  # (autocast: the trainer's bf16 convs)
    (st, sh, sw), (pt, ph, pw) = _triple(stride), _triple(padding)
    require(pt == 0, "a frame-wise conv takes its time padding in the frames")
    kt = weight.shape[2]
    t_out = (x.shape[2] - kt) // st + 1
    out = None
    for k in range(kt):
        taps = _frames(x[:, :, k:k + st * (t_out - 1) + 1:st])  # (B*T_out, C, H, W): the input frames of tap k
        if out is None:
            out = _conv2d(taps, weight[:, :, k], bias, (ph, pw), stride=(sh, sw))
        else:
            _conv2d_add_(out, taps, weight[:, :, k], (ph, pw), stride=(sh, sw))
    b, (c, h, w) = x.shape[0], out.shape[1:]
    return out.view(b, t_out, c, h, w).transpose(1, 2)  # (B, C_out, T_out, H', W'), channels-last


def _framewise(x: torch.Tensor) -> bool:
    """Whether convs on x run frame-wise (`conv3d`): float32 on CPU, outside autocast (the trainer's bf16)."""
    return x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


# oneDNN's convolution with a fused add: the in-place form accumulates into its first argument (a frame range of
# the output), the other writes conv + residual; both are the CPU kernels torch.compile uses for conv + add. They
# have no backward, so a conv whose gradients are recorded (the demo VAE's training) adds with add_ instead.
_ONEDNN_CONV_ADD = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise_")


def _fused_add(*tensors: torch.Tensor | None) -> bool:
    return _ONEDNN_CONV_ADD and not (torch.is_grad_enabled()
                                     and any(t is not None and t.requires_grad for t in tensors))


def _conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, padding, residual=None,
            stride=(1, 1)) -> torch.Tensor:
    """conv2d(x) + residual (when given), a new tensor."""
    if residual is None:
        return F.conv2d(x, weight, bias, stride, padding)
    if _fused_add(x, weight, bias, residual):
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x, residual, weight, bias, list(padding), list(stride), [1, 1], 1, "add", None, None, [], None)
    return F.conv2d(x, weight, bias, stride, padding).add_(residual)


def _conv2d_add_(out: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, padding, stride=(1, 1)) -> None:
    """out += conv2d(x, weight), no bias; out is (N, C_out, H', W') channels-last."""
    if _fused_add(out, x, weight):
        torch.ops.mkldnn._convolution_pointwise_.binary(
            out, x, weight, None, list(padding), list(stride), [1, 1], 1, "add", None, None, [], None)
    else:
        out.add_(F.conv2d(x, weight, None, stride, padding))


def _last_frames(prev: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
    """The last CACHE_FRAMES frames of [prev, x] (fewer if there are fewer), a copy: the next chunk's prefix."""
    if x.shape[2] >= CACHE_FRAMES or prev is None:
        return x[:, :, -CACHE_FRAMES:].clone()
    return torch.cat([prev[:, :, x.shape[2] - CACHE_FRAMES:], x], 2)


def _frames(x: torch.Tensor) -> torch.Tensor:
    """(B, C, T, H, W) -> (B*T, C, H, W) channels-last: a view of a channels-last activation's frames (for B = 1
    or all frames; a copy otherwise)."""
    b, c, t, h, w = x.shape
    f = x.transpose(1, 2).reshape(b * t, c, h, w)
    if not f.is_contiguous(memory_format=torch.channels_last):
        return f.contiguous(memory_format=torch.channels_last)
    # The canonical strides: one frame's batch stride can be anything, and conv2d then writes a contiguous output.
    return f.as_strided(f.shape, (h * w * c, 1, w * c, c))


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


def rms_norm_rows(x: torch.Tensor, g: torch.Tensor, silu: bool, prefix: torch.Tensor | None = None) -> torch.Tensor:
    """`rms_norm` with the same float32 ops in the same order, run over blocks of pixel rows: bitwise equal in
    16-bit; in float32 the SiLU's vectorized loop may round the last bit of a block's final elements differently.

    For a channels-last x, (B, T, H, W, C) is contiguous, so each block of NORM_BLOCK rows x C channels is one
    slice; its float32 steps stay in cache instead of making five round trips through memory, and the result
    is written straight into the conv input after the prefix frames (no cat). A float32 x's steps run in that
    block of the output itself (no temporary, no copy); a 16-bit x's in a float32 block, rounded once into the
    output. On an AVX2 CPU a float32 x with channels a multiple of 8 takes one pass of the hand-written kernel
    (`cpu_kernels.rms_norm_rows`, the same function to float32 rounding, 1.7-1.9x the blocks). Other layouts, and
    calls that need gradients, take `rms_norm`.
    """
    grad = torch.is_grad_enabled() and (x.requires_grad or g.requires_grad)  # its out= ops have no backward
    if grad or x.ndim != 5 or x.device.type != "cpu" or not x.permute(0, 2, 3, 4, 1).is_contiguous():
        return rms_norm(x, g, silu, prefix)
    b, c, t, h, w = x.shape
    rows = x.permute(0, 2, 3, 4, 1)  # (B, T, H, W, C)
    p = 0 if prefix is None else prefix.shape[2]
    out = torch.empty((b, c, p + t, h, w), dtype=x.dtype, device=x.device, memory_format=torch.channels_last_3d)
    if p:
        out[:, :, :p].copy_(prefix)
    out_rows = out.permute(0, 2, 3, 4, 1)  # (B, p + T, H, W, C), contiguous
    kernel = (x.dtype == g.dtype == torch.float32 and c % 8 == 0 and not torch.compiler.is_compiling()
              and cpu_kernels.available())
    for i in range(b if kernel else 0):  # float32 on an AVX2 CPU: one pass of the hand-written kernel
        cpu_kernels.rms_norm_rows(rows[i].reshape(-1, c), out_rows[i, p:].reshape(-1, c), g.reshape(c), silu)
    if kernel:
        return out
    g = g.reshape(1, c)
    step = max(1, NORM_BLOCK // c)
    n = min(step, t * h * w)
    direct = x.dtype == torch.float32
    tmp = None if direct else torch.empty((n, c), dtype=torch.float32, device=x.device)
    norm = torch.empty((n, 1), dtype=torch.float32, device=x.device)
    for i in range(b):
        src, dst = rows[i].reshape(-1, c), out_rows[i, p:].reshape(-1, c)  # (T*H*W, C) views
        for s in range(0, src.shape[0], step):
            xb = src[s:s + step]
            k = xb.shape[0]
            nb = torch.linalg.vector_norm(xb, dim=1, keepdim=True, dtype=torch.float32, out=norm[:k]).clamp_min_(1e-12)
            y = torch.div(xb, nb, out=dst[s:s + step] if direct else tmp[:k]).mul_(g)
            if silu:
                F.silu(y, inplace=True)
            if not direct:
                dst[s:s + step].copy_(y)
    return out


class RMSNorm(nn.Module):
    """Official RMS_norm: y = x / max(||x||_2 over channels, 1e-12) * sqrt(C) * gamma (no bias); + optional SiLU.

    gamma is (C, 1, 1, 1) for 5-D input, (C, 1, 1) in the attention block (`images=True`), as the official keys.
    `impl` is `rms_norm_rows` (eager), or the compiled `rms_norm`.
    """

    def __init__(self, dim: int, images: bool = False):
        super().__init__()
        self.scale = dim**0.5
        self.gamma = nn.Parameter(torch.ones(dim, 1, 1) if images else torch.ones(dim, 1, 1, 1))
        self.impl = rms_norm_rows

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

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        conv = self.resample[1]
        x = conv3d(_pad_right_bottom(x), conv.weight.unsqueeze(2), conv.bias, stride=(1, 2, 2))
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
        return conv3d(x, conv.weight.unsqueeze(2), conv.bias, padding=(0, 1, 1))


class DownBlock(nn.Module):
    """Encoder stage: residual blocks (+ Downsample) in `downsamples`, plus the AvgDown3D shortcut of its input."""

    def __init__(self, cin: int, cout: int, num_res_blocks: int, temporal: bool, spatial: bool):
        super().__init__()
        blocks: list[nn.Module] = [ResidualBlock(cin if i == 0 else cout, cout) for i in range(num_res_blocks)]
        if spatial:
            blocks.append(Downsample(cout, temporal))
        self.downsamples = nn.Sequential(*blocks)
        self.avg_shortcut = AvgDown3D(cin, cout, 2 if temporal else 1, 2 if spatial else 1)

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        h = x
        for block in self.downsamples:
            h = block(h, cache)
        return h.add_(self.avg_shortcut(x))


class UpBlock(nn.Module):
    """Decoder stage: num_res_blocks + 1 residual blocks (+ Upsample) in `upsamples`; with an Upsample,
    plus the DupUp3D shortcut of its input (rule 5: the last stage has neither)."""

    def __init__(self, cin: int, cout: int, num_res_blocks: int, temporal: bool, spatial: bool):
        super().__init__()
        blocks: list[nn.Module] = [ResidualBlock(cin if i == 0 else cout, cout) for i in range(num_res_blocks + 1)]
        if spatial:
            blocks.append(Upsample(cout, temporal))
        self.upsamples = nn.Sequential(*blocks)
        self.avg_shortcut = DupUp3D(cin, cout, 2 if temporal else 1, 2) if spatial else None

    def forward(self, x: torch.Tensor, cache: FeatureCache, first_chunk: bool) -> torch.Tensor:
        h = x
        for block in self.upsamples:
            h = block(h, cache)
        if self.avg_shortcut is None:
            return h
        return h.add_(self.avg_shortcut(x, first_chunk))


class Encoder(nn.Module):
    """Patchified video (B, 12, T, H/2, W/2) -> (B, 2*z_dim, T', H/16, W/16), one chunk at a time."""

    def __init__(self, cfg: VAEConfig):
        super().__init__()
        dims = [cfg.dim * m for m in (1, *cfg.dim_mult)]  # rule 4: dim * [1, 1, 2, 4, 4]
        n = len(cfg.dim_mult)
        self.conv1 = CausalConv3d(3 * PATCH**2, dims[0], 3, padding=1)
        self.downsamples = nn.Sequential(*[
            DownBlock(dims[i], dims[i + 1], cfg.num_res_blocks,
                      temporal=i < len(cfg.temporal_downsample) and cfg.temporal_downsample[i],
                      spatial=i != n - 1)
            for i in range(n)
        ])
        d = dims[-1]
        self.middle = nn.Sequential(ResidualBlock(d, d), AttentionBlock(d), ResidualBlock(d, d))
        self.head = nn.Sequential(RMSNorm(d), nn.SiLU(), CausalConv3d(d, 2 * cfg.z_dim, 3, padding=1))

    def forward(self, x: torch.Tensor, cache: FeatureCache) -> torch.Tensor:
        x = self.conv1(x, cache)
        for stage in self.downsamples:
            x = stage(x, cache)
        x = self.middle[0](x, cache)
        x = self.middle[1](x)
        x = self.middle[2](x, cache)
        return self.head[2](x, cache, norm=self.head[0])


class Decoder(nn.Module):
    """Latents (B, z_dim, T, h, w) -> patchified video (B, 12, T', 8h, 8w), one latent frame at a time."""

    def __init__(self, cfg: VAEConfig):
        super().__init__()
        mult = cfg.dim_mult
        dims = [cfg.dec_dim * m for m in (mult[-1], *mult[::-1])]  # rule 4: dec_dim * [4, 4, 4, 2, 1]
        temporal = cfg.temporal_downsample[::-1]
        n = len(mult)
        self.conv1 = CausalConv3d(cfg.z_dim, dims[0], 3, padding=1)
        d = dims[0]
        self.middle = nn.Sequential(ResidualBlock(d, d), AttentionBlock(d), ResidualBlock(d, d))
        self.upsamples = nn.Sequential(*[
            UpBlock(dims[i], dims[i + 1], cfg.num_res_blocks,
                    temporal=i < len(temporal) and temporal[i], spatial=i != n - 1)
            for i in range(n)
        ])
        self.head = nn.Sequential(RMSNorm(dims[-1]), nn.SiLU(), CausalConv3d(dims[-1], 3 * PATCH**2, 3, padding=1))

    def forward(self, x: torch.Tensor, cache: FeatureCache, first_chunk: bool) -> torch.Tensor:
        x = self.conv1(x, cache)
        x = self.middle[0](x, cache)
        x = self.middle[1](x)
        x = self.middle[2](x, cache)
        for stage in self.upsamples:
            x = stage(x, cache, first_chunk)
        return self.head[2](x, cache, norm=self.head[0])


def patchify(x: torch.Tensor) -> torch.Tensor:
    """(B, C, T, H, W) -> (B, 4C, T, H/2, W/2); channel c*4 + w_off*2 + h_off (not pixel_unshuffle's order)."""
    b, c, t, h, w = x.shape
    x = x.reshape(b, c, t, h // PATCH, PATCH, w // PATCH, PATCH)  # (B, C, T, H', h_off, W', w_off)
    x = x.permute(0, 1, 6, 4, 2, 3, 5)  # (B, C, w_off, h_off, T, H', W')
    return x.reshape(b, c * PATCH**2, t, h // PATCH, w // PATCH)


def unpatchify(x: torch.Tensor) -> torch.Tensor:
    """The exact inverse of `patchify`: (B, 4C, T, H, W) -> (B, C, T, 2H, 2W)."""
    b, c4, t, h, w = x.shape
    c = c4 // PATCH**2
    x = x.reshape(b, c, PATCH, PATCH, t, h, w)  # (B, C, w_off, h_off, T, H, W)
    x = x.permute(0, 1, 4, 5, 3, 6, 2)  # (B, C, T, H, h_off, W, w_off)
    return x.reshape(b, c, t, h * PATCH, w * PATCH)


class WanVAE(nn.Module):
    """The Wan2.2 VAE; with `decoder=False` only the encode side (`encoder.*`, `conv1.*`) exists."""

    def __init__(self, cfg: VAEConfig, decoder: bool = True):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.conv1 = CausalConv3d(2 * cfg.z_dim, 2 * cfg.z_dim, 1)  # quant conv: [mu, log_var]
        if decoder:
            self.conv2 = CausalConv3d(cfg.z_dim, cfg.z_dim, 1)  # post-quant conv
            self.decoder = Decoder(cfg)
        self._stats: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}
        # Activation layout; None picks channels_last_3d for 16-bit weights (oneDNN/cuDNN bf16 convs want NDHWC:
        # 1.6x the contiguous encode on an AMX CPU) and on CPU (float32 runs frame-wise conv2d, see `conv3d`:
        # the frames of a channels-last activation are a channels-last batch view), contiguous for float32 on GPU.
        self.memory_format: torch.memory_format | None = None

    def compile_norms(self) -> None:
        """Fuse every RMS_norm (+ SiLU) into one kernel with torch.compile (dynamic shapes; needs a C++ compiler
        on CPU, triton on CUDA). Eager is the default; the first calls after this compile (seconds each)."""
        log.info("compiling the VAE's RMS_norm kernels (first calls take seconds)")
        fused = torch.compile(rms_norm, dynamic=True)
        for m in self.modules():
            if isinstance(m, RMSNorm):
                m.impl = fused

    def activation_format(self, dtype: torch.dtype) -> torch.memory_format:
        if self.memory_format is not None:
            return self.memory_format
        on_gpu = self.conv1.weight.device.type != "cpu"
        return torch.contiguous_format if dtype == torch.float32 and on_gpu else torch.channels_last_3d

    @property
    def has_decoder(self) -> bool:
        return hasattr(self, "decoder")

    def latent_stats(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, 1/std), each float32 (1, z_dim, 1, 1, 1) on `device`, made from the config on first use."""
        device = torch.device(device)
        if device not in self._stats:
            mean = torch.tensor(self.cfg.latents_mean, dtype=torch.float32, device=device)
            inv_std = 1.0 / torch.tensor(self.cfg.latents_std, dtype=torch.float32, device=device)
            self._stats[device] = (mean.view(1, -1, 1, 1, 1), inv_std.view(1, -1, 1, 1, 1))
        return self._stats[device]

    @property
    def dtype(self) -> torch.dtype:
        return self.encoder.conv1.weight.dtype

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """video (B, 3, T = 1+4k, H, W) in [-1, 1] -> normalized latents float32 (B, z_dim, 1+k, H/16, W/16)."""
        self._check_video(video)
        return self.encode_patches(patchify(video.to(self.dtype)))  # (B, 12, T, H/2, W/2)

    @torch.no_grad()
    def encode_patches(self, x: torch.Tensor) -> torch.Tensor:
        """`encode` from the patchified clip (B, 12, T = 1+4k, H/2, W/2) in the VAE's dtype (any layout), as
        `patchify` orders it (`preprocess.reference_patches` builds it straight from uint8 frames)."""
        tau = self.cfg.temporal_stride
        cell = self.cfg.spatial_stride // PATCH
        require(x.ndim == 5 and x.shape[1] == 3 * PATCH**2 and (x.shape[2] - 1) % tau == 0
                and x.shape[3] % cell == 0 and x.shape[4] % cell == 0,
                f"patches must be (B, {3 * PATCH**2}, 1 + {tau}k, H/2, W/2) with H/2, W/2 multiples of {cell}, "
                f"got {tuple(x.shape)}")
        mu = self.encode_mu(x)
        mean, inv_std = self.latent_stats(mu.device)
        z = (mu.float() - mean) * inv_std
        require(z.shape[2] == 1 + (x.shape[2] - 1) // tau, f"a clip of 1 + {tau}k frames gives 1 + k latents")
        return z.contiguous()

    def encode_mu(self, x: torch.Tensor) -> torch.Tensor:
        """The chunked encoder on patches (B, 12, T, H/2, W/2) -> unnormalized mu (B, z_dim, 1+k, H/16, W/16), with
        gradients when enabled (`encode_patches` is this, normalized, without them)."""
        tau = self.cfg.temporal_stride
        x = x.to(self.dtype).contiguous(memory_format=self.activation_format(self.dtype))
        t = x.shape[2]
        cache = FeatureCache()
        # Frame 0 alone, then chunks of `tau` frames, all through one cache (wan22.md 2.4).
        starts = list(range(1, t, tau))
        cache.final = not starts
        outs = [self.encoder(x[:, :, :1], cache)]
        for s in starts:
            cache.final = s == starts[-1]
            outs.append(self.encoder(x[:, :, s:s + tau], cache))
        out = torch.cat(outs, 2)  # (B, 2*z_dim, 1+k, H/16, W/16)
        return self.conv1(out)[:, :self.cfg.z_dim]

    @torch.no_grad()
    def decode(self, z: torch.Tensor, clamp: bool = True) -> torch.Tensor:
        """normalized latents (B, z_dim, T, h, w) -> video float32 (B, 3, 1+4(T-1), 16h, 16w), clamped to [-1, 1]."""
        if not self.has_decoder:
            raise RuntimeError("this WanVAE was built without its decoder (decoder=False)")
        if z.ndim != 5 or z.shape[1] != self.cfg.z_dim:
            raise ValueError(f"latents must be (B, {self.cfg.z_dim}, T, h, w), got {tuple(z.shape)}")
        mean, inv_std = self.latent_stats(z.device)
        weight = self.conv2.weight
        x = (z.float() / inv_std + mean).to(weight.dtype)  # rule 10: divide by the stored 1/std
        x = self.conv2(x.contiguous(memory_format=self.activation_format(weight.dtype)))
        cache = FeatureCache()
        outs = []
        for i in range(x.shape[2]):
            cache.final = i == x.shape[2] - 1
            outs.append(self.decoder(x[:, :, i:i + 1], cache, first_chunk=i == 0))
        video = unpatchify(torch.cat(outs, 2)).float()  # (B, 3, 1+4(T-1), H, W)
        return video.clamp_(-1.0, 1.0) if clamp else video

    def _check_video(self, video: torch.Tensor) -> None:
        if video.ndim != 5 or video.shape[1] != 3:
            raise ValueError(f"video must be (B, 3, T, H, W), got {tuple(video.shape)}")
        t, h, w = video.shape[2:]
        tau, s = self.cfg.temporal_stride, self.cfg.spatial_stride
        if (t - 1) % tau != 0:
            raise ValueError(
                f"video has {t} frames; the causal VAE needs 1 + {tau}k frames (1, {1 + tau}, {1 + 2 * tau}, ...)")
        if h % s or w % s:
            raise ValueError(f"video height and width must be multiples of {s}, got {h}x{w}")


def _split_taps(x: torch.Tensor) -> bool:
    """Whether a causal conv on x runs as one (1, k, k) conv per time tap: 16-bit on CPU (see SPLIT_TAPS_CHANNELS)."""
    return x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float16)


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
