"""The engine: the reference sampler's arithmetic on a cache allocated once, smaller batches in its rows, larger
ones in chunks, no cache allocation per plan, compile == eager, cuda-graph refused without CUDA."""

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from planner_service import kernels
from planner_service.config import ConfigError, preset
from planner_service.engine import Engine, action_noise, graph_sizes
from planner_service.kernels.linear import FusedGeluFFN, onednn_bf16
from planner_service.model.seeded import seeded_model
from planner_service.planner import Planner, weights_digest

CFG = preset("tiny")


@pytest.fixture(scope="module")
def model():
    return seeded_model(CFG, 1, branches=("action",))


class Allocations(TorchDispatchMode):
    """Shapes of the tensors aten ops return in new storage (views and in-place results are not allocations)."""

    def __init__(self):
        super().__init__()
        self.shapes = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        flat = [*args, *(kwargs or {}).values()]
        inputs = {a.untyped_storage().data_ptr() for a in flat if isinstance(a, torch.Tensor)}
        for t in out if isinstance(out, (tuple, list)) else [out]:
            if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in inputs:
                self.shapes.append(tuple(t.shape))
        return out


def test_eager_engine_equals_the_reference_sampler_in_a_larger_cache(model):
    x = CFG.dummy_inputs(batch=2, seed=3)
    engine = Engine(model, max_batch_size=4)
    got = engine.generate(x["state"], x["z_ref"], x["a_t"])
    assert got.shape == (2, CFG.action_tokens, CFG.action_dim)
    assert torch.equal(got, model.sample_actions(x["state"], x["z_ref"], x["a_t"]))


def test_a_batch_above_max_batch_size_runs_in_chunks_with_the_same_result(model):
    x = CFG.dummy_inputs(batch=5, seed=4)
    chunked = Engine(model, max_batch_size=2).generate(x["state"], x["z_ref"], x["a_t"])
    whole = Engine(model, max_batch_size=5).generate(x["state"], x["z_ref"], x["a_t"])
    assert chunked.shape == whole.shape and float((chunked - whole).abs().max()) <= 1e-5


def test_plans_after_warm_up_allocate_no_cache_tensor(ckpt):
    planner = Planner.from_checkpoint(ckpt, max_batch_size=3)
    planner.warm_up(1, (1, 3))
    cache = planner.engine.cache
    layout = tuple(cache.k.shape)  # (layers, B_max, H, Lp + A, Dh)
    ptrs = (cache.k.data_ptr(), cache.v.data_ptr())
    x = planner.cfg.dummy_inputs(batch=3, seed=0)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    with Allocations() as seen:
        for b in (1, 3, 2, 1):
            planner.plan(mosaics[:b], ego[:b], list(range(b)))
    cache_like = [s for s in seen.shapes if len(s) == 5 and s[0] == layout[0] and s[2:] == layout[2:]]
    assert seen.shapes and not cache_like  # no (layers, b, H, T, Dh) tensor was made by any plan
    assert planner.engine.cache is cache and (cache.k.data_ptr(), cache.v.data_ptr()) == ptrs
    # The check can fail: the reference sampler allocates a fresh cache per call.
    with Allocations() as ref:
        planner.model.sample_actions(x["state"][:1], x["z_ref"][:1], x["a_t"][:1])
    assert any(len(s) == 5 and s[2:] == layout[2:] for s in ref.shapes)


def test_the_cache_holds_the_last_plans_prefix_in_its_leading_rows(model):
    x = CFG.dummy_inputs(batch=2, seed=5)
    engine = Engine(model, max_batch_size=3)
    engine.generate(x["state"], x["z_ref"], x["a_t"])
    ref = model.encode_prefix(x["state"], x["z_ref"])
    lp = ref.prefix_len
    assert torch.equal(engine.cache.k[:, :2, :, :lp], ref.k[:, :, :, :lp])


def test_same_seed_same_noise_whatever_the_batch():
    a = action_noise(CFG, [7, 8, 7])
    assert torch.equal(a[0], a[2]) and not torch.equal(a[0], a[1])
    assert torch.equal(a[1], action_noise(CFG, [8])[0])


def test_graph_sizes_cover_every_batch_up_to_the_maximum():
    assert graph_sizes(1) == (1,)
    assert graph_sizes(6) == (1, 2, 4, 6)
    assert graph_sizes(8) == (1, 2, 4, 8)


def test_cuda_graph_engine_is_refused_clearly_without_cuda(model):
    with pytest.raises(ConfigError, match="cuda-graph.*CUDA device"):
        Engine(model, mode="cuda-graph")
    with pytest.raises(ConfigError, match="unknown engine"):
        Engine(model, mode="graph")
    with pytest.raises(ConfigError, match="max_batch_size"):
        Engine(model, max_batch_size=0)


@pytest.mark.slow
def test_compiled_engine_serves_trajectories_equal_to_eager(ckpt):
    eager = Planner.from_checkpoint(ckpt, max_batch_size=2)
    compiled = Planner.from_checkpoint(ckpt, engine="compile", max_batch_size=2)
    compiled.warm_up(1, (1, 2))
    report = compiled.self_check()
    assert report["ok"] and report["engine"] == "compile"
    assert report["engine_vs_eager"]["max_rel_diff"] <= report["tolerance"]
    x = compiled.cfg.dummy_inputs(batch=2, seed=2)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    for b in (1, 2):
        for p, q in zip(compiled.plan(mosaics[:b], ego[:b], [3, 4][:b]), eager.plan(mosaics[:b], ego[:b], [3, 4][:b])):
            np.testing.assert_allclose(p.poses, q.poses, atol=1e-4)
    seen = []
    compiled.plan(mosaics[:1], ego[:1], [0], abort=lambda s: seen.append(s) and False)
    assert seen == ["vis_enc", "prefix"] + ["step"] * compiled.cfg.num_steps  # the steps stay separate calls


@pytest.mark.slow
def test_the_compiled_engine_attends_a_padded_prompts_merged_keys_as_eager_does():
    """A real prompt is zero-padded (an imported checkpoint's): the compiled engine (the GPU's, with cuda-graph)
    takes the float32 weighted attention to its distinct rows and plans as eager and as every row kept."""

    model = seeded_model(CFG, 3, branches=("action",))
    x = CFG.dummy_inputs(batch=2, seed=8)
    first = Engine(model.pad_prompt(5).prepare(merge_prompt=False), max_batch_size=2)
    every = first.generate(x["state"], x["z_ref"], x["a_t"])
    assert model.prepare().prompt_keys == 6
    engine = Engine(model, max_batch_size=2)  # the same kernels: the first engine's, shared
    eager = engine.generate(x["state"], x["z_ref"], x["a_t"])
    first.release(), engine.release()  # both eager engines let go: the plain model, set up anew by the next
    compiled = Engine(model, mode="compile", max_batch_size=2).generate(x["state"], x["z_ref"], x["a_t"])
    assert every.abs().mean() > 0.1  # O(1): the tolerances mean something
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(eager, every, rtol=1e-5, atol=1e-5)


def test_packed_block_weights_give_bitwise_the_dense_engines_plan_and_keep_the_weights_identity():
    """bf16 on CPU: the eager engine packs every block Linear but the fused q/k/v matrix (no second copy), where
    oneDNN has native bf16; elsewhere (an AVX2-only CPU) it keeps them dense and plans the same."""

    model = seeded_model(CFG, branches=("action",), dtype=torch.bfloat16)
    x = CFG.dummy_inputs(batch=2, seed=5)
    digest = weights_digest(model)
    dense = Engine(model, max_batch_size=2, kernel_options={"pack": False})  # q/k/v and the GELU fused, dense
    want = dense.generate(x["state"], x["z_ref"], x["a_t"])
    assert not model.dit.blocks[0].ffn[0].weight.is_mkldnn and weights_digest(model) == digest
    dense.release()
    packed = Engine(model, max_batch_size=2)  # fuses and packs
    block = model.dit.blocks[0]
    assert block.ffn[0].weight.is_mkldnn == block.cross_attn.o.weight.is_mkldnn == onednn_bf16()
    assert not block.self_attn.qkv_weight.is_mkldnn and not block.self_attn.q.weight.is_mkldnn
    assert tuple(block.ffn[0].weight.shape) == (CFG.dit.ffn_dim, CFG.dit.dim)
    assert torch.equal(packed.generate(x["state"], x["z_ref"], x["a_t"]), want)
    assert weights_digest(model) == digest  # a packed weight is digested as its plain matrix
    packed.release()
    assert not block.ffn[0].weight.is_mkldnn and weights_digest(model) == digest


def test_float32_eager_engine_takes_the_sigmoid_form_gelu_only_and_plans_as_the_plain_engine():
    model = seeded_model(CFG, branches=("action",))
    x = CFG.dummy_inputs(batch=1, seed=7)
    plain = Engine(model, fuse=False)
    want = plain.generate(x["state"], x["z_ref"], x["a_t"])
    block = model.dit.blocks[0]
    assert not isinstance(block.ffn, FusedGeluFFN)
    plain.release()
    got = Engine(model).generate(x["state"], x["z_ref"], x["a_t"])
    assert isinstance(block.ffn, FusedGeluFFN) and block.self_attn.qkv_weight is None
    assert not block.ffn[0].weight.is_mkldnn
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_the_compiled_engine_runs_bf16_on_cpu_after_an_eager_engine_set_up_the_same_model():
    """The eager engine's oneDNN forms (GELU post-op, packed weights) are its own: released, they are set back, and a
    compiled engine built next on the same bf16 model (the benchmark's --engines) matches eager within bf16
    rounding."""

    model = seeded_model(CFG, branches=("action",), dtype=torch.bfloat16)
    x = CFG.dummy_inputs(batch=1, seed=6)
    eager = Engine(model)
    want = eager.generate(x["state"], x["z_ref"], x["a_t"])
    block = model.dit.blocks[0]
    assert block.ffn[0].weight.is_mkldnn == onednn_bf16() and isinstance(block.ffn, FusedGeluFFN)
    eager.release()
    compiled = Engine(model, mode="compile")
    assert not block.ffn[0].weight.is_mkldnn and not isinstance(block.ffn, FusedGeluFFN)
    got = compiled.generate(x["state"], x["z_ref"], x["a_t"])
    assert torch.isfinite(got).all()
    assert (got - want).abs().max() <= 0.05 * want.abs().max()
    compiled.release()
    Engine(model)  # and back: eager packs again
    assert block.ffn[0].weight.is_mkldnn == onednn_bf16() and isinstance(block.ffn, FusedGeluFFN)


def module_classes(model) -> dict[str, type]:
    return {name: type(m) for name, m in model.named_modules()}


def test_the_model_without_kernels_is_the_plain_pytorch_reference_the_kernels_are_checked_against():
    """A model nobody installed kernels into runs torch's own modules only (the official forward); installed, the
    same state dict runs the kernel forms within float32 rounding of it; uninstalled, it is that plain model again,
    bitwise."""

    model = seeded_model(CFG, 2, branches=("action",))
    plain_classes, keys = module_classes(model), list(model.state_dict())
    assert kernels.installed(model) is None
    assert all(c.__module__.startswith(("torch.", "planner_service.model.")) for c in plain_classes.values())
    x = CFG.dummy_inputs(batch=2, seed=9)
    run = lambda: model.sample_actions(x["state"], x["z_ref"], x["a_t"])  # noqa: E731
    reference = run()
    engine = Engine(model, max_batch_size=2)
    installed = module_classes(model)
    assert any(c.__module__.startswith("planner_service.kernels.") for c in installed.values())
    assert list(model.state_dict()) == keys  # the official keys, whatever runs them
    assert reference.abs().mean() > 0.1  # O(1): the tolerance means something
    torch.testing.assert_close(engine.generate(x["state"], x["z_ref"], x["a_t"]), reference, rtol=1e-5, atol=1e-5)
    engine.release()
    assert kernels.installed(model) is None and module_classes(model) == plain_classes
    assert torch.equal(run(), reference)


def test_a_second_engine_cannot_silently_change_a_model_prepared_by_another():
    """An engine set up with other options is refused and changes nothing; one with the same options shares the
    first engine's kernels; the model goes back to plain only when the last of them releases it."""

    model = seeded_model(CFG, 4, branches=("action",), dtype=torch.bfloat16)
    x = CFG.dummy_inputs(batch=1, seed=10)
    first = Engine(model)
    want = first.generate(x["state"], x["z_ref"], x["a_t"])
    classes, digest = module_classes(model), weights_digest(model)
    layouts = [p.is_mkldnn for p in model.parameters()]
    for other in ({"mode": "compile"}, {"fuse": False}, {"kernel_options": {"block_kernel": False}}):
        with pytest.raises(ConfigError, match="installed for another engine"):
            Engine(model, **other)
        assert module_classes(model) == classes and [p.is_mkldnn for p in model.parameters()] == layouts
    assert weights_digest(model) == digest and torch.equal(first.generate(x["state"], x["z_ref"], x["a_t"]), want)
    second = Engine(model)  # the same set-up: shared, nothing changes
    assert second.kernels is first.kernels and first.kernels.users == 2
    second.release()
    assert kernels.installed(model) is first.kernels and module_classes(model) == classes
    assert torch.equal(first.generate(x["state"], x["z_ref"], x["a_t"]), want)
    first.release()
    assert kernels.installed(model) is None
    Engine(model, mode="compile")  # released: another set-up may take it
