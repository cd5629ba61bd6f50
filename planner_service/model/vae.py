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
- Layers (`vae_layers`) and this file are the plain-PyTorch reference; the CPU forms (frame-wise float32 convs,
  oneDNN's conv + add, split taps, blocked and C RMS_norms) are `planner_service.kernels.vae`'s, set on install.
  Activations are channels_last_3d for 16-bit weights and on CPU (`activation_format`); the attention block's
  1x1 convs run as linears on the channels-last token view, so SDPA takes its flash kernel; the last chunk does
  not refill the cache; `compile_norms()` fuses the norms into single kernels with torch.compile.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from planner_service.config import VAEConfig, require
from planner_service.model.vae_layers import (
    AttentionBlock, AvgDown3D, CausalConv3d, Downsample, DupUp3D, FeatureCache, RMSNorm, ResidualBlock, Upsample,
    rms_norm)

log = logging.getLogger(__name__)

PATCH = 2  # the 2x2 space-to-depth before the encoder / after the decoder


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
