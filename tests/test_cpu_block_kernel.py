"""The C block step of the CPU kernels (kernels/cpu_kernels.c): one call per action step's block, equal to the
Block's own forward to float32 rounding, on float32 and held bf16 weights, and its use by the cached steps."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from planner_service import kernels
from planner_service.checkpoint import load_checkpoint, save_checkpoint
from planner_service.config import DiTConfig, preset
from planner_service.engine import Engine
from planner_service.kernels import cpu
from planner_service.kernels import linear as kernel_linear
from planner_service.kernels.block import block_kernel, block_linears, block_tensors
from planner_service.kernels.linear import KERNEL_ROWS
from planner_service.kernels.vae import rms_norm_rows
from planner_service.model import dit
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import cast_for_inference, held_key
from planner_service.planner import Planner
from test_cpu_kernels import needs_kernel, same_at_every_thread_count


def random_block(dim, heads, ffn, seed):
    """A Block with every tensor drawn (norm weights near 1, modulation small), as a trained one has them."""
    torch.manual_seed(seed)
    block = dit.Block(DiTConfig(dim=dim, ffn_dim=ffn, num_heads=heads, num_layers=1)).eval().requires_grad_(False)
    for name, p in block.named_parameters():
        p.copy_(1 + 0.1 * torch.randn_like(p) if "norm" in name and "weight" in name
                else 0.2 * torch.randn_like(p) if name == "modulation" else torch.randn_like(p) / p.shape[-1] ** 0.5)
    kernels.install(block, fuse=False)  # the kernels' forms (the GELU unfused, as the plain block runs it)
    return block


def block_inputs(block, b, m, e0_b, text_b, keys, seed, merged=False):
    """x (B, M, D), e0 (e0_b, 1, 6, D), a cache (B, H, keys + m + 3, Dh) filled at rows [0, keys), a prompt's K/V
    (merged: 7 distinct rows, the last standing for 13 repeats, as `dit.distinct_rows` gives a padded prompt)."""
    g = torch.Generator().manual_seed(seed)
    d, h = block.norm1.normalized_shape[0], block.self_attn.num_heads
    x, e0 = torch.randn(b, m, d, generator=g), 0.5 * torch.randn(e0_b, 1, 6, d, generator=g)
    k_buf, v_buf = (torch.randn(b, h, keys + m + 3, d // h, generator=g) for _ in range(2))
    with torch.no_grad():
        text_kv = block.cross_attn.kv(torch.randn(text_b, 7 if merged else 20, d, generator=g))
    if merged:
        text_kv = text_kv._replace(log_count=torch.tensor([0.0] * 6 + [13.0]).log())
    return x, e0, k_buf, v_buf, text_kv


def run_block(block, x, e0, k_buf, v_buf, text_kv, start):
    return block(x, e0, None, text_kv, cache=(k_buf, v_buf, start))


@needs_kernel
@pytest.mark.parametrize("dim,heads,ffn,b,m,e0_b,text_b", [
    (64, 2, 128, 1, 12, 1, 1), (256, 4, 1024, 2, 12, 1, 1), (256, 4, 1024, 2, 12, 2, 2), (96, 3, 198, 3, 5, 1, 1),
    (128, 1, 64, 4, 12, 4, 1)])
@pytest.mark.parametrize("merged", [False, True])
def test_the_block_kernel_is_the_block_to_float32_rounding(dim, heads, ffn, b, m, e0_b, text_b, merged):
    # One call of cpu_block_step against the same block op by op on torch's float32 ops (the block computes its
    # norms in float32, so float64 is not a form it runs in): the same output and cache rows [start, start + m) to
    # float32 rounding, every other cache row untouched; with a merged prompt too (its keys' log counts).
    block, keys = random_block(dim, heads, ffn, seed=dim + b), 37
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, b, m, e0_b, text_b, keys, seed=m, merged=merged)
    assert block_kernel(block, x, e0, (k_buf, v_buf, keys), text_kv) is not None
    kernel_k, kernel_v, torch_k, torch_v = k_buf.clone(), v_buf.clone(), k_buf.clone(), v_buf.clone()
    with torch.no_grad():
        out = run_block(block, x, e0, kernel_k, kernel_v, text_kv, keys)
        kernels.uninstall(block)  # the plain block: torch's ops
        ref = run_block(block, x, e0, torch_k, torch_v, text_kv, keys)
    assert out.shape == x.shape and ref.abs().mean() > 0.3  # outputs O(1): the tolerances below mean something
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    rows = slice(keys, keys + m)
    torch.testing.assert_close(kernel_k[:, :, rows], torch_k[:, :, rows], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(kernel_v[:, :, rows], torch_v[:, :, rows], rtol=1e-5, atol=1e-5)
    for got, before in ((kernel_k, k_buf), (kernel_v, v_buf)):
        assert torch.equal(got[:, :, :keys], before[:, :, :keys])
        assert torch.equal(got[:, :, keys + m:], before[:, :, keys + m:])


@needs_kernel
def test_the_block_kernel_repeats_bitwise_whatever_the_thread_count():
    block = random_block(256, 4, 1024, seed=5)
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, 2, 12, 1, 1, 50, seed=6)
    with torch.no_grad():
        assert same_at_every_thread_count(lambda: run_block(block, x, e0, k_buf.clone(), v_buf.clone(), text_kv, 50))


@needs_kernel
def test_an_action_steps_block_runs_as_one_kernel_call_and_the_rest_op_by_op(monkeypatch):
    block = random_block(64, 2, 128, seed=7)
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, 1, 12, 1, 1, 30, seed=8)
    calls = []
    kernel = cpu.block_step
    monkeypatch.setattr(cpu, "block_step", lambda *a: calls.append(1) or kernel(*a))
    cache = (k_buf, v_buf, 30)
    with torch.no_grad():
        run_block(block, x, e0, k_buf, v_buf, text_kv, 30)
        assert calls == [1]
        block(x, e0, None, text_kv, cache=cache, kv_only=True)  # the prefix's last layer
        block(x, e0, torch.ones(12, 16, dtype=torch.complex64), text_kv, cache=cache)  # rotated rows (the prefix)
        big = torch.randn(1, KERNEL_ROWS + 1, 64)
        block(big, e0, None, text_kv, cache=(torch.zeros(1, 2, 100, 32),) * 2 + (0,))  # prefix-sized
        block(x, e0, None, text_kv, mask=torch.ones(12, 12, dtype=torch.bool))  # no cache
        kernels.uninstall(block)
        kernels.install(block, fuse=False, block_kernel=False)  # the benchmark's option
        run_block(block, x, e0, k_buf, v_buf, text_kv, 30)
        assert calls == [1]
    kernels.uninstall(block)
    kernels.install(block, fuse=False)
    block.requires_grad_(True)
    run_block(block, x, e0, k_buf.clone(), v_buf.clone(), text_kv, 30).sum().backward()  # gradients: op by op
    assert calls == [1] and block.ffn[0].weight.grad is not None


def test_block_layouts_the_kernel_does_not_take():
    block = random_block(64, 2, 128, seed=9)
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, 2, 12, 1, 1, 30, seed=10)
    fits = lambda **kw: cpu.block_fits(  # noqa: E731
        kw.get("tensors", block_tensors(block)), kw.get("heads", 2), kw.get("x", x), kw.get("e0", e0),
        kw.get("k", k_buf), v_buf, kw.get("start", 30), *text_kv[:2], kw.get("bias", None))
    assert fits()
    assert fits(bias=torch.zeros(20)) and not fits(bias=torch.zeros(19))  # a merged prompt: a log count per key
    assert not fits(heads=4)  # head channels 16: not a multiple of 32
    assert not fits(e0=torch.randn(2, 12, 6, 64))  # a time per token (the prefix's form)
    assert not fits(start=k_buf.shape[2] - 11)  # no room for 12 rows after start
    assert not fits(k=k_buf[:1])  # a cache for another batch
    assert not fits(x=x.bfloat16())
    weights = list(block_tensors(block))
    weights[1] = weights[1].t().contiguous().t()  # a strided weight
    assert not fits(tensors=tuple(weights))


@needs_kernel
def test_the_cached_steps_run_every_block_on_the_kernel_and_still_equal_the_masked_joint_forward(monkeypatch):
    cfg = preset("tiny")
    model = seeded_model(cfg, 0)
    kernels.install(model)
    i, t = cfg.dummy_inputs(batch=3, seed=1), cfg.schedule()[1]
    calls = []
    kernel = cpu.block_step
    monkeypatch.setattr(cpu, "block_step", lambda *a: calls.append(1) or kernel(*a))
    with torch.no_grad():
        v_cached = model.action_velocity(model.encode_prefix(i["state"], i["z_ref"]), i["a_t"], t)
        assert len(calls) == cfg.dit.num_layers
        v_joint, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], t, mask="tensor")
    assert len(calls) == cfg.dit.num_layers and v_joint.abs().mean() > 0.1
    assert (v_cached - v_joint).abs().max().item() <= 1e-5


def bf16_valued_block(dim, heads, ffn, seed):
    block = random_block(dim, heads, ffn, seed)
    with torch.no_grad():
        for p in block.parameters():
            p.copy_(p.bfloat16())
    return block


def hold(block, on=True):
    """The block's Linears held in bf16 (or back in float32), as `kernels.hold_bf16` holds every block's."""
    layers = list(block_linears(block))
    assert kernel_linear.hold_bf16(layers, on) == (2 * sum(m.weight.numel() for m in layers) if on else 0)


@needs_kernel
@pytest.mark.parametrize("dim,heads,ffn,b,m", [(64, 2, 128, 1, 12), (256, 4, 1040, 2, 12), (128, 1, 64, 3, 5)])
def test_the_block_kernel_on_weights_held_in_bf16_is_bitwise_the_block_kernel_on_float32(dim, heads, ffn, b, m):
    block, keys = bf16_valued_block(dim, heads, ffn, seed=dim + m), 41
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, b, m, 1, 1, keys, seed=b)
    with torch.no_grad():
        plain_k, plain_v = k_buf.clone(), v_buf.clone()
        plain = run_block(block, x, e0, plain_k, plain_v, text_kv, keys)
        hold(block)
        assert block_kernel(block, x, e0, (k_buf, v_buf, keys), text_kv) is not None
        held_k, held_v = k_buf.clone(), v_buf.clone()
        held = run_block(block, x, e0, held_k, held_v, text_kv, keys)
        # No cache, op by op: a step's few rows take the GEMM kernel on bf16; the prefix's many each weight widened.
        prefix = torch.randn(1, KERNEL_ROWS + 12, dim, generator=torch.Generator().manual_seed(m))
        rope = lambda rows: torch.ones(rows.shape[1], dim // heads // 2, dtype=torch.complex64)  # noqa: E731
        op_by_op = [block(r, e0[:1], rope(r), text_kv) for r in (x[:1], prefix)]
        hold(block, False)
        want = [block(r, e0[:1], rope(r), text_kv) for r in (x[:1], prefix)]
    assert torch.equal(held, plain) and torch.equal(held_k, plain_k) and torch.equal(held_v, plain_v)
    assert all(torch.equal(a, b) for a, b in zip(op_by_op, want))


@needs_kernel
def test_mixed_float32_and_bf16_block_weights_are_refused_by_the_block_kernel():
    block = bf16_valued_block(64, 2, 128, seed=12)
    x, e0, k_buf, v_buf, text_kv = block_inputs(block, 1, 12, 1, 1, 30, seed=13)
    hold(block)
    tensors = list(block_tensors(block))
    assert cpu.block_fits(tuple(tensors), 2, x, e0, k_buf, v_buf, 30, *text_kv)
    tensors[1] = block.self_attn.q.weight.float()  # one float32 weight among the bf16 ones
    assert not cpu.block_fits(tuple(tensors), 2, x, e0, k_buf, v_buf, 30, *text_kv)


@needs_kernel
def test_an_engine_on_a_bf16_checkpoint_served_in_float32_holds_its_block_weights_in_bf16():
    cfg = preset("tiny")
    # Drawn as a checkpoint stored in bf16 and served in float32 (the block weights never whole in float32) ...
    model = seeded_model(cfg, 3, stored=torch.bfloat16)
    layers = [m for block in model.dit.blocks for m in block_linears(block)]
    assert all(m.held and m.weight.dtype == torch.bfloat16 for m in layers)
    assert model.compute_dtype == torch.float32 and model.dit.text_embedding[0].weight.dtype == torch.float32
    i, t = cfg.dummy_inputs(batch=2, seed=4), cfg.schedule()[0]
    with torch.no_grad():
        engine = Engine(model, max_batch_size=2)
        v_held = engine.prefix_velocity(i["state"], i["z_ref"], i["a_t"], t)
        v_joint, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], t, mask="tensor")
        planner = Planner(model, cfg)  # the engine's kernels, shared
        assert planner.step_kernels() == "cpu_kernels (avx2, bf16 block weights)"
        assert kernel_linear.hold_bf16(layers, False) == 0 and not any(m.held for m in layers)
        assert all(m.weight.dtype == torch.float32 for m in layers)
        v_float32 = engine.prefix_velocity(i["state"], i["z_ref"], i["a_t"], t)
        # ... and an engine over float32 weights of bf16 values holds them itself.
        planner.engine.release(), engine.release()
        held_bytes = Engine(model, max_batch_size=2).model.dit.blocks[0].ffn[0].weight.element_size()
    assert torch.equal(v_held, v_float32) and held_bytes == 2
    assert v_joint.abs().mean() > 0.1 and (v_held - v_joint).abs().max().item() <= 1e-5
    cast_for_inference(model, torch.float32)  # a cast takes the held weights too
    assert model.compute_dtype == torch.float32 and not any(m.held for m in layers)
    seeded = seeded_model(cfg, 3, branches=("action",))  # float32 precision
    assert kernels.hold_bf16(seeded) == 0
    Engine(seeded)
    assert not any(getattr(m, "held", False) for block in seeded.dit.blocks for m in block_linears(block))


@needs_kernel
def test_a_bf16_checkpoint_loaded_for_float32_keeps_its_block_weights_in_bf16(tmp_path):
    cfg = preset("tiny")
    save_checkpoint(seeded_model(cfg, 5, inference=False), cfg, tmp_path / "ck", dtype="bfloat16")
    held, info = load_checkpoint(tmp_path / "ck", dtype="float32", hold_bf16=True)
    plain, _ = load_checkpoint(tmp_path / "ck", dtype="float32")
    for (name, p), q in zip(held.named_parameters(), plain.parameters()):
        assert p.dtype == (torch.bfloat16 if held_key(name) else torch.float32) and q.dtype == torch.float32, name
        assert torch.equal(p.float(), q), name
    assert sum(held_key(name) for name, _ in held.named_parameters()) == 10 * cfg.dit.num_layers
    i, t = cfg.dummy_inputs(batch=1, seed=6), cfg.schedule()[0]
    with torch.no_grad():
        v_held = held.action_velocity(held.encode_prefix(i["state"], i["z_ref"]), i["a_t"], t)
        v_plain = plain.action_velocity(plain.encode_prefix(i["state"], i["z_ref"]), i["a_t"], t)
    assert torch.equal(v_held, v_plain)
    planner = Planner.from_checkpoint(tmp_path / "ck", dtype="float32")
    assert planner.card()["step_kernels"] == "cpu_kernels (avx2, bf16 block weights)"
    assert planner.self_check()["ok"]


def rms_norm64(x, g, silu):
    y = x.double() / x.double().norm(dim=1, keepdim=True).clamp_min(1e-12) * g.double()
    return F.silu(y) if silu else y


@needs_kernel
@pytest.mark.parametrize("rows,c", [(1, 8), (7, 8), (8, 8), (1003, 8), (77, 16), (9, 24), (130, 96)])
@pytest.mark.parametrize("silu", [True, False])
def test_the_vae_norm_kernel_equals_the_float64_norm(rows, c, silu):
    # Row counts off the 8-row groups; a zero row (the norm's 1e-12 floor); large and tiny values for the SiLU.
    g = torch.Generator().manual_seed(rows * 100 + c)
    x, gamma = 10 * torch.randn(rows, c, generator=g), torch.rand(c, generator=g) + 0.5
    x[0] = 0
    y = torch.full_like(x, float("nan"))
    assert cpu.rms_norm_fits(x, y, gamma)
    cpu.rms_norm_rows(x, y, gamma, silu)
    torch.testing.assert_close(y.double(), rms_norm64(x, gamma, silu), rtol=2e-6, atol=1e-7)


@needs_kernel
def test_the_vae_norm_kernel_repeats_bitwise_whatever_the_thread_count():
    x, gamma = torch.randn(50000, 8), torch.rand(8) + 0.5
    def norm():
        out = torch.empty_like(x)
        cpu.rms_norm_rows(x, out, gamma, True)
        return out
    assert same_at_every_thread_count(norm)


@needs_kernel
def test_the_vaes_float32_channels_last_norm_runs_on_the_kernel_and_the_rest_on_torch(monkeypatch):
    from planner_service.model import vae_layers as vae

    calls = []
    kernel = cpu.rms_norm_rows
    monkeypatch.setattr(cpu, "rms_norm_rows", lambda *a: calls.append(1) or kernel(*a))
    cl = torch.channels_last_3d
    x, g = torch.randn(2, 16, 3, 4, 5).contiguous(memory_format=cl), torch.rand(16, 1, 1, 1) + 0.5
    prefix = torch.randn(2, 16, 2, 4, 5)
    with torch.no_grad():
        out = rms_norm_rows(x, g, True, prefix)
        assert calls == [1, 1]  # one pass per batch row, written after the prefix frames
        torch.testing.assert_close(out, vae.rms_norm(x, g, True, prefix), rtol=2e-6, atol=1e-7)
        rms_norm_rows(x.bfloat16(), g.bfloat16(), True)  # 16-bit: torch's blocks
        rms_norm_rows(torch.randn(1, 12, 2, 4, 5).contiguous(memory_format=cl), torch.rand(12, 1, 1, 1), True)
        rms_norm_rows(x.contiguous(), g, True)  # not channels-last: the reference norm
        assert calls == [1, 1]
    x.requires_grad_(True)
    rms_norm_rows(x, g, True).sum().backward()  # gradients: the reference norm
    assert calls == [1, 1] and x.grad is not None
