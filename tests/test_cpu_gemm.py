"""The hand-written small-M float32 GEMM (model/cpu_gemm.c): its products, its build and load, its use by `linear`."""

from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F

from planner_service.model import cpu_gemm, dit

needs_kernel = pytest.mark.skipif(not cpu_gemm.available(), reason="not an AVX2 CPU, or no C compiler")


def reference(x, w, b):
    return F.linear(x.double(), w.double(), None if b is None else b.double())


def test_an_avx2_cpu_with_a_compiler_gets_the_kernel():
    # Guards the skips below: where the kernel can be built it must be, not silently fall back.
    if cpu_gemm.supported() and cpu_gemm.compiler():
        assert cpu_gemm.available()


@needs_kernel
@pytest.mark.parametrize("rows", [1, 2, 3, 4, 5, 12, 13, 48])
@pytest.mark.parametrize("n,k", [(1, 1), (3, 7), (5, 9), (4, 8), (130, 17), (64, 2050), (1027, 1000), (260, 3000)])
def test_the_kernel_equals_the_float64_product(rows, n, k):
    # N tails (n % 4), K tails (k % 8), K over several 1024-wide blocks, and the 3-row tiles' leftover rows.
    g = torch.Generator().manual_seed(rows * 10007 + n * 31 + k)
    x, w, b = torch.randn(rows, k, generator=g), torch.randn(n, k, generator=g), torch.randn(n, generator=g)
    for bias in (b, None):
        ref = reference(x, w, bias)
        err = (cpu_gemm.linear(x, w, bias).double() - ref).abs().max().item()
        assert err <= 1e-6 * (1 + k ** 0.5 * 4), (rows, n, k, err)  # a float32 sum of k products of N(0, 1) terms


@needs_kernel
def test_the_kernel_takes_strided_rows_and_leading_dims():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 1100, generator=g)[..., :1030]  # rows 1100 floats apart
    w, b = torch.randn(70, 1030, generator=g), torch.randn(70, generator=g)
    y = cpu_gemm.linear(x, w, b)
    assert y.shape == (2, 6, 70)
    torch.testing.assert_close(y.double(), reference(x, w, b), rtol=0, atol=1e-4)


@needs_kernel
def test_the_kernel_repeats_bitwise_whatever_the_thread_count():
    # Each output is one thread's sum in a fixed order, so the number of threads cannot change a bit.
    g = torch.Generator().manual_seed(1)
    x, w, b = torch.randn(12, 3000, generator=g), torch.randn(515, 3000, generator=g), torch.randn(515, generator=g)
    threads = torch.get_num_threads()
    try:
        outs = []
        for t in (1, 2, 3):
            torch.set_num_threads(t)
            outs.append(cpu_gemm.linear(x, w, b))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(outs[0], o) for o in outs[1:])


@pytest.fixture
def fresh_library(monkeypatch, tmp_path):
    """cpu_gemm's library looked up afresh in an empty folder (and the process's own restored afterwards)."""
    monkeypatch.setenv("PLANNER_KERNEL_DIR", str(tmp_path))
    cpu_gemm.library.cache_clear()
    yield tmp_path
    monkeypatch.undo()
    cpu_gemm.library.cache_clear()


@needs_kernel
def test_the_kernel_is_built_once_then_loaded(fresh_library, monkeypatch):
    assert cpu_gemm.library() is not None
    built = cpu_gemm.library_path()
    assert built.parent == fresh_library and built.exists()
    assert [p.name for p in fresh_library.iterdir()] == [built.name]  # no temporary left behind
    cpu_gemm.library.cache_clear()
    monkeypatch.setenv("CC", "/nonexistent/cc")  # a built library needs no compiler
    assert cpu_gemm.library() is not None


@needs_kernel
def test_a_failed_build_falls_back_to_onednn_and_says_so(fresh_library, monkeypatch, caplog):
    monkeypatch.setenv("CC", "false")  # a compiler that fails
    with caplog.at_level(logging.WARNING, logger=cpu_gemm.__name__):
        assert not cpu_gemm.available()
    assert "stay on oneDNN" in caplog.text
    assert list(fresh_library.iterdir()) == []  # nothing half-written is left to be loaded later
    layer = torch.nn.Linear(1024, 1024)
    x = torch.randn(1, 12, 1024)
    with torch.no_grad():
        assert not dit.small_m_kernel(layer.weight, x)
        torch.testing.assert_close(dit.linear(layer, x), F.linear(x, layer.weight, layer.bias), rtol=1e-5, atol=1e-5)


@needs_kernel
def test_linear_runs_few_float32_inference_rows_on_the_kernel():
    torch.manual_seed(0)
    layer = torch.nn.Linear(256, 300)
    step, prefix = torch.randn(1, 12, 256), torch.randn(1, dit.KERNEL_ROWS + 1, 256)
    with torch.no_grad():
        assert dit.small_m_kernel(layer.weight, step)
        assert not dit.small_m_kernel(layer.weight, prefix)
        assert not dit.small_m_kernel(layer.weight.bfloat16(), step.bfloat16())
        torch.testing.assert_close(dit.linear(layer, step), F.linear(step, layer.weight, layer.bias),
                                   rtol=1e-5, atol=1e-5)
    assert not dit.small_m_kernel(layer.weight, step)  # gradients: torch's linear (the kernel has no backward)
    dit.linear(layer, step).sum().backward()
    assert layer.weight.grad is not None
