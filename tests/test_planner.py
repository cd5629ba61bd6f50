"""The planner: seeded, batch-independent trajectories, the pipeline's wiring, timings and the start-up self-check."""

import numpy as np
import pytest
import torch

from planner_service.checkpoint import load_checkpoint, make_demo_checkpoint
from planner_service.config import ConfigError, dtype_name
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.planner import PlanAborted, Planner, serving_dtype
from planner_service.preprocess import reference_clip
from planner_service.responses import model_info


@pytest.fixture(scope="module")
def planner(ckpt):
    return Planner.from_checkpoint(ckpt, max_batch_size=4)


@pytest.fixture(scope="module")
def inputs(planner):
    x = planner.cfg.dummy_inputs(batch=3, seed=4)
    return x["mosaics"].numpy(), x["ego_states"].numpy()


def test_same_seed_same_trajectory_whatever_the_batch(planner, inputs):
    mosaics, ego = inputs
    same = np.repeat(mosaics[:1], 3, 0), np.repeat(ego[:1], 3, 0)
    batch = planner.plan(*same, [5, 6, 5])
    single = planner.plan(mosaics[:1], ego[:1], [5])[0]
    np.testing.assert_allclose(batch[0].poses, batch[2].poses, atol=1e-6)
    np.testing.assert_allclose(batch[0].poses, single.poses, atol=1e-4)
    np.testing.assert_array_equal(single.poses, planner.plan(mosaics[:1], ego[:1], [5])[0].poses)
    assert not np.allclose(batch[0].poses, batch[1].poses)


def test_batch_of_requests_equals_each_request_alone(planner, inputs):
    mosaics, ego = inputs
    batch = planner.plan(mosaics, ego, [1, 2, 3])
    for i, p in enumerate(batch):
        alone = planner.plan(mosaics[i:i + 1], ego[i:i + 1], [i + 1])[0]
        np.testing.assert_allclose(p.poses, alone.poses, atol=1e-4)
        assert p.seed == i + 1


def test_requests_given_as_frame_sequences_plan_exactly_like_the_stacked_array(planner, inputs):
    mosaics, ego = inputs
    stacked = planner.plan(mosaics[:2], ego[:2], [1, 2])
    as_frames = planner.plan([list(mosaics[0]), [m.copy() for m in mosaics[1]]], ego[:2], [1, 2])
    alone = planner.plan([mosaics[0]], ego[:1], [1])
    for a, b in zip(stacked, as_frames):
        np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_allclose(alone[0].poses, stacked[0].poses, atol=1e-4)


def test_poses_are_the_se2_integral_of_the_denormalized_sample(planner, inputs):
    mosaics, ego = inputs
    cfg, model = planner.cfg, planner.model
    noise = torch.randn(cfg.action_tokens, 3, generator=torch.Generator().manual_seed(9))[None]
    z_ref = model.vae.encode(reference_clip(mosaics[:1]))
    a0 = model.sample_actions(normalize_state(torch.as_tensor(ego[:1]), cfg), z_ref, noise)
    expected = integrate_se2(denormalize_actions(a0, cfg))[0].numpy()
    np.testing.assert_allclose(planner.plan(mosaics[:1], ego[:1], [9])[0].poses, expected, atol=1e-5)


def test_plan_times_navsim_prefix_and_stage_timings(planner, inputs):
    p = planner.plan(inputs[0][:1], inputs[1][:1], [0])[0]
    assert p.poses.shape == (12, 3) and p.navsim.shape == (8, 3)
    np.testing.assert_array_equal(p.navsim, p.poses[:8])
    np.testing.assert_allclose(p.times, 0.5 * np.arange(1, 13))
    t = p.timing_ms
    assert min(t["vis_enc"], t["core_gen"], t["other"]) > 0
    assert t["vis_enc"] + t["core_gen"] + t["other"] == pytest.approx(t["total"], rel=1e-6)


def test_wrong_input_shapes_are_refused(planner, inputs):
    with pytest.raises(ConfigError, match="mosaics"):
        planner.plan(inputs[0][:1, :3], inputs[1][:1], [0])
    with pytest.raises(ConfigError, match="ego_states"):
        planner.plan(inputs[0][:1], inputs[1][:1, :, :6], [0])


def test_deploy_load_has_no_video_branch_and_passes_the_self_check(planner):
    assert planner.model.branches == ("action",)
    assert not any(k.startswith(("dit.head.", "vae.decoder.", "vae.conv2.")) for k in planner.model.state_dict())
    assert planner.info.trained is False and len(planner.info.sha256) == 64
    report = planner.self_check()
    assert report["max_rel_diff"] <= 1e-5 and report["ok"] and report["tolerance"] == 1e-4


def test_self_check_catches_a_cache_that_disagrees_with_the_masked_forward(planner, monkeypatch):
    real = planner.model.encode_prefix
    monkeypatch.setattr(planner.model, "encode_prefix", lambda state, z, cache=None: real(state, z + 0.5, cache))
    report = planner.self_check()  # a stale prefix in the cache
    assert report["max_rel_diff"] > 1e-3 and not report["ok"]


def test_a_bf16_checkpoint_computes_in_bf16_only_where_the_device_has_native_bf16(tmp_path):
    native = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    want = torch.bfloat16 if native else torch.float32  # an AVX2-only CPU widens to float32
    assert serving_dtype("bfloat16", "cpu") == want and serving_dtype("float32", "cpu") == torch.float32
    make_demo_checkpoint(tmp_path / "bf16", preset="tiny", dtype="bfloat16")
    default = Planner.from_checkpoint(tmp_path / "bf16")
    assert default.model.compute_dtype == want and default.card()["dtype"] == default.dtype_name == dtype_name(want)
    assert Planner.from_checkpoint(tmp_path / "bf16", dtype="bfloat16").model.compute_dtype == torch.bfloat16


def test_a_dtype_has_one_spelling_torchs_and_names_from_outside_are_checked():
    assert dtype_name(torch.bfloat16) == dtype_name("bf16") == dtype_name("bfloat16") == "bfloat16"
    assert dtype_name(torch.int64) == "int64"  # any tensor's dtype has a name (checkpoint messages)
    with pytest.raises(ConfigError, match="unknown dtype 'int64'"):
        dtype_name("int64")  # a string names a serving dtype


def test_bfloat16_planner_plans_and_stays_close_to_float32(ckpt, planner, inputs):
    bf16 = Planner.from_checkpoint(ckpt, dtype="bfloat16")
    assert bf16.model.compute_dtype == torch.bfloat16
    a = bf16.plan(inputs[0][:1], inputs[1][:1], [3])[0].poses
    b = planner.plan(inputs[0][:1], inputs[1][:1], [3])[0].poses
    assert np.isfinite(a).all()
    report = bf16.self_check()
    assert report["tolerance"] == pytest.approx(1e-2) and report["ok"]  # the start-up tolerance for 16-bit weights
    assert np.abs(a - b).max() < 0.1 * np.abs(b).max()


@pytest.mark.parametrize("stop_at, asked", [("vis_enc", ["vis_enc"]), ("prefix", ["vis_enc", "prefix"]),
                                             ("step", ["vis_enc", "prefix", "step"])])
def test_abort_is_asked_before_every_stage_and_stops_the_plan_there(planner, inputs, stop_at, asked):
    seen = []

    def abort(stage):
        seen.append(stage)
        return stage == stop_at

    with pytest.raises(PlanAborted) as err:
        planner.plan(inputs[0][:1], inputs[1][:1], [0], abort=abort)
    assert err.value.stage == stop_at and seen == asked
    seen.clear()
    planner.plan(inputs[0][:1], inputs[1][:1], [0], abort=lambda s: seen.append(s) and False)
    assert seen == ["vis_enc", "prefix"] + ["step"] * planner.cfg.num_steps


def test_a_model_built_in_memory_plans_and_describes_itself(ckpt):
    model, _ = load_checkpoint(ckpt, branches=("action",))
    p = Planner(model, model.cfg)  # no checkpoint info
    x = p.cfg.dummy_inputs(batch=1, seed=0)
    assert np.isfinite(p.plan(x["mosaics"].numpy(), x["ego_states"].numpy(), [0])[0].poses).all()
    card = p.card()
    assert card["name"] == "sv-wam-tiny-in-memory" and card["trained"] is False and len(card["sha256"]) == 64
    assert card["dtype"] == "float32" and card["engine"] == "eager" and card["branches"] == ["action"]
    assert card["parameters"] == sum(t.numel() for t in model.parameters())
    assert model_info(card) == {k: card[k] for k in ("name", "version", "sha256", "trained")}
    assert p.self_check()["ok"]
    with torch.no_grad():
        model.sv.action_head.head.bias.add_(1.0)
    assert Planner(model, model.cfg).card()["sha256"] != card["sha256"]  # the digest follows the weights


def test_card_of_a_checkpoint_names_the_checkpoint(planner):
    card = planner.card()
    assert (card["name"], card["sha256"], card["trained"]) == (planner.info.name, planner.info.sha256, False)
    assert card["max_batch_size"] == 4 and card["preset"] == "tiny" and card["device"] == "cpu"
