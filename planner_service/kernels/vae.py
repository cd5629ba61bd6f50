"""The VAE's CPU forms: frame-wise float32 convs, oneDNN's conv + add, split time taps, blocked and C RMS_norms.

What `install` sets into a `vae.WanVAE` (its plain forward is the reference, F.conv3d and `vae_layers.rms_norm`):
- float32 on CPU, every conv runs frame-wise as conv2d per time tap (`conv3d`; torch has no fast float32 conv3d
  kernel on CPU); a causal conv (`KernelCausalConv3d`) then adds each tap into frame ranges of its output with
  oneDNN's fused add, never building [zeros, cache, chunk], and takes the residual block's shortcut in its last tap;
- 16-bit on CPU, a causal conv with >= SPLIT_TAPS_CHANNELS input channels as one (1, k, k) conv per time tap;
- each RMS_norm + SiLU over L2-sized blocks of pixel rows, or on an AVX2 CPU in float32 one pass of the C kernel
  (`rms_norm_rows`), written straight into the next conv's input.
The same sums as the plain model: bitwise in 16-bit, to float32 rounding in float32 (another summation order).
"""

from __future__ import annotations

import functools
from typing import Any

import torch
import torch.nn.functional as F

from planner_service.config import require
from planner_service.kernels import build, cpu
from planner_service.model import vae_layers
from planner_service.model.vae_layers import CACHE_FRAMES

# oneDNN's 16-bit 3x3x3 conv kernels run at ~0.2 TFLOP/s with >= 512 input channels on 28x336 frames (the
# encoder's last stages, the decoder), ~8x below one (1, 3, 3) conv per time tap; narrower layers are fine.
SPLIT_TAPS_CHANNELS = 512
# Rows x channels per block of the eager RMS_norm: its float32 temporaries (1 MiB) stay in a core's L2.
NORM_BLOCK = 1 << 18


def triple(v: Any) -> tuple[int, int, int]:
    return tuple(v) if isinstance(v, (tuple, list)) else (v, v, v)


def conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride=1, padding=0) -> torch.Tensor:
    """`vae_layers.conv3d` (no time padding: the caller's frames already hold it). float32 on CPU runs as one 2-D
    conv per time tap over the frames instead: torch has no fast float32 conv3d kernel on CPU (an 8-channel 3x3x3
    conv over 4 frames of 112x1344 takes 477 ms, the three channels-last conv2d 17 ms, on a 2-core AVX2 CPU)."""
    if not framewise(x):
        return F.conv3d(x, weight, bias, stride, padding)  # (autocast: the trainer's bf16 convs)
    (st, sh, sw), (pt, ph, pw) = triple(stride), triple(padding)
    require(pt == 0, "a frame-wise conv takes its time padding in the frames")
    kt = weight.shape[2]
    t_out = (x.shape[2] - kt) // st + 1
    out = None
    for k in range(kt):
        taps = frames_2d(x[:, :, k:k + st * (t_out - 1) + 1:st])  # (B*T_out, C, H, W): the input frames of tap k
        if out is None:
            out = conv2d(taps, weight[:, :, k], bias, (ph, pw), stride=(sh, sw))
        else:
            conv2d_add_(out, taps, weight[:, :, k], (ph, pw), stride=(sh, sw))
    b, (c, h, w) = x.shape[0], out.shape[1:]
    return out.view(b, t_out, c, h, w).transpose(1, 2)  # (B, C_out, T_out, H', W'), channels-last


def framewise(x: torch.Tensor) -> bool:
    """Whether convs on x run frame-wise (`conv3d`): float32 on CPU, outside autocast (the trainer's bf16)."""
    return x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


# oneDNN's convolution with a fused add: the in-place form accumulates into its first argument (a frame range of
# the output), the other writes conv + residual; both are the CPU kernels torch.compile uses for conv + add. They
# have no backward, so a conv whose gradients are recorded (the demo VAE's training) adds with add_ instead.
ONEDNN_CONV_ADD = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise_")


def fused_add(*tensors: torch.Tensor | None) -> bool:
    return ONEDNN_CONV_ADD and not (torch.is_grad_enabled()
                                     and any(t is not None and t.requires_grad for t in tensors))


def conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, padding, residual=None,
            stride=(1, 1)) -> torch.Tensor:
    """conv2d(x) + residual (when given), a new tensor."""
    if residual is None:
        return F.conv2d(x, weight, bias, stride, padding)
    if fused_add(x, weight, bias, residual):
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x, residual, weight, bias, list(padding), list(stride), [1, 1], 1, "add", None, None, [], None)
    return F.conv2d(x, weight, bias, stride, padding).add_(residual)


def conv2d_add_(out: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, padding, stride=(1, 1)) -> None:
    """out += conv2d(x, weight), no bias; out is (N, C_out, H', W') channels-last."""
    if fused_add(out, x, weight):
        torch.ops.mkldnn._convolution_pointwise_.binary(
            out, x, weight, None, list(padding), list(stride), [1, 1], 1, "add", None, None, [], None)
    else:
        out.add_(F.conv2d(x, weight, None, stride, padding))


def last_frames(prev: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
    """The last CACHE_FRAMES frames of [prev, x] (fewer if there are fewer), a copy: the next chunk's prefix."""
    if x.shape[2] >= CACHE_FRAMES or prev is None:
        return x[:, :, -CACHE_FRAMES:].clone()
    return torch.cat([prev[:, :, x.shape[2] - CACHE_FRAMES:], x], 2)


def frames_2d(x: torch.Tensor) -> torch.Tensor:
    """(B, C, T, H, W) -> (B*T, C, H, W) channels-last: a view of a channels-last activation's frames (for B = 1
    or all frames; a copy otherwise)."""
    b, c, t, h, w = x.shape
    f = x.transpose(1, 2).reshape(b * t, c, h, w)
    if not f.is_contiguous(memory_format=torch.channels_last):
        return f.contiguous(memory_format=torch.channels_last)
    # The canonical strides: one frame's batch stride can be anything, and conv2d then writes a contiguous output.
    return f.as_strided(f.shape, (h * w * c, 1, w * c, c))


def rms_norm_rows(x: torch.Tensor, g: torch.Tensor, silu: bool, prefix: torch.Tensor | None = None,
                  c_kernel: bool = True, block: int = NORM_BLOCK) -> torch.Tensor:
    """`vae_layers.rms_norm` with the same float32 ops in the same order, run over blocks of pixel rows: bitwise
    equal in 16-bit; in float32 the SiLU's vectorized loop may round the last bit of a block's final elements
    differently.

    For a channels-last x, (B, T, H, W, C) is contiguous, so each block of `block` rows x C channels is one
    slice; its float32 steps stay in cache instead of making five round trips through memory, and the result
    is written straight into the conv input after the prefix frames (no cat). A float32 x's steps run in that
    block of the output itself (no temporary, no copy); a 16-bit x's in a float32 block, rounded once into the
    output. On an AVX2 CPU a float32 x with channels a multiple of 8 takes one pass of the hand-written kernel
    (`cpu.rms_norm_rows`, the same function to float32 rounding, 1.7-1.9x the blocks). Other layouts, and
    calls that need gradients, take `vae_layers.rms_norm`.
    """
    grad = torch.is_grad_enabled() and (x.requires_grad or g.requires_grad)  # its out= ops have no backward
    if grad or x.ndim != 5 or x.device.type != "cpu" or not x.permute(0, 2, 3, 4, 1).is_contiguous():
        return vae_layers.rms_norm(x, g, silu, prefix)
    b, c, t, h, w = x.shape
    rows = x.permute(0, 2, 3, 4, 1)  # (B, T, H, W, C)
    p = 0 if prefix is None else prefix.shape[2]
    out = torch.empty((b, c, p + t, h, w), dtype=x.dtype, device=x.device, memory_format=torch.channels_last_3d)
    if p:
        out[:, :, :p].copy_(prefix)
    out_rows = out.permute(0, 2, 3, 4, 1)  # (B, p + T, H, W, C), contiguous
    kernel = (x.dtype == g.dtype == torch.float32 and c % 8 == 0 and not torch.compiler.is_compiling()
              and c_kernel and build.available())
    for i in range(b if kernel else 0):  # float32 on an AVX2 CPU: one pass of the hand-written kernel
        cpu.rms_norm_rows(rows[i].reshape(-1, c), out_rows[i, p:].reshape(-1, c), g.reshape(c), silu)
    if kernel:
        return out
    g = g.reshape(1, c)
    step = max(1, block // c)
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


def split_taps(x: torch.Tensor) -> bool:
    """Whether a causal conv on x runs as one (1, k, k) conv per time tap: 16-bit on CPU (see SPLIT_TAPS_CHANNELS)."""
    return x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float16)


class KernelCausalConv3d(vae_layers.CausalConv3d):
    """`vae_layers.CausalConv3d` with the CPU forms: frame-wise in float32 (`framewise_conv`), split taps in 16-bit."""

    def forward(self, x: torch.Tensor, cache: vae_layers.FeatureCache | None = None,
                norm: vae_layers.RMSNorm | None = None, residual: torch.Tensor | None = None) -> torch.Tensor:
        if self.time_pad == 0 or not framewise(x):
            return super().forward(x, cache, norm, residual)
        prev = cache.get(self) if cache is not None else None
        frames = x if norm is None else norm(x, silu=True)
        if cache is not None and not cache.final:
            cache[self] = last_frames(prev, frames)
        return self.framewise_conv(prev, frames, residual)

    def causal_conv3d(self, frames: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        if weight.shape[2] > 1 and weight.shape[1] >= SPLIT_TAPS_CHANNELS and split_taps(frames):
            return self.tap_sum(frames, weight)
        return super().causal_conv3d(frames, weight)

    def framewise_conv(self, prev: torch.Tensor | None, x: torch.Tensor, residual: torch.Tensor | None) -> torch.Tensor:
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
            res = None if residual is None else frames_2d(residual[i:i + 1])
            out = conv2d(frames_2d(x[i:i + 1]), weight[:, :, last], self.bias, pad, res, stride)  # (T, C_out, H', W')
            for k in range(last):
                for seg, start in segments:
                    t0, t1 = max(0, start - k), min(t, start - k + seg.shape[2])
                    if t0 < t1:
                        conv2d_add_(out[t0:t1], frames_2d(seg[i:i + 1, :, t0 + k - start:t1 + k - start]),
                                     weight[:, :, k], pad, stride)
            outs.append(out.view(1, t, *out.shape[1:]).transpose(1, 2))
        return outs[0] if len(outs) == 1 else torch.cat(outs)  # (B, C_out, T, H, W), channels-last

    def tap_sum(self, frames: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The same conv as a float32 sum of one (1, k, k) conv per time tap, over shifted frame windows."""
        kt = weight.shape[2]
        t_out = frames.shape[2] - kt + 1
        out = F.conv3d(frames[:, :, :t_out], weight[:, :, :1], self.bias, padding=self.padding).float()
        for k in range(1, kt):
            out += F.conv3d(frames[:, :, k:k + t_out], weight[:, :, k:k + 1], None, padding=self.padding)
        return out.to(frames.dtype)  # (B, C_out, T_out, H, W)




def norm_form(c_kernel: bool):
    """The `vae_layers.RMSNorm.impl` that `install` sets: `rms_norm_rows`, with or without the C kernel."""
    return functools.partial(rms_norm_rows, c_kernel=c_kernel)
