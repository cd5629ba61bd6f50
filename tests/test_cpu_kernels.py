"""The action steps' hand-written float32 CPU kernels (kernels/cpu_kernels.c), the few-row GEMM and the few-query
attention: their results, their build and load, their use by the installed Linear, attention and block forms."""

from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F

from planner_service import kernels
from planner_service.config import DiTConfig, preset
from planner_service.kernels import build, cpu
from planner_service.kernels.linear import KERNEL_ROWS, KernelLinear, small_m_kernel
from planner_service.model import dit
from planner_service.model.seeded import seeded_model
from planner_service.planner import Planner

needs_kernel = pytest.mark.skipif(not build.available(),
                                  reason="torch's CPU capability is not AVX2 (kernels for AVX2-only hosts), or no cc")


def kernel_layer(n_in: int, n_out: int) -> KernelLinear:
    """A Linear with the kernels' forms on, as `kernels.install` sets them."""
    layer = KernelLinear(n_in, n_out)
    layer.c_kernel = layer.onednn = True
    return layer


def reference(x, w, b):
    return F.linear(x.double(), w.double(), None if b is None else b.double())


def same_at_every_thread_count(fn) -> bool:
    """Whether fn() returns the same bits at 1, 2 and 3 threads (the thread count restored after)."""
    threads = torch.get_num_threads()
    try:
        outs = []
        for t in (1, 2, 3):
            torch.set_num_threads(t)
            outs.append(fn())
    finally:
        torch.set_num_threads(threads)
    return all(torch.equal(outs[0], o) for o in outs[1:])


def test_an_avx2_cpu_with_a_compiler_gets_the_kernel():
    # Guards the skips below: where the kernel can be built it must be, not silently fall back.
    if build.supported() and build.compiler():
        assert build.available()


@needs_kernel
@pytest.mark.parametrize("rows", [1, 2, 3, 4, 5, 12, 13, 48])
@pytest.mark.parametrize("n,k", [(1, 1), (3, 7), (5, 9), (4, 8), (130, 17), (64, 2050), (1027, 1000), (260, 3000)])
def test_the_kernel_equals_the_float64_product(rows, n, k):
    # N tails (n % 4), K tails (k % 8), K over several 1024-wide blocks, and the 3-row tiles' leftover rows.
    g = torch.Generator().manual_seed(rows * 10007 + n * 31 + k)
    x, w, b = torch.randn(rows, k, generator=g), torch.randn(n, k, generator=g), torch.randn(n, generator=g)
    for bias in (b, None):
        ref = reference(x, w, bias)
        err = (cpu.linear(x, w, bias).double() - ref).abs().max().item()
        assert err <= 1e-6 * (1 + k ** 0.5 * 4), (rows, n, k, err)  # a float32 sum of k products of N(0, 1) terms


@needs_kernel
def test_the_kernel_takes_strided_rows_and_leading_dims():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 1100, generator=g)[..., :1030]  # rows 1100 floats apart
    w, b = torch.randn(70, 1030, generator=g), torch.randn(70, generator=g)
    y = cpu.linear(x, w, b)
    assert y.shape == (2, 6, 70)
    torch.testing.assert_close(y.double(), reference(x, w, b), rtol=0, atol=1e-4)


@needs_kernel
def test_the_kernel_repeats_bitwise_whatever_the_thread_count():
    # Each output is one thread's sum in a fixed order, so the number of threads cannot change a bit.
    g = torch.Generator().manual_seed(1)
    x, w, b = torch.randn(12, 3000, generator=g), torch.randn(515, 3000, generator=g), torch.randn(515, generator=g)
    assert same_at_every_thread_count(lambda: cpu.linear(x, w, b))


def bf16_valued(*shape, generator):
    """float32 N(0, 1) draws rounded to bf16 values: a bf16 checkpoint's weights served in float32."""
    return torch.randn(*shape, generator=generator).bfloat16().float()


@needs_kernel
@pytest.mark.parametrize("rows", [1, 2, 3, 4, 12, 13, 48])
@pytest.mark.parametrize("n,k", [(3, 7), (5, 9), (130, 17), (132, 1040), (260, 3008), (64, 14336)])
def test_the_kernel_on_a_bf16_weight_is_bitwise_the_kernel_on_its_float32_widening(rows, n, k):
    # Widening is exact and the sums keep their order: the same bits, over N and K tails, K blocks, chunks of K
    # (48 rows x 14336) and the 3-row tiles' leftover rows.
    g = torch.Generator().manual_seed(rows + n + k)
    x, w, b = torch.randn(rows, k, generator=g), bf16_valued(n, k, generator=g), torch.randn(n, generator=g)
    for bias in (b, None):
        assert torch.equal(cpu.linear(x, w.bfloat16(), bias), cpu.linear(x, w, bias))


@needs_kernel
def test_the_kernel_on_a_bf16_weight_repeats_bitwise_whatever_the_thread_count():
    g = torch.Generator().manual_seed(2)
    x, w = torch.randn(12, 3008, generator=g), torch.randn(516, 3008, generator=g).bfloat16()
    assert same_at_every_thread_count(lambda: cpu.linear(x, w, None))


@pytest.fixture
def fresh_library(monkeypatch, tmp_path):
    """The kernels' library looked up afresh in an empty folder (and the process's own restored afterwards)."""
    monkeypatch.setenv("PLANNER_KERNEL_DIR", str(tmp_path))
    build.library.cache_clear()
    yield tmp_path
    monkeypatch.undo()
    build.library.cache_clear()


@needs_kernel
def test_the_kernel_is_built_once_then_loaded(fresh_library, monkeypatch):
    assert build.library() is not None
    built = build.library_path()
    assert built.parent == fresh_library and built.exists()
    assert [p.name for p in fresh_library.iterdir()] == [built.name]  # no temporary left behind
    assert built.stat().st_mode & 0o444 == 0o444  # loadable by another user (the image's)
    build.library.cache_clear()
    monkeypatch.setenv("CC", "/nonexistent/cc")  # a built library needs no compiler
    assert build.library() is not None


@needs_kernel
def test_a_failed_build_falls_back_to_torchs_kernels_and_says_so(fresh_library, monkeypatch, caplog):
    monkeypatch.setenv("CC", "false")  # a compiler that fails
    with caplog.at_level(logging.WARNING, logger=build.__name__):
        assert not build.available()
    assert "stay on torch's kernels" in caplog.text
    assert list(fresh_library.iterdir()) == []  # nothing half-written is left to be loaded later
    layer = kernel_layer(1024, 1024)
    x = torch.randn(1, 12, 1024)
    with torch.no_grad():
        assert not small_m_kernel(layer.weight, x)
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias), rtol=1e-5, atol=1e-5)


@needs_kernel
def test_linear_runs_few_float32_inference_rows_on_the_kernel():
    torch.manual_seed(0)
    layer = kernel_layer(256, 300)
    step, prefix = torch.randn(1, 12, 256), torch.randn(1, KERNEL_ROWS + 1, 256)
    with torch.no_grad():
        assert small_m_kernel(layer.weight, step)
        assert not small_m_kernel(layer.weight, prefix)
        assert not small_m_kernel(layer.weight.bfloat16(), step.bfloat16())
        assert not small_m_kernel(layer.weight.bfloat16(), step)  # a bf16 model's: computes in bf16
        assert small_m_kernel(layer.weight.bfloat16(), step, held=True)
        torch.testing.assert_close(layer(step), F.linear(step, layer.weight, layer.bias), rtol=1e-5, atol=1e-5)
    assert not small_m_kernel(layer.weight, step)  # gradients: torch's linear (the kernel has no backward)
    layer(step).sum().backward()
    assert layer.weight.grad is not None


def sdpa64(q, k, v):
    return F.scaled_dot_product_attention(q.double(), k.double(), v.double())


@needs_kernel
@pytest.mark.parametrize("b,h,m,keys,d", [(1, 8, 12, 1192, 128), (1, 4, 12, 64, 64), (2, 3, 13, 77, 32),
                                         (1, 2, 1, 5, 32), (1, 1, 2, 33, 96), (3, 2, 48, 31, 64)])
def test_the_attention_kernel_equals_the_float64_softmax_attention(b, h, m, keys, d):
    # Key counts off the 4-key tiles, the 8-lane softmax vectors and the 32-key value blocks; 1-2 leftover rows.
    g = torch.Generator().manual_seed(b * 1000 + m * 10 + keys)
    k_buf, v_buf = torch.randn(b, h, keys + 9, d, generator=g), torch.randn(b, h, keys + 9, d, generator=g)
    k, v = k_buf[:, :, :keys], v_buf[:, :, :keys]  # a cache's filled rows: views with the buffer's strides
    q = 3 * torch.randn(b, m, h, d, generator=g).transpose(1, 2)  # (B, H, M, D) view of (B, M, H, D)
    assert cpu.attention_fits(q, k, v)
    out = cpu.attention(q, k, v)
    assert out.shape == (b, h, m, d) and out.transpose(1, 2).is_contiguous()
    ref = sdpa64(q, k, v)
    torch_err = (F.scaled_dot_product_attention(q, k, v).double() - ref).abs().max().item()
    assert (out.double() - ref).abs().max().item() <= max(2 * torch_err, 1e-6)  # as near as torch's float32 one


@needs_kernel
def test_the_attention_kernel_takes_one_prompt_for_a_batch():
    # Cross-attention expands one prompt's K/V over the batch: stride 0 along B.
    g = torch.Generator().manual_seed(3)
    q = torch.randn(3, 2, 12, 64, generator=g)
    k, v = (torch.randn(1, 2, 40, 64, generator=g).expand(3, -1, -1, -1) for _ in range(2))
    torch.testing.assert_close(cpu.attention(q, k, v).double(), sdpa64(q, k, v), rtol=0, atol=2e-6)


@needs_kernel
@pytest.mark.parametrize("b,m,distinct,pads", [(1, 12, 7, 25), (2, 12, 1, 40), (1, 5, 33, 479)])
def test_the_attention_kernel_with_log_counts_is_the_attention_to_every_repeated_key(b, m, distinct, pads):
    # A prompt's distinct rows with log(count) added to their scores (`dit.distinct_rows`) against the same
    # attention to all of its rows, the padding row repeated `pads` times, in float64.
    g = torch.Generator().manual_seed(distinct + pads)
    k, v = torch.randn(1, 2, distinct, 64, generator=g), torch.randn(1, 2, distinct, 64, generator=g)
    counts = torch.ones(distinct)
    counts[-1] += pads  # the last row stands for the padding
    q = 3 * torch.randn(b, 2, m, 64, generator=g)
    kb, vb = k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1)  # the kernel takes one K/V per query batch row
    assert cpu.attention_fits(q, kb, vb, counts.log())
    assert b == 1 or not cpu.attention_fits(q, k, v)  # unexpanded: the kernel would read past k and v
    out = cpu.attention(q, kb, vb, counts.log())
    every = lambda t: t.repeat_interleave(counts.long(), dim=2).expand(b, -1, -1, -1)  # noqa: E731
    ref = sdpa64(q, every(k), every(v))
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=2e-6)
    torch.testing.assert_close(dit.weighted_attention(q, k, v, counts.log()).double(), ref, rtol=0, atol=2e-6)
    assert torch.equal(cpu.attention(q, kb, vb, torch.zeros(distinct)), cpu.attention(q, kb, vb))


def test_attention_layouts_the_kernel_does_not_take():
    q, k = torch.randn(1, 2, 12, 64), torch.randn(1, 2, 30, 64)
    assert cpu.attention_fits(q, k, k)
    assert not cpu.attention_fits(q[..., :48], k[..., :48], k[..., :48])  # D % 32
    assert not cpu.attention_fits(q.transpose(-1, -2).contiguous().transpose(-1, -2), k, k)  # strided rows
    assert not cpu.attention_fits(q.bfloat16(), k.bfloat16(), k.bfloat16())
    assert not cpu.attention_fits(q, k[:, :, :0], k[:, :, :0])  # no keys
    assert cpu.attention_fits(q, k, k, torch.zeros(30))
    assert not cpu.attention_fits(q, k, k, torch.zeros(29))  # a bias per key
    assert not cpu.attention_fits(q, k, k, torch.zeros(30, dtype=torch.float64))
    assert not cpu.attention_fits(q, k, k, torch.zeros(60)[::2])


def kernel_attention(dim: int, heads: int) -> dit.SelfAttention:
    attn = dit.SelfAttention(DiTConfig(dim=dim, num_heads=heads, num_layers=1))
    kernels.install(attn)
    return attn


@needs_kernel
def test_attention_runs_an_action_steps_queries_on_the_kernel_and_the_rest_on_sdpa(monkeypatch):
    g = torch.Generator().manual_seed(4)
    q, k, v = (torch.randn(1, 2, n, 64, generator=g) for n in (12, 40, 40))
    calls = []
    kernel = cpu.attention
    monkeypatch.setattr(cpu, "attention", lambda *a: calls.append(1) or kernel(*a))
    attn = kernel_attention(dim=128, heads=2)
    with torch.no_grad():
        step = attn.attend(q, k, v)
        assert calls == [1]
        torch.testing.assert_close(step.double(), sdpa64(q, k, v), rtol=0, atol=2e-6)
        attn.attend(q, k, v, mask=torch.ones(12, 40, dtype=torch.bool))  # a mask: SDPA
        attn.attend(torch.randn(1, 2, KERNEL_ROWS + 1, 64), k, v)  # prefix-sized: SDPA
        assert calls == [1]
    q.requires_grad_(True)
    attn.attend(q, k, v).sum().backward()  # gradients: SDPA
    assert calls == [1] and q.grad is not None


def test_the_model_card_says_which_kernels_run_the_steps():
    cfg = preset("tiny")
    planner = Planner(seeded_model(cfg, branches=("action",)), cfg)
    assert planner.card()["step_kernels"] == ("cpu_kernels (avx2)" if build.available() else "torch")
    planner.engine.release()
    kernels.install(planner.model, cpu_kernels=False)  # the kernels installed without the C ones
    assert planner.step_kernels() == "torch"
