"""Wan2.2 VAE: official key layout, causal chunked encoding, decode frame counts, patchify order, precision."""

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from planner_service import kernels
from planner_service.config import VAEConfig
from planner_service.kernels import build as kernel_build
from planner_service.kernels import vae as kernel_vae
from planner_service.kernels.vae import rms_norm_rows
from planner_service.model.vae import WanVAE, patchify, unpatchify
from planner_service.model.vae_layers import (AttentionBlock, AvgDown3D, CausalConv3d, DupUp3D, FeatureCache,
                                              _pad_right_bottom, rms_norm)

FIXTURE = Path(__file__).parent / "fixtures" / "wan22_vae_keys.json"
TINY = VAEConfig(dim=8, dec_dim=8)
DECODE_PREFIXES = ("decoder.", "conv2.")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny convs run faster on one thread than on two contended ones (OpenMP barriers on a shared CPU)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def with_kernels(module):
    """The module with the kernels' forms installed (frame-wise float32 convs, oneDNN's conv + add, split taps,
    blocked norms): what serving runs."""
    kernels.install(module)
    return module


@pytest.fixture(scope="module")
def vae():
    torch.manual_seed(0)
    model = WanVAE(TINY).eval()
    with torch.no_grad():  # non-trivial gammas, so every norm matters
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.uniform_(0.5, 1.5)
    return with_kernels(model)


def _video(t, h=32, w=64, b=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, t, h, w, generator=g) * 2 - 1


def _shapes(module):
    return {k: list(v.shape) for k, v in module.state_dict().items()}


def test_full_config_on_meta_has_exactly_the_official_keys_and_shapes():
    with torch.device("meta"):
        model = WanVAE(VAEConfig())
    expected = json.loads(FIXTURE.read_text())
    assert len(expected) == 196
    assert _shapes(model) == expected
    assert list(model.buffers()) == []


def test_encoder_only_drops_exactly_the_decode_side_keys():
    with torch.device("meta"):
        full, enc = WanVAE(VAEConfig()), WanVAE(VAEConfig(), decoder=False)
    decode_side = {k for k in _shapes(full) if k.startswith(DECODE_PREFIXES)}
    assert decode_side and set(_shapes(enc)) == set(_shapes(full)) - decode_side
    with pytest.raises(RuntimeError, match="decoder"):
        enc.decode(torch.zeros(1, 48, 1, 1, 1, device="meta"))


def test_meta_build_then_assign_load_encodes_like_the_source_model(vae):
    with torch.device("meta"):
        loaded = WanVAE(TINY)
    loaded.load_state_dict(vae.state_dict(), strict=True, assign=True)
    loaded = with_kernels(loaded.to("cpu"))  # the fixture's forms
    x = _video(5)
    assert torch.equal(loaded.encode(x), vae.encode(x))


def test_patchify_channel_order_is_c4_plus_wcol2_plus_hrow():
    x = torch.randn(2, 3, 2, 6, 8)
    p = patchify(x)
    assert p.shape == (2, 12, 2, 3, 4)
    for c in range(3):
        for w_off in range(2):
            for h_off in range(2):
                assert torch.equal(p[:, c * 4 + w_off * 2 + h_off], x[:, c, :, h_off::2, w_off::2])
    assert torch.equal(unpatchify(p), x)


def test_unpatchify_inverts_patchify_both_ways():
    z = torch.randn(1, 12, 3, 4, 5)
    assert torch.equal(patchify(unpatchify(z)), z)


def test_dupup_is_the_exact_inverse_layout_of_avgdown():
    x = torch.randn(1, 4, 4, 6, 8)
    down = AvgDown3D(4, 32, factor_t=2, factor_s=2)  # group 1: pure space/time-to-depth
    up = DupUp3D(32, 4, factor_t=2, factor_s=2)  # 1 repeat: pure depth-to-space/time
    assert down(x).shape == (1, 32, 2, 3, 4)
    assert torch.equal(up(down(x), first_chunk=False), x)


def test_avgdown_output_channel_o_averages_channel_o_div_2_at_time_offset_o_mod_2():
    x = torch.randn(1, 3, 4, 6, 8)
    y = AvgDown3D(3, 6, factor_t=2, factor_s=2)(x)
    for o in range(6):
        ref = F.avg_pool2d(x[0, o // 2, o % 2::2], 2)
        torch.testing.assert_close(y[0, o], ref)


@pytest.mark.parametrize("form", ["kernels", "kernels without oneDNN's add", "plain"])
@pytest.mark.parametrize("chunks", [[1, 4, 4], [1, 1, 1, 1, 1, 1, 1, 1, 1], [2, 3, 4], [9]])
def test_causal_conv_fed_in_chunks_with_cache_equals_one_causal_conv_over_the_sequence(monkeypatch, chunks, form):
    # (the capability probe patched: a torch built without oneDNN's conv + add)
    monkeypatch.setattr(kernel_vae, "ONEDNN_CONV_ADD", form == "kernels" and kernel_vae.ONEDNN_CONV_ADD)
    torch.manual_seed(0)
    conv = CausalConv3d(4, 5, 3, padding=1)
    if form != "plain":
        with_kernels(conv)
    x = torch.randn(1, 4, sum(chunks), 6, 7)
    # Reference: 2 zero frames in front only, 1 pixel on every spatial side, one conv over all frames.
    ref = F.conv3d(F.pad(x, (1, 1, 1, 1, 2, 0)), conv.weight, conv.bias)
    cache, outs, start = FeatureCache(), [], 0
    with torch.no_grad():  # inference: the oneDNN add where it is built in
        for n in chunks:
            outs.append(conv(x[:, :, start:start + n], cache))
            start += n
    torch.testing.assert_close(torch.cat(outs, 2), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("batch", [1, 2])
def test_causal_conv_with_a_residual_is_the_conv_plus_the_residual_in_every_chunk(batch):
    torch.manual_seed(0)
    conv = with_kernels(CausalConv3d(4, 5, 3, padding=1))
    x = torch.randn(batch, 4, 5, 6, 7).contiguous(memory_format=torch.channels_last_3d)
    res = torch.randn(batch, 5, 5, 6, 7).contiguous(memory_format=torch.channels_last_3d)
    ref = F.conv3d(F.pad(x, (1, 1, 1, 1, 2, 0)), conv.weight, conv.bias) + res
    cache = FeatureCache()
    with torch.no_grad():
        first = conv(x[:, :, :1], cache, residual=res[:, :, :1])
        rest = conv(x[:, :, 1:], cache, residual=res[:, :, 1:])
    torch.testing.assert_close(torch.cat([first, rest], 2), ref, rtol=1e-5, atol=1e-5)
    assert rest.is_contiguous(memory_format=torch.channels_last_3d)


def test_float32_causal_conv_with_a_residual_has_the_gradients_of_the_3d_conv():
    torch.manual_seed(0)
    conv = with_kernels(CausalConv3d(4, 5, 3, padding=1))
    x = torch.randn(1, 4, 5, 6, 7, requires_grad=True)
    res = torch.randn(1, 5, 5, 6, 7, requires_grad=True)
    grads = []
    for run in ("frame-wise", "reference"):
        if run == "frame-wise":
            cache = FeatureCache()
            y = torch.cat([conv(x[:, :, :1], cache, residual=res[:, :, :1]),
                           conv(x[:, :, 1:], cache, residual=res[:, :, 1:])], 2)
        else:
            y = F.conv3d(F.pad(x, (1, 1, 1, 1, 2, 0)), conv.weight, conv.bias) + res
        grads.append(torch.autograd.grad((y * y).sum(), [x, res, conv.weight, conv.bias]))
    for got, want in zip(*grads):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_causal_conv_as_a_sum_over_time_taps_equals_the_3d_conv():
    torch.manual_seed(0)
    conv = with_kernels(CausalConv3d(6, 5, 3, padding=1))
    frames = torch.randn(1, 6, 5, 4, 7)
    ref = F.conv3d(frames, conv.weight, conv.bias, padding=(0, 1, 1))
    torch.testing.assert_close(conv.tap_sum(frames, conv.weight), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kernel, stride, padding, batch, frames", [
    ((3, 3, 3), 1, (0, 1, 1), 1, 5),  # the residual convs
    ((2, 3, 3), 1, (0, 1, 1), 1, 2),  # one zero tap skipped
    ((3, 1, 1), (2, 1, 1), 0, 1, 5),  # the temporal downsample
    ((1, 3, 3), (1, 2, 2), 0, 2, 3),  # the spatial downsample, two clips
    ((1, 1, 1), 1, 0, 2, 4),  # a shortcut
])
def test_framewise_float32_conv_equals_conv3d_and_keeps_channels_last(kernel, stride, padding, batch, frames):
    torch.manual_seed(0)
    x = torch.randn(batch, 6, frames, 9, 10).contiguous(memory_format=torch.channels_last_3d)
    w, b = torch.randn(5, 6, *kernel), torch.randn(5)
    ref = F.conv3d(x, w, b, stride, padding)
    out = kernel_vae.conv3d(x, w, b, stride, padding)  # one conv2d per time tap over the frames
    assert out.shape == ref.shape and out.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(kernel_vae.conv3d(x.contiguous(), w, b, stride, padding), ref, rtol=1e-5, atol=1e-5)


def test_wide_bf16_causal_conv_on_cpu_matches_float32_reference():
    torch.manual_seed(0)
    conv = with_kernels(CausalConv3d(512, 4, 3, padding=1))  # wide enough to take the per-tap path in bf16 on CPU
    x = torch.randn(1, 512, 5, 3, 4)
    ref = F.conv3d(F.pad(x, (1, 1, 1, 1, 2, 0)), conv.weight, conv.bias)
    cache = FeatureCache()
    half = conv.to(torch.bfloat16)
    out = torch.cat([half(x[:, :, :1].bfloat16(), cache), half(x[:, :, 1:].bfloat16(), cache)], 2).float()
    assert (out - ref).abs().max() / ref.abs().max() < 0.02


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])  # float32 runs in the output block itself
@pytest.mark.parametrize("silu,prefix_frames,batch", [(True, 2, 1), (False, 0, 2), (True, 1, 2)])
def test_row_blocked_norm_equals_the_reference_norm(silu, prefix_frames, batch, dtype):
    torch.manual_seed(0)
    cl = torch.channels_last_3d
    x = torch.randn(batch, 24, 3, 5, 6).to(dtype).contiguous(memory_format=cl)
    g = torch.rand(24, 1, 1, 1) + 0.5
    prefix = torch.randn(batch, 24, prefix_frames, 5, 6).to(dtype) if prefix_frames else None
    out = rms_norm_rows(x, g, silu, prefix, block=7 * 24)  # 24 channels: 7 rows a block, a ragged last block
    assert out.is_contiguous(memory_format=cl)
    want = rms_norm(x, g, silu, prefix)
    if dtype == torch.bfloat16:
        assert torch.equal(out, want)
    elif kernel_build.available():  # float32 on an AVX2 CPU: the hand-written kernel's one pass, to float32 rounding
        torch.testing.assert_close(out, want, rtol=2e-6, atol=1e-7)
    else:  # float32 SiLU's vectorized loop ends each block with a tail that rounds its last bit differently
        torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-7)
        assert torch.equal(out, want) or silu
    assert torch.equal(rms_norm_rows(x.contiguous(), g, silu, prefix), rms_norm(x.contiguous(), g, silu, prefix))


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last_3d])
def test_downsample_padding_is_f_pad_in_the_inputs_layout(layout):
    x = torch.randn(2, 8, 3, 5, 6).contiguous(memory_format=layout) + 1  # no zeros of its own
    out = _pad_right_bottom(x)
    assert torch.equal(out, F.pad(x, (0, 1, 0, 1))) and out.is_contiguous(memory_format=layout)


def test_attention_block_equals_single_head_attention_over_each_frame():
    torch.manual_seed(0)
    blk = AttentionBlock(16).eval()
    with torch.no_grad():
        blk.norm.gamma.uniform_(0.5, 1.5)
    x = torch.randn(2, 16, 3, 4, 5)
    y = x.transpose(1, 2).reshape(6, 16, 4, 5)  # (B*T, C, H, W)
    n = y / y.norm(dim=1, keepdim=True).clamp_min(1e-12) * 16**0.5 * blk.norm.gamma
    q, k, v = blk.to_qkv(n).flatten(2).transpose(1, 2).chunk(3, dim=-1)  # each (B*T, HW, C)
    a = torch.softmax(q @ k.transpose(1, 2) / 16**0.5, dim=-1) @ v
    ref = x + blk.proj(a.transpose(1, 2).reshape(6, 16, 4, 5)).reshape(2, 3, 16, 4, 5).transpose(1, 2)
    with torch.no_grad():
        torch.testing.assert_close(blk(x), ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(blk(x.contiguous(memory_format=torch.channels_last_3d)), ref, rtol=1e-5, atol=1e-5)


def test_latent_0_equals_encoding_frame_0_alone(vae):
    x = _video(9)
    torch.testing.assert_close(vae.encode(x)[:, :, :1], vae.encode(x[:, :, :1]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("k", [0, 1])
def test_changing_frames_after_4k_leaves_latents_0_to_k_unchanged(vae, k):
    x = _video(9)
    y = x.clone()
    y[:, :, 4 * k + 1:] = _video(8 - 4 * k, seed=2)
    zx, zy = vae.encode(x), vae.encode(y)
    assert torch.equal(zx[:, :, :k + 1], zy[:, :, :k + 1])
    assert (zx[:, :, k + 1:] - zy[:, :, k + 1:]).abs().max() > 1e-3


def test_chunked_encode_equals_one_pass_over_frames_after_frame_0(vae):
    """With the cache, frames 1..8 in one encoder call give the same latents as the official 4-frame chunks,
    and encode() applies conv1, keeps mu and normalizes with the config's 48 constants."""
    x = _video(9)
    cache = FeatureCache()
    p = patchify(x)
    h = torch.cat([vae.encoder(p[:, :, :1], cache), vae.encoder(p[:, :, 1:], cache)], 2)
    mu = vae.conv1(h)[:, :TINY.z_dim]
    mean = torch.tensor(TINY.latents_mean).view(1, -1, 1, 1, 1)
    std = torch.tensor(TINY.latents_std).view(1, -1, 1, 1, 1)
    z = vae.encode(x)
    assert z.shape == (1, 48, 3, 2, 4) and z.dtype == torch.float32
    torch.testing.assert_close(z, (mu - mean) / std, rtol=1e-5, atol=1e-5)


def test_two_encodes_in_a_row_give_the_same_latents(vae):
    x = _video(5, b=2)
    assert torch.equal(vae.encode(x), vae.encode(x))


@pytest.mark.parametrize("t", [2, 3, 4, 6, 8])
def test_encode_refuses_a_frame_count_not_1_plus_4k(vae, t):
    with pytest.raises(ValueError, match=f"{t} frames"):
        vae.encode(_video(t))


@pytest.mark.parametrize("shape", [(1, 3, 5, 24, 64), (1, 3, 5, 32, 40), (1, 4, 5, 32, 64), (3, 5, 32, 64)])
def test_encode_refuses_bad_sizes_and_channels(vae, shape):
    with pytest.raises(ValueError):
        vae.encode(torch.zeros(shape))


@pytest.mark.parametrize("t_lat", [1, 2, 3])
def test_decode_gives_1_plus_4_frames_per_further_latent(vae, t_lat):
    z = torch.randn(1, 48, t_lat, 2, 4)
    out = vae.decode(z)
    assert out.shape == (1, 3, 1 + 4 * (t_lat - 1), 32, 64)
    assert out.abs().max() <= 1.0


def test_decode_clamps_to_unit_range_unless_told_not_to(vae):
    shifted = WanVAE(TINY).eval()
    sd = vae.state_dict()
    sd["decoder.head.2.bias"] = sd["decoder.head.2.bias"] + 3.0  # push the output beyond [-1, 1]
    shifted.load_state_dict(sd)
    z = torch.randn(1, 48, 2, 2, 4)
    raw = shifted.decode(z, clamp=False)
    assert raw.max() > 1.0
    assert torch.equal(shifted.decode(z), raw.clamp(-1.0, 1.0))


def test_decoded_frames_depend_only_on_earlier_latents(vae):
    z = torch.randn(1, 48, 3, 2, 4)
    full = vae.decode(z, clamp=False)  # latent frames 1 + 2 -> video frames 1 + 4 + 4
    for kept, frames in ((1, 1), (2, 5)):
        changed = z.clone()
        changed[:, :, kept:] = 3 * torch.randn_like(changed[:, :, kept:])
        other = vae.decode(changed, clamp=False)
        assert torch.equal(other[:, :, :frames], full[:, :, :frames])  # later latents never reach earlier frames
        assert not torch.allclose(other[:, :, frames:], full[:, :, frames:], atol=1e-2)
        # A shorter clip runs other conv shapes: the same frames within float32 rounding (not bitwise on AVX2).
        torch.testing.assert_close(vae.decode(z[:, :, :kept], clamp=False), full[:, :, :frames], rtol=0, atol=1e-5)


def test_bf16_encode_is_close_to_fp32(vae):
    x = _video(5)
    ref = vae.encode(x)
    half = WanVAE(TINY).eval()
    half.load_state_dict(vae.state_dict())
    out = half.to(torch.bfloat16).encode(x)
    assert out.dtype == torch.float32
    err = (out - ref).abs().max() / ref.abs().max()
    assert err < 0.03, f"bf16 relative max error {err:.4f}"


def test_channels_last_layout_gives_the_same_latents_and_video(vae):
    x = _video(5)
    z = vae.encode(x)
    y = vae.decode(z, clamp=False)
    try:
        vae.memory_format = torch.channels_last_3d
        torch.testing.assert_close(vae.encode(x), z, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(vae.decode(z, clamp=False), y, rtol=1e-5, atol=1e-5)
    finally:
        vae.memory_format = None


@pytest.mark.slow
def test_compiled_norms_give_the_same_latents_as_eager():
    torch.manual_seed(0)
    model = WanVAE(TINY, decoder=False).eval()
    x = _video(5)
    eager = model.encode(x)
    model.compile_norms()
    torch.testing.assert_close(model.encode(x), eager, rtol=1e-5, atol=1e-5)
