"""SV-WAM action path: the mask's consequences, the prefix cache, the sampler, batching and precision."""

import json

import pytest
import torch

from planner_service.cli import main as cli_main
from planner_service.config import ConfigError, preset
from planner_service.model.dit import distinct_rows
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import (
    SVWAM, VIDEO_BRANCH_PREFIXES, PrefixCache, cast_for_inference, check_equivalence, euler, keep_fp32)

CFG = preset("tiny")
T = CFG.schedule()[1]  # a non-trivial flow time (0.8333)


@pytest.fixture(scope="module")
def model():
    return seeded_model(CFG)


@pytest.fixture(scope="module")
def inputs():
    return CFG.dummy_inputs(batch=3, seed=1)


def max_diff(a, b):
    return float((a - b).abs().max())


def test_cached_path_matches_masked_joint_forward(model, inputs):
    i = inputs
    v_joint, v_fut = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T, mask="tensor")
    v_cached = model.action_velocity(model.encode_prefix(i["state"], i["z_ref"]), i["a_t"], T)
    v_only, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], None, T, mask="tensor")
    assert v_joint.abs().mean() > 0.1  # velocities are O(1), so the tolerance below means something
    assert max_diff(v_cached, v_joint) <= 1e-5
    assert max_diff(v_only, v_joint) <= 1e-5
    assert v_fut.shape == i["z_fut"].shape


def test_a_prompts_distinct_rows_come_in_order_with_their_log_counts():
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(4, 8, generator=g)
    context = torch.cat([tokens[:2], tokens[1:2], tokens[2:], torch.zeros(9, 8)])  # a repeated token, 9 pads
    rows, log_count = distinct_rows(context)
    assert torch.equal(rows, torch.cat([tokens, torch.zeros(1, 8)]))
    assert torch.equal(log_count, torch.tensor([1.0, 2, 1, 1, 9]).log())
    every = torch.randn(6, 8, generator=g)
    assert distinct_rows(every)[0] is every and distinct_rows(every)[1] is None


def padded_prompt_model(tokens, stored=None):
    """The tiny model with a prompt of `tokens` rows zero-padded to text_len, as Wan pads one (and a bf16 one served
    in float32 with its block weights held in bf16, where stored is bf16)."""
    model = seeded_model(CFG, 3, stored=stored)
    return model.pad_prompt(tokens).prepare()


@pytest.mark.parametrize("stored", [None, torch.bfloat16])
def test_a_zero_padded_prompt_attends_its_tokens_and_one_padding_key_with_the_same_outputs(inputs, stored):
    model, i = padded_prompt_model(5, stored), inputs
    assert model.prompt_keys == 6 and CFG.dit.text_len == 16
    merged_cache = model.encode_prefix(i["state"], i["z_ref"])
    merged = model.action_velocity(merged_cache, i["a_t"], T)
    v_joint, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T, mask="tensor")
    assert max_diff(merged, v_joint) <= 1e-5  # the cached path is still the masked joint forward
    model.prepare(merge_prompt=False)
    assert model.prompt_keys == 16
    every_cache = model.encode_prefix(i["state"], i["z_ref"])
    every = model.action_velocity(every_cache, i["a_t"], T)
    assert every.abs().mean() > 0.1  # O(1): the tolerances mean something
    assert max_diff(merged, every) <= 1e-5 and max_diff(merged_cache.k, every_cache.k) <= 1e-5
    assert not torch.equal(merged, every)  # the padding's terms summed as one product: not the same bits


def test_a_prompt_of_distinct_rows_keeps_every_key_and_the_same_bits(model, inputs):
    i = inputs
    assert model.prompt_keys == CFG.dit.text_len and model._state()["text_kv"][0].log_count is None
    got = model.sample_actions(i["state"], i["z_ref"], i["a_t"])
    model.prepare(merge_prompt=False)
    assert torch.equal(got, model.sample_actions(i["state"], i["z_ref"], i["a_t"]))
    model.prepare()


def test_block_causal_key_ranges_equal_the_explicit_mask_tensor(model, inputs):
    i = inputs
    mask = model.attention_mask(with_video=True)
    lp, na = CFG.prefix_tokens, CFG.action_tokens
    assert mask[:lp, :lp].all() and not mask[:lp, lp:].any()  # prefix sees only itself
    assert mask[lp:lp + na, :lp + na].all() and not mask[lp:lp + na, lp + na:].any()  # actions: prefix + actions
    assert mask[lp + na:].all()  # future video sees everything
    fast_a, fast_v = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T)
    ref_a, ref_v = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T, mask="tensor")
    assert max_diff(fast_a, ref_a) <= 1e-5 and max_diff(fast_v, ref_v) <= 1e-5


def test_joint_forward_without_the_mask_does_not_match(model, inputs):
    i = inputs
    v_masked, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T)
    v_full, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T, mask="none")
    assert max_diff(v_full, v_masked) > 1e-2


def test_future_video_tokens_change_nothing_in_the_action_output(model, inputs):
    i = inputs
    v_a1, v_f1 = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T)
    v_a2, v_f2 = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], 5 * torch.randn_like(i["z_fut"]), T)
    assert max_diff(v_a1, v_a2) <= 1e-6
    assert max_diff(v_f1, v_f2) > 1e-2  # while the video output does depend on them


def test_prefix_depends_on_state_and_reference_but_not_on_actions(model, inputs):
    i = inputs
    c1 = model.encode_prefix(i["state"], i["z_ref"])
    before = c1.k[:, :, :, :c1.prefix_len].clone()
    model.action_velocity(c1, i["a_t"], T)
    model.action_velocity(c1, -i["a_t"], 0.3)
    assert torch.equal(c1.k[:, :, :, :c1.prefix_len], before)  # steps only rewrite the action rows
    c2 = model.encode_prefix(i["state"], i["z_ref"] + 0.5)
    assert max_diff(c2.k[:, :, :, :c2.prefix_len], before) > 1e-3


def test_batch_of_requests_equals_single_requests(model, inputs):
    i = inputs
    batch = model.sample_actions(i["state"], i["z_ref"], i["a_t"])
    for b in range(3):
        single = model.sample_actions(i["state"][b:b + 1], i["z_ref"][b:b + 1], i["a_t"][b:b + 1])
        assert max_diff(single[0], batch[b]) <= 1e-5


def test_euler_steps_over_the_schedule_for_tensors_and_tuples():
    ts = [1.0, 0.75, 0.25, 0.0]
    x0 = torch.tensor([2.0, -1.0])
    # v(x, t) = x t: each step multiplies by (1 + (t_next - t) t), in schedule order
    expected = x0 * (1 - 0.25 * 1.0) * (1 - 0.5 * 0.75) * (1 - 0.25 * 0.25)
    assert torch.allclose(euler(lambda x, t: x * t, x0, ts), expected)
    seen = []
    a, z = euler(lambda x, t: (x[0] * t, -x[1]), (x0, x0), ts, before_step=lambda: seen.append(1))
    assert torch.allclose(a, expected) and torch.allclose(z, x0 * (1 + 0.25) * (1 + 0.5) * (1 + 0.25))
    assert len(seen) == len(ts) - 1


def test_sampler_is_euler_over_the_shifted_schedule(model, inputs):
    i = inputs
    ts = CFG.schedule()
    assert ts == pytest.approx([1.0, 5 * 0.5 / (1 + 4 * 0.5), 0.0])
    assert CFG.schedule(4) == CFG.replace(num_steps=4).schedule() and CFG.schedule(2) == ts  # ablations' step counts
    a = i["a_t"]  # two steps written out: Euler on the masked joint forward's action velocity
    a = a + (ts[1] - ts[0]) * model.joint_velocity(i["state"], i["z_ref"], a, i["z_fut"], ts[0])[0]
    a = a + (ts[2] - ts[1]) * model.joint_velocity(i["state"], i["z_ref"], a, i["z_fut"], ts[1])[0]
    got = model.sample_actions(i["state"], i["z_ref"], i["a_t"])
    assert max_diff(got, a) <= 1e-5
    assert torch.equal(got, model.sample_actions(i["state"], i["z_ref"], i["a_t"]))  # deterministic


def test_prefix_into_a_larger_preallocated_cache_equals_a_fresh_cache(model, inputs):
    i = inputs
    big = PrefixCache.allocate(CFG, 5, torch.float32, "cpu")
    fresh = model.encode_prefix(i["state"], i["z_ref"])
    view = model.encode_prefix(i["state"], i["z_ref"], cache=big)
    assert view.k.data_ptr() == big.k.data_ptr() and view.batch == 3
    assert torch.equal(view.k[:, :, :, :view.prefix_len], fresh.k[:, :, :, :fresh.prefix_len])
    assert torch.equal(model.action_velocity(view, i["a_t"], T), model.action_velocity(fresh, i["a_t"], T))
    with pytest.raises(ConfigError, match="exceeds"):
        big.view(6)


def test_per_request_flow_times_match_the_float_lookup(model, inputs):
    i = inputs
    cache = model.encode_prefix(i["state"], i["z_ref"])
    v_float = model.action_velocity(cache, i["a_t"], T)
    v_tensor = model.action_velocity(cache, i["a_t"], torch.full((3,), T))
    assert max_diff(v_float, v_tensor) <= 1e-6


def test_deployed_model_has_no_video_branch():
    with torch.device("meta"):
        full = SVWAM(CFG).state_dict()
        deployed = SVWAM(CFG, ("action",)).state_dict()
    removed = set(full) - set(deployed)
    assert removed and all(k.startswith(VIDEO_BRANCH_PREFIXES) for k in removed)
    assert not any(k.startswith(VIDEO_BRANCH_PREFIXES) for k in deployed)
    assert {k.split(".")[0] for k in deployed} == {"dit", "vae", "sv"}
    assert {"sv.state_embedder.pos", "sv.action_embedder.pos", "sv.action_head.modulation",
            "sv.prompt_context"} <= set(deployed)


def test_deployed_model_gives_the_same_actions_as_the_full_model(model, inputs):
    deployed = SVWAM(CFG, ("action",))
    deployed.load_state_dict({k: v for k, v in model.state_dict().items()
                              if not k.startswith(VIDEO_BRANCH_PREFIXES)}, strict=True)
    deployed.eval().prepare()
    i = inputs
    assert torch.equal(deployed.sample_actions(i["state"], i["z_ref"], i["a_t"]),
                       model.sample_actions(i["state"], i["z_ref"], i["a_t"]))


def test_bf16_deployment_keeps_modulation_and_heads_fp32_and_stays_close():
    model = seeded_model(CFG, 2)
    i = CFG.dummy_inputs(batch=1, seed=2)
    ref = model.action_velocity(model.encode_prefix(i["state"], i["z_ref"]), i["a_t"], T)
    cast_for_inference(model, torch.bfloat16).prepare()
    for name, p in model.named_parameters():
        assert p.dtype == (torch.float32 if keep_fp32(name) else torch.bfloat16), name
    assert model.dit.blocks[0].modulation.dtype == torch.float32
    assert model.dit.blocks[0].ffn[0].weight.dtype == torch.bfloat16
    cache = model.encode_prefix(i["state"], i["z_ref"])
    assert cache.k.dtype == torch.bfloat16
    got = model.action_velocity(cache, i["a_t"], T)
    assert got.dtype == torch.float32
    assert max_diff(got, ref) < 0.1 * float(ref.abs().max())
    v_joint, _ = model.joint_velocity(i["state"], i["z_ref"], i["a_t"], i["z_fut"], T)
    assert max_diff(got, v_joint) < 2e-2


def test_check_equivalence_command_reports_and_passes(capsys):
    assert cli_main(["check-equivalence", "--preset", "tiny"]) == 0
    out = capsys.readouterr().out
    report = json.loads(out)
    assert report["max_abs_diff_cached_vs_joint"] <= 1e-5
    assert report["max_abs_diff_unmasked_vs_joint"] > 1e-2
    assert check_equivalence("tiny", seed=5)["ok"]
