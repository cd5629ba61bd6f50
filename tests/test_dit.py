"""Wan2.2 DiT: official key names, embeddings, RoPE, patchify, and the plain video forward against a
straightforward reference written from the spec (complex float64 RoPE, per-token time MLP, padded sequence)."""

import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from planner_service.config import ConfigError, DiTConfig, preset
from planner_service import kernels
from planner_service.kernels import linear as kernel_linear
from planner_service.kernels.linear import KernelLinear, gelu_tanh_, linear_gelu, onednn_bf16, pack_linear
from planner_service.model.dit import (
    WanDiT, apply_rope, grid_positions, rope_inv_freqs, rope_tables, sinusoidal_embedding)
from planner_service.model.sv_wam import init_weights

FIXTURES = Path(__file__).parent / "fixtures"
TINY = DiTConfig(dim=64, ffn_dim=96, num_heads=2, num_layers=2, in_dim=8, out_dim=8, text_len=10, text_dim=24)


def tiny_dit(seed=0, video_head=True):
    with torch.device("meta"):
        model = WanDiT(TINY, video_head=video_head)
    return init_weights(model, seed).eval()


def test_5b_preset_has_exactly_the_official_keys_and_shapes():
    expected = json.loads((FIXTURES / "wan22_dit_5b_keys.json").read_text())
    with torch.device("meta"):
        model = WanDiT(preset("wan2.2-ti2v-5b").dit)
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert len(expected) == 825
    assert got == expected
    assert sum(v.numel() for v in model.state_dict().values()) == 4_999_787_712


def test_official_config_json_maps_onto_the_config():
    official = {"_class_name": "WanModel", "dim": 3072, "eps": 1e-06, "ffn_dim": 14336, "freq_dim": 256,
                "in_dim": 48, "model_type": "ti2v", "num_heads": 24, "num_layers": 30, "out_dim": 48, "text_len": 512}
    assert DiTConfig.from_official(official) == preset("wan2.2-ti2v-5b").dit


def test_video_head_false_drops_exactly_the_head_keys():
    with torch.device("meta"):
        full, deployed = WanDiT(TINY).state_dict(), WanDiT(TINY, video_head=False).state_dict()
    assert set(full) - set(deployed) == {"head.head.weight", "head.head.bias", "head.modulation"}


def test_sinusoid_is_cos_first_and_takes_the_raw_timestep():
    emb = sinusoidal_embedding(torch.tensor([0.0, 500.0]), 256)
    assert torch.equal(emb[0], torch.cat([torch.ones(128), torch.zeros(128)]))
    w = 10000.0 ** (-torch.arange(128, dtype=torch.float64) / 128)
    assert torch.allclose(emb[1, :128].double(), torch.cos(500.0 * w), atol=1e-6)
    assert torch.allclose(emb[1, 128:].double(), torch.sin(500.0 * w), atol=1e-6)


def test_rope_axis_split_matches_wan():
    assert preset("wan2.2-ti2v-5b").dit.rope_axis_dims == (44, 42, 42)
    assert DiTConfig(dim=64, num_heads=2).rope_axis_dims == (12, 10, 10)


def test_rope_rotates_interleaved_pairs_by_frame_row_column_angles():
    cfg = preset("wan2.2-ti2v-5b").dit
    freqs = rope_tables(cfg, torch.tensor([[3, 5, 7]]))
    fr, hr, wr = rope_inv_freqs(cfg)
    angles = torch.cat([3 * fr, 5 * hr, 7 * wr]).float()
    assert torch.allclose(freqs[0].real, torch.cos(angles), atol=1e-6)
    assert torch.allclose(freqs[0].imag, torch.sin(angles), atol=1e-6)
    x = torch.zeros(1, 1, 1, 128)
    x[..., 0] = 1.0  # the first pair (dims 0, 1) rotates with the frame angle 3 * theta^0 = 3 rad
    y = apply_rope(x, freqs)
    assert torch.allclose(y[0, 0, 0, :2], torch.tensor([math.cos(3.0), math.sin(3.0)]), atol=1e-6)
    assert y[0, 0, 0, 2:].abs().max() == 0


def test_rope_is_a_rotation_whose_scores_depend_only_on_relative_position():
    cfg = TINY
    q, k = torch.randn(1, 1, 1, cfg.head_dim), torch.randn(1, 1, 1, cfg.head_dim)
    pos = torch.tensor([[1, 2, 3], [4, 6, 8], [0, 0, 0], [3, 4, 5]])  # pairs with equal offsets (3, 4, 5)
    freqs = rope_tables(cfg, pos)

    def at(x, i):
        return apply_rope(x, freqs[i:i + 1])

    assert torch.allclose(at(q, 0).norm(), q.norm(), atol=1e-5)
    assert torch.equal(at(q, 2), q)  # position (0, 0, 0) is the identity
    s1 = (at(q, 1) * at(k, 0)).sum()
    s2 = (at(q, 3) * at(k, 2)).sum()
    assert torch.allclose(s1, s2, atol=1e-5)


def test_unpatchify_reads_tokens_as_pt_ph_pw_c_with_c_fastest():
    model = tiny_dit()
    f, h, w, c = 2, 3, 4, TINY.out_dim
    tokens = torch.randn(1, f * h * w, 4 * c)
    out = model.unpatchify(tokens, (f, h, w))
    assert out.shape == (1, c, f, 2 * h, 2 * w)
    for (fi, i, j, a, b, ci) in [(0, 0, 0, 0, 0, 0), (1, 2, 3, 1, 0, 5), (0, 1, 2, 0, 1, 7), (1, 0, 1, 1, 1, 3)]:
        token = tokens[0, (fi * h + i) * w + j]
        assert out[0, ci, fi, 2 * i + a, 2 * j + b] == token[(a * 2 + b) * c + ci]


def test_patchify_flattens_tokens_in_frame_row_column_order():
    model = tiny_dit()
    lat = torch.randn(1, TINY.in_dim, 2, 6, 8)
    tokens, grid = model.patchify(lat)
    assert grid == (2, 3, 4) and tokens.shape == (1, 24, TINY.dim)
    conv = model.patch_embedding
    patch = lat[:, :, 1, 2:4, 4:6]  # frame 1, token row 1, token column 2
    expected = torch.einsum("bchw,dchw->bd", patch, conv.weight[:, :, 0]) + conv.bias
    assert torch.allclose(tokens[0, (1 * 3 + 1) * 4 + 2], expected[0], atol=1e-5)


def reference_forward(model: WanDiT, latents, timesteps, context, pad_to: int):
    """The Wan2.2 forward as the spec states it, written plainly: tokens zero-padded to pad_to with key masking,
    per-token time MLP, complex float64 RoPE, context zero-padded before the text embedding."""
    cfg = model.cfg
    b = latents.shape[0]
    x = model.patch_embedding(latents)
    f, h, w = x.shape[2:]
    x = x.flatten(2).transpose(1, 2)
    n = x.shape[1]
    x = torch.cat([x, x.new_zeros(b, pad_to - n, cfg.dim)], 1)
    t = torch.cat([timesteps, timesteps[:, -1:].expand(b, pad_to - n)], 1)
    e = model.time_embedding(sinusoidal_embedding(t, cfg.freq_dim))
    e0 = model.time_projection(e).unflatten(2, (6, cfg.dim))
    ctx = model.text_embedding(F.pad(context, (0, 0, 0, cfg.text_len - context.shape[1])))
    fr, hr, wr = rope_inv_freqs(cfg)
    pos = grid_positions(f, h, w).double()
    angles = torch.cat([pos[:, 0:1] * fr, pos[:, 1:2] * hr, pos[:, 2:3] * wr], 1)
    freqs = torch.polar(torch.ones_like(angles), angles)  # (n, Dh/2) complex128

    def rope(v):  # (B, L, H, Dh)
        vc = torch.view_as_complex(v[:, :n].double().reshape(b, n, cfg.num_heads, -1, 2))
        rotated = torch.view_as_real(vc * freqs[:, None]).flatten(3).float()
        return torch.cat([rotated, v[:, n:]], 1)

    key_ok = torch.arange(pad_to) < n
    hd = lambda v: v.unflatten(2, (cfg.num_heads, -1))  # noqa: E731
    for blk in model.blocks:
        m = blk.modulation[None] + e0
        sh, sc, g, sh2, sc2, g2 = m.unbind(2)
        y = F.layer_norm(x, (cfg.dim,), eps=cfg.eps) * (1 + sc) + sh
        sa = blk.self_attn
        q, k, v = rope(hd(sa.norm_q(sa.q(y)))), rope(hd(sa.norm_k(sa.k(y)))), hd(sa.v(y))
        att = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                             attn_mask=key_ok[None, :])
        x = x + g * sa.o(att.transpose(1, 2).flatten(2))
        ca = blk.cross_attn
        y = blk.norm3(x)
        q, k, v = hd(ca.norm_q(ca.q(y))), hd(ca.norm_k(ca.k(ctx))), hd(ca.v(ctx))
        att = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        x = x + ca.o(att.transpose(1, 2).flatten(2))
        y = F.layer_norm(x, (cfg.dim,), eps=cfg.eps) * (1 + sc2) + sh2
        x = x + g2 * blk.ffn(y)
    hm = model.head.modulation[None] + e[:, :, None]
    out = model.head.head(F.layer_norm(x, (cfg.dim,), eps=cfg.eps) * (1 + hm[:, :, 1]) + hm[:, :, 0])
    return model.unpatchify(out[:, :n], (f, h, w))


@torch.no_grad()
def test_forward_video_matches_the_plain_reference_with_per_token_timesteps():
    model = tiny_dit(seed=1)
    lat = torch.randn(2, TINY.in_dim, 3, 4, 6)
    n = 3 * 2 * 3
    t = torch.full((2, n), 700.0)
    t[:, :6] = 0.0  # the first latent frame is clean, as in TI2V
    t[1, 6:] = 250.0
    ctx = torch.randn(2, 7, TINY.text_dim)
    got = model.forward_video(lat, t, ctx)
    want = reference_forward(model, lat, t, ctx, pad_to=n + 5)
    assert got.shape == lat.shape
    assert (got - want).abs().max() < 1e-5


@torch.no_grad()
def test_scalar_timesteps_broadcast_to_every_token():
    model = tiny_dit(seed=2)
    lat, ctx = torch.randn(1, TINY.in_dim, 2, 4, 4), torch.randn(1, 3, TINY.text_dim)
    a = model.forward_video(lat, torch.tensor([400.0]), ctx)
    b = model.forward_video(lat, torch.full((1, 8), 400.0), ctx)
    c = model.forward_video(lat, torch.tensor([401.0]), ctx)
    assert torch.equal(a, b)
    assert (a - c).abs().max() > 1e-4


@torch.no_grad()
def test_padded_text_rows_are_attended_like_official():
    model = tiny_dit(seed=3)
    lat, ctx = torch.randn(1, TINY.in_dim, 1, 4, 4), torch.randn(1, 4, TINY.text_dim)
    short = model.forward_video(lat, torch.tensor([300.0]), ctx)
    padded = model.forward_video(lat, torch.tensor([300.0]), F.pad(ctx, (0, 0, 0, TINY.text_len - 4)))
    assert torch.equal(short, padded)
    with pytest.raises(ConfigError, match="text context"):
        model.forward_video(lat, torch.tensor([300.0]), torch.randn(1, TINY.text_len + 1, TINY.text_dim))


@torch.no_grad()
def test_official_named_state_dict_loads_unchanged():
    src = tiny_dit(seed=4)
    with torch.device("meta"):
        dst = WanDiT(TINY)
    dst.load_state_dict(src.state_dict(), strict=True, assign=True)
    lat, ctx = torch.randn(1, TINY.in_dim, 1, 4, 4), torch.randn(1, 2, TINY.text_dim)
    t = torch.tensor([10.0])
    assert torch.equal(dst.forward_video(lat, t, ctx), src.forward_video(lat, t, ctx))


def kernel_layer(n_in: int, n_out: int, c_kernel: bool = True) -> KernelLinear:
    """A Linear with the kernels' forms on, as `kernels.install` sets them."""
    layer = KernelLinear(n_in, n_out)
    layer.c_kernel, layer.onednn = c_kernel, True
    return layer


@torch.no_grad()
def test_fused_qkv_keeps_the_official_state_dict_and_the_official_forward():
    model = tiny_dit(seed=5)
    lat = torch.randn(1, TINY.in_dim, 2, 4, 6)
    t = torch.full((1, 12), 600.0)
    t[:, :6] = 0.0
    ctx = torch.randn(1, 5, TINY.text_dim)
    keys = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    want = reference_forward(model, lat, t, ctx, pad_to=12)
    installed = kernels.install(model, fuse_qkv=True)
    attn = model.blocks[0].self_attn
    assert attn.k.weight.data_ptr() == attn.qkv_weight[TINY.dim:].data_ptr()  # views: no second copy
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == keys
    assert (model.forward_video(lat, t, ctx) - want).abs().max() < 1e-5
    other = tiny_dit(seed=6)
    model.load_state_dict(other.state_dict())  # writes through the views into the fused matrix
    assert (model.forward_video(lat, t, ctx) - other.forward_video(lat, t, ctx)).abs().max() < 1e-5
    installed.uninstall()
    assert getattr(attn, "qkv_weight", None) is None and attn.k.weight.data_ptr() != attn.q.weight.data_ptr()


@torch.no_grad()
def test_fused_ffn_gelu_matches_gelu_after_the_bf16_linear():
    torch.manual_seed(0)
    lin = kernel_layer(64, 256).bfloat16()
    x = torch.randn(3, 12, 64)
    want = F.gelu(lin(x.bfloat16()).float(), approximate="tanh")  # GELU of the float32-rounded-once GEMM
    got = linear_gelu(lin, x).float()
    assert got.shape == want.shape
    assert (got - want).abs().max() <= 0.01 * want.abs().max()  # bf16 rounding, one ulp
    fp32 = lin.float()  # float32 on CPU: the sigmoid form of the same GELU
    torch.testing.assert_close(linear_gelu(fp32, x), F.gelu(fp32(x), approximate="tanh"),
                               rtol=1e-6, atol=1e-6)


def test_sigmoid_form_of_the_tanh_gelu_is_the_same_function_over_the_whole_range(monkeypatch):
    monkeypatch.setattr(kernel_linear, "GELU_BLOCK", 3 * 8)  # 3 rows a block, a ragged last block
    h = torch.cat([torch.linspace(-12, 12, 20001), torch.tensor([0.0, -0.0, -1e4, 1e4, -1e30, 1e30, 3e38])])
    h = h.view(-1, 8)  # (2501, 8)
    want = F.gelu(h.double(), approximate="tanh").float()
    got = gelu_tanh_(h.clone())
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=2e-6, atol=1e-6)


def test_a_packed_linear_gives_bitwise_the_dense_output_and_unpacks_to_the_same_matrix():
    layer = kernel_layer(64, 96).to(torch.bfloat16)
    dense = layer.weight.detach().clone()
    x = torch.randn(2, 12, 64)
    want, want_gelu = layer(x), linear_gelu(layer, x)
    pack_linear(layer)
    assert layer.weight.is_mkldnn == onednn_bf16()  # an AVX2-only CPU keeps it dense
    assert tuple(layer.weight.shape) == (96, 64)
    assert torch.equal(layer(x), want) and torch.equal(linear_gelu(layer, x), want_gelu)
    pack_linear(layer, False)
    assert not layer.weight.is_mkldnn and torch.equal(layer.weight, dense)
    fp32 = kernel_layer(8, 8)
    pack_linear(fp32)
    assert not fp32.weight.is_mkldnn  # float32 weights stay dense


def test_few_rows_against_a_large_float32_weight_run_on_onednn_and_equal_the_torch_linear():
    small_m_onednn = kernel_linear.small_m_onednn
    torch.manual_seed(0)
    big = kernel_layer(1024, 1024, c_kernel=False)  # SMALL_M_WEIGHT elements: the small preset's width
    small = kernel_layer(256, 256)
    step, prefix = torch.randn(1, 12, 1024), torch.randn(1, 100, 1024)
    with torch.no_grad():
        assert small_m_onednn(big.weight, step) == torch.backends.mkldnn.is_available()
        assert not small_m_onednn(big.weight, prefix) and not small_m_onednn(small.weight, step[..., :256])
        assert not small_m_onednn(big.weight.bfloat16(), step.bfloat16())
        torch.testing.assert_close(big(step), F.linear(step, big.weight, big.bias), rtol=1e-5, atol=1e-5)
    assert not small_m_onednn(big.weight, step)  # gradients: torch's linear (oneDNN's kernel has no backward)
    big(step).sum().backward()
    assert big.weight.grad is not None
