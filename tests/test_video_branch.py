"""`fit-video-branch`: a deploy checkpoint's video branch fitted with its action model frozen leaves every action
tensor bitwise as it was (so every plan), learns (the head's validation video loss falls), and imagines; on a
seeded tiny checkpoint with budgets of seconds. And on the trained embedded default's action branch, the joint
masked path (`imagine`) gives the deployed path's actions within the self-check tolerance, whatever the video
branch holds (the mask keeps the actions blind to it)."""

import json
import shutil

import numpy as np
import pytest
from safetensors.torch import load_file, save_file

from planner_service import imagine
from planner_service.checkpoint import WEIGHTS_DIR, read_config, save_checkpoint, strip_checkpoint
from planner_service.config import self_check_tolerance
from planner_service.demo.video_branch import FitConfig, check_action_branch, fit, two_branch_model
from planner_service.geometry import normalize_state
from planner_service.planner import Planner
from planner_service.preprocess import reference_patches

FAST = FitConfig(decoder_minutes=0.02, decoder_episodes=1, decoder_ticks=(3,), head_minutes=0.06, head_episodes=1,
                 samples_per_episode=2, validation_episodes=1, jobs=1, lr=3e-3)


@pytest.fixture(scope="module")
def fitted(ckpt, tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    deploy = root / "deploy"
    strip_checkpoint(ckpt, deploy)
    return deploy, fit(deploy, root / "two-branch", FAST)


def test_the_fitted_checkpoint_has_both_branches_and_the_sources_action_tensors_bitwise(fitted):
    deploy, out = fitted
    cfg = read_config(out)
    assert tuple(cfg["branches"]) == ("action", "video") and cfg["trained"] == read_config(deploy)["trained"]
    check_action_branch(deploy, out)  # raises on any difference
    record = cfg["training"]["video_branch"]
    assert record["from"]["path"] == str(deploy) and record["head_steps"] > 0
    assert record["validation_video_loss"] < record["validation_video_loss_seeded_head"]


def test_plans_are_the_sources_and_the_fitted_one_imagines(fitted):
    deploy, out = fitted
    src, two = Planner.from_checkpoint(deploy), Planner.from_checkpoint(out, imagine=True)
    x = src.cfg.dummy_inputs(batch=2, seed=3)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    a, b = src.plan(mosaics, ego, [1, 2]), two.plan(mosaics, ego, [1, 2], imagine=[True, False])
    assert all(np.array_equal(p.poses, q.poses) for p, q in zip(a, b))
    assert b[0].future.shape == (src.cfg.future_frames, src.cfg.view_height, src.cfg.mosaic_width, 3)


def test_a_rerun_reuses_the_trained_decoder_and_the_rendered_data(fitted):
    deploy, out = fitted
    again = fit(deploy, out.with_name("again"), FAST, work=out.with_name(out.name + ".work"))
    a, b = load_file(out / "model.safetensors"), load_file(again / "model.safetensors")
    decoder = [k for k in a if k.startswith(("vae.decoder.", "vae.conv2."))]
    assert decoder and all(a[k].equal(b[k]) for k in decoder)


def test_a_changed_action_tensor_is_caught(fitted, tmp_path):
    deploy, out = fitted
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    tensors = load_file(bad / "model.safetensors")
    key = next(k for k in tensors if k.startswith("dit.blocks."))
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] += 1
    save_file(tensors, bad / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(ValueError, match="action branch differs"):
        check_action_branch(deploy, bad, verify=False)
    assert json.loads((out / "config.json").read_text())["branches"] == ["action", "video"]


def test_on_the_trained_default_the_joint_path_gives_the_deployed_actions(tmp_path):
    model, _, cfg = two_branch_model(WEIGHTS_DIR / "demo", seed=1)  # trained actions, a seeded video branch
    out = tmp_path / "two-branch"
    save_checkpoint(model.state_dict(), cfg, out, ("action", "video"), dtype=cfg.dtype, name="trained-plus-seeded")
    check_action_branch(WEIGHTS_DIR / "demo", out)
    planner = Planner.from_checkpoint(out, imagine=True)
    x = cfg.dummy_inputs(batch=2, seed=4)
    state = normalize_state(x["ego_states"], cfg)
    z_ref = planner.model.vae.encode_patches(reference_patches(x["mosaics"].numpy(), planner.model.vae.dtype))
    noise_a, noise_z = imagine.joint_noise(cfg, [5, 6])
    joint, _ = imagine.joint_sample(planner.model, state, z_ref, noise_a, noise_z)
    deployed = planner.engine.generate(state, z_ref, noise_a)
    assert float((joint - deployed).abs().max() / deployed.abs().max()) <= self_check_tolerance(planner.dtype_name)
