"""The demo world: determinism, camera geometry, expert targets in SE(2), the trainer's forward and step, and a
train-demo checkpoint that loads, strips and serves."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from planner_service.bench.clock import cpu_model
from planner_service.checkpoint import (WEIGHTS_DIR, default_checkpoint_dir, read_config, read_state_dict,
                                        strip_checkpoint, verify_checkpoint)
from planner_service.cli import main
from planner_service.config import ConfigError, preset
from planner_service.demo import autoencoder
from planner_service.demo.action_attention import velocity_and_attention
from planner_service.demo.cameras import Scene, rig, render_views, view_rig
from planner_service.demo.closed_loop import closed_loop, drive_episode, expert_plan
from planner_service.demo.data import LatentDataset, build_dataset, relative_pose, sample_at, split_seeds, targets
from planner_service.demo.evaluate import evaluate, markdown
from planner_service.demo.export import export_checkpoint, training_start
from planner_service.demo.runner import ModelRunner
from planner_service.demo.tracker import tracker
from planner_service.demo.train import (AY, TrainConfig, braking, demo_config, drop_lateral_state, epoch_order,
                                        flow_loss, flow_times, make_optimizer, rollout_episodes, training_model)
from planner_service.demo.world import Frame, World, expert_episode, expert_future, perturbed_episode
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_actions, normalize_state
from planner_service.planner import Planner, serving_dtype
from planner_service.preprocess import reference_clip

TINY = preset("tiny")
DEMO = preset("demo")


def test_world_is_deterministic_per_seed():
    a, b, c = expert_episode(7, 20), expert_episode(7, 20), expert_episode(8, 20)
    for fa, fb in zip(a.frames, b.frames):
        assert fa.ego == fb.ego and fa.command == fb.command and np.array_equal(fa.cars, fb.cars)
    assert np.array_equal(a.road.k, b.road.k)
    assert not np.array_equal(a.road.k, c.road.k) or a.frames[-1].ego != c.frames[-1].ego
    cams = view_rig(TINY)
    va = render_views(a.frames[5], Scene(a.road), cams)
    vb = render_views(b.frames[5], Scene(b.road), cams)
    assert all(np.array_equal(x, y) for x, y in zip(va, vb))


def _camera(name, cams):
    return next(c for c in cams if c.name == name)


@pytest.mark.parametrize("cams", [rig(), view_rig(DEMO)], ids=["1920x1080", "view"])
def test_a_point_straight_ahead_projects_to_the_front_views_centre_column(cams):
    front = _camera("front", cams)
    ahead = np.array([[30.0, 0.0, 1.0]])
    u, v = front.project(front.to_camera(ahead))[0]
    assert abs(u - front.width / 2) <= 0.5 and 0 <= v < front.height
    rear = _camera("rear", cams)
    assert rear.to_camera(ahead)[0, 2] < 0  # behind the rear camera: not seen


def test_the_rear_camera_sees_what_is_behind():
    cams = view_rig(DEMO)
    rear, front = _camera("rear", cams), _camera("front", cams)
    behind = np.array([[-25.0, 0.0, 0.8]])
    pc = rear.to_camera(behind)
    u, v = rear.project(pc)[0]
    assert pc[0, 2] > 0 and abs(u - rear.width / 2) <= 0.5 and 0 <= v < rear.height
    assert front.to_camera(behind)[0, 2] < 0
    # a car 12 m behind the ego in its lane shows in the rear view and in no front view
    frame = Frame(t=0, ego=(0.0, 0.0, 0.0), v=0, a=0, kappa=0, s=0, d=0, command="straight",
                  cars=np.array([[-12.0, 0.0, 0.0]]), colors=np.array([[255, 0, 0]], np.uint8))
    empty = Frame(**{**frame.__dict__, "cars": np.zeros((0, 3)), "colors": np.zeros((0, 3), np.uint8)})
    road = World(1).road
    scene = Scene(road)
    with_car = dict(zip(DEMO.cameras, render_views(frame, scene, cams)))
    without = dict(zip(DEMO.cameras, render_views(empty, scene, cams)))
    changed = {n for n in DEMO.cameras if not np.array_equal(with_car[n], without[n])}
    assert "rear" in changed and not changed & {"front", "front_left", "front_right"}


def test_perturbed_episodes_leave_the_lane_centre_and_label_the_clean_experts_recovery():
    a, b = perturbed_episode(3, 16, 12), perturbed_episode(3, 16, 12)
    assert [f.ego for f in a.frames] == [f.ego for f in b.frames]
    assert [f.ego for f in a.futures[9]] == [f.ego for f in b.futures[9]]
    clean = expert_episode(3, 16)
    off = [abs(f.d - a.road.lane_offset(a.road.lane_of(f.d))) for f in a.frames]
    assert max(off) > 0.3  # the disturbance moves the ego off the centre the clean expert keeps
    assert max(abs(f.d - g.d) for f, g in zip(a.frames, clean.frames)) > 0.3
    # a label is the expert's own drive from that state: the first recorded tick equals the clean episode's future
    assert [f.ego for f in a.futures[0]] == [f.ego for f in clean.frames[1:13]]


def test_expert_future_leaves_the_world_untouched_and_is_what_the_expert_then_drives():
    w = World(4)
    for _ in range(5):
        w.advance()
    before, t = w.frame(), w.t
    future = expert_future(w, 6)
    assert w.frame().ego == before.ego and w.t == t
    driven = [w.advance() for _ in range(6)]
    assert [f.ego for f in driven] == [f.ego for f in future]
    assert [f.command for f in driven] == [f.command for f in future]


@pytest.mark.parametrize("episode", [expert_episode(11, 30), perturbed_episode(11, 18, 12)],
                         ids=["expert", "perturbed"])
def test_expert_actions_integrate_to_its_poses_and_survive_normalization(episode):
    ep = episode
    for k in (3, 10, 15):
        poses, actions = targets(ep, k)
        got = integrate_se2(torch.from_numpy(actions)).numpy()
        assert np.abs(got - poses).max() < 1e-4
        back = denormalize_actions(normalize_actions(actions, DEMO), DEMO).numpy()
        assert np.abs(integrate_se2(torch.from_numpy(back)).numpy() - poses).max() < 1e-4
        assert poses[-1, 0] > 0  # driving forward


def test_expert_changes_lane_on_command_and_drives_safely():
    changed = 0
    for seed in range(12):
        w = World(seed)
        start_lane = int(w.road.lane_of(w.ego.d))
        for _ in range(40):
            w.advance()
            assert not w.collision() and not w.off_road()
        if w.route.lane is not None and int(w.road.lane_of(w.ego.d)) == w.route.lane != start_lane:
            changed += 1
    assert changed >= 2


def test_sample_is_in_the_planners_shapes_and_units():
    ep = expert_episode(5, 20)
    s = sample_at(ep, 3, TINY, with_future=True)
    assert s["mosaics"].shape == (4, TINY.view_height, TINY.mosaic_width, 3) and s["mosaics"].dtype == np.uint8
    assert s["future"].shape == (TINY.future_frames, TINY.view_height, TINY.mosaic_width, 3)
    assert s["ego_states"].shape == (4, 8) and s["ego_states"][:, :4].sum(1).tolist() == [1.0] * 4
    assert s["poses"].shape == (12, 3) and s["actions_norm"].shape == (12, 3)
    assert abs(s["ego_states"][-1, 4] * 0.5 - s["actions"][0, 0]) < 1.5  # first step ~ speed x 0.5 s


def _tiny_model():
    return training_model(TrainConfig(preset="tiny"), TINY.replace(dtype="float32"))


def test_training_forward_equals_the_models_masked_joint_forward():
    model = _tiny_model().eval().prepare()
    x = TINY.dummy_inputs(batch=2)
    a = torch.stack([x["a_t"], x["a_t"].flip(1)], 1)  # two draws per sample
    t = torch.tensor([[0.8333, 0.3], [0.8333, 0.7]])
    with torch.no_grad():
        va, vz = model.training_velocity(x["state"], x["z_ref"], a, t, x["z_fut"])
        ra, rz = model.joint_velocity(x["state"], x["z_ref"], x["a_t"], x["z_fut"], 0.8333, mask="tensor")
        rb, _ = model.joint_velocity(x["state"][1:], x["z_ref"][1:], x["a_t"][1:].flip(1), None, 0.7, mask="tensor")
    assert (va[:, 0] - ra).abs().max() < 1e-5 and (vz - rz).abs().max() < 1e-5
    assert (va[1:, 1] - rb).abs().max() < 1e-5


def test_the_training_forwards_key_ranges_are_its_mask_tensor():
    model = _tiny_model().eval()
    x = TINY.dummy_inputs(batch=2, seed=4)
    t = torch.tensor([[0.9], [0.2]])
    with torch.no_grad():
        va, vz = model.training_velocity(x["state"], x["z_ref"], x["a_t"][:, None], t, x["z_fut"])
        ta, tz = model.training_velocity(x["state"], x["z_ref"], x["a_t"][:, None], t, x["z_fut"], mask="tensor")
    assert (va - ta).abs().max() < 1e-5 and (vz - tz).abs().max() < 1e-5
    # one draw: the draws' mask is the joint sequence's action-centered mask
    assert torch.equal(model.attention_mask(True, draws=1), model.attention_mask(True))


def test_the_training_forward_trains_every_parameter_but_the_frozen_vae():
    """Gradients reach the text and time embeddings too (the inference forms read them from `prepare()`, built
    without gradients), and the VAE's encoder is frozen."""
    model = _tiny_model().train()
    x = TINY.dummy_inputs(batch=2, seed=5)
    a = torch.stack([x["a_t"], -x["a_t"]], 1)
    va, vz = model.training_velocity(x["state"], x["z_ref"], a, torch.tensor([[0.9, 0.4], [0.5, 0.1]]), x["z_fut"])
    (va.square().mean() + vz.square().mean()).backward()
    for name, p in model.named_parameters():
        if name.startswith("vae."):
            assert p.grad is None and not p.requires_grad, name
        else:
            assert p.grad is not None and p.grad.abs().max() > 0, name


def test_one_training_step_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = _tiny_model().train()
    opt = make_optimizer(model, TrainConfig(lr=1e-3, weight_decay=0.0))
    x = TINY.dummy_inputs(batch=4, seed=1)
    batch = {"state": x["state"], "actions": x["a_t"].clamp(-1, 1), "z_ref": x["z_ref"], "z_fut": x["z_fut"]}

    def loss():
        return flow_loss(model, batch, 2, torch.Generator().manual_seed(0), 0.5, with_video=True)[0]

    before = loss()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = loss()
    assert float(after) < float(before.detach())


@pytest.mark.slow
def test_a_train_demo_checkpoint_loads_strips_and_serves(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train-demo", str(out), "--preset", "tiny", "--steps", "3", "--episodes", "1",
                 "--samples-per-episode", "2", "--video-share", "0.5", "--batch", "2", "--draws", "2",
                 "--video-every", "1", "--no-progress"]) == 0
    ckpt = out / "latest"
    info = verify_checkpoint(ckpt)
    assert info.trained is True and info.branches == ("action", "video")
    assert read_config(ckpt)["training"]["steps"] == 3
    native_bf16 = serving_dtype("bfloat16", "cpu") == torch.bfloat16
    assert read_config(ckpt)["training"]["autocast"] is native_bf16  # float32 on an AVX2-only CPU
    # training continues from a checkpoint: every tensor of it loads into the trainer's model (strictly)
    # (with one following scene added to the given data: its own folder, recorded as such)
    assert main(["train-demo", str(tmp_path / "more"), "--preset", "tiny", "--steps", "1", "--data",
                 str(out / "data" / "part-0"), "--batch", "2", "--draws", "2", "--init", str(ckpt),
                 "--leader-episodes", "1", "--samples-per-episode", "2", "--no-progress"]) == 0
    assert read_config(tmp_path / "more" / "latest")["training"]["init"] == str(ckpt)
    follow = json.loads((tmp_path / "more" / "follow" / "part-0" / "meta.json").read_text())
    assert follow["slow_leader"] is True and follow["seeds"] == [600_000] and follow["samples"] == 2
    exported = verify_checkpoint(export_checkpoint(ckpt, tmp_path / "bf16"))
    assert exported.weights_dtype == "bfloat16" and exported.trained and exported.branches == ("action", "video")
    report = strip_checkpoint(ckpt, tmp_path / "deploy")
    assert report.info.branches == ("action",) and read_config(tmp_path / "deploy")["training"]["preset"] == "tiny"
    planner = Planner.from_checkpoint(tmp_path / "deploy")
    assert planner.card()["trained"] is True
    ep = expert_episode(0, 20)
    s = sample_at(ep, 3, TINY)
    plan = planner.plan(s["mosaics"][None], s["ego_states"][None], [0])[0]
    assert plan.poses.shape == (12, 3) and np.isfinite(plan.poses).all()
    # and the deploy form is a training start again: its action tensors exactly, its encoder and statistics
    init, vae = training_start(tmp_path / "deploy", tmp_path / "start")
    served = read_state_dict(tmp_path / "deploy", ("action",), "cpu", dtype=torch.float32)[0]
    started = read_state_dict(init, ("action", "video"), "cpu")[0]
    assert all(started[k].equal(v) for k, v in served.items()) and set(started) > set(served)
    tc = TrainConfig(preset="tiny", vae=str(vae))
    assert demo_config(tc) == verify_checkpoint(tmp_path / "deploy").config
    encoder = training_model(tc, demo_config(tc)).vae.state_dict()
    assert all(encoder[k.removeprefix("vae.")].equal(v) for k, v in served.items() if k.startswith("vae."))
    assert main(["train-demo", str(tmp_path / "continued"), "--preset", "tiny", "--steps", "1", "--vae", str(vae),
                 "--init", str(init), "--data", str(out / "data" / "part-0"), "--batch", "2", "--draws", "2",
                 "--video-every", "0", "--no-progress"]) == 0


def test_the_tracker_follows_a_straight_plan():
    plan = np.stack([np.arange(1, 13) * 5.0, np.zeros(12), np.zeros(12)], -1)
    kappa, a = tracker(plan, 10.0)
    assert abs(kappa) < 1e-9 and abs(a) < 1e-6
    left = plan.copy()
    left[:, 1] = np.linspace(0.2, 3.0, 12)
    assert tracker(left, 10.0)[0] > 0
    assert math.isfinite(tracker(np.zeros((12, 3)), 0.0)[1])


def test_the_embedded_default_is_the_trained_demo_and_verifies():
    path = default_checkpoint_dir()
    assert path == WEIGHTS_DIR / "demo"
    info = verify_checkpoint(path)  # every file's sha256 against the manifest
    assert info.trained is True and info.config.name == "demo" and info.weights_dtype == "bfloat16"
    assert info.branches == ("action",)  # the deploy form: the two-branch one is rebuilt by the recipe
    training = read_config(path)["training"]
    assert training["preset"] == "demo" and training["step"] > 0 and training["vae"]  # the trained demo VAE
    assert sum(f.stat().st_size for f in path.iterdir()) < 14e6  # within what the binary budget had left


def test_state_dropout_zeroes_only_the_lateral_acceleration_of_the_dropped_samples():
    raw = torch.tensor([[0, 1, 0, 0, 10.0, 0, 0.5, 1.2]]).repeat(64, 4, 1)  # (64, history, 8)
    state = normalize_state(raw, DEMO)
    out = drop_lateral_state(state, DEMO, 0.5, torch.Generator().manual_seed(0))
    zero = normalize_state(torch.zeros(1, 8), DEMO)[0, AY]
    dropped = (out[:, :, AY] == zero).all(1)
    assert 10 < int(dropped.sum()) < 54  # about half, every history tick of a dropped sample
    assert torch.equal(out[~dropped], state[~dropped])
    keep = [i for i in range(8) if i != AY]
    assert torch.equal(out[:, :, keep], state[:, :, keep])
    assert torch.equal(drop_lateral_state(state, DEMO, 0.0, torch.Generator()), state)


def test_the_action_attention_probe_runs_the_training_forward_and_its_weights_are_distributions():
    model = _tiny_model().eval()
    x = TINY.dummy_inputs(batch=2, seed=3)
    t = TINY.schedule()[1]
    with torch.no_grad():
        ref, _ = model.training_velocity(x["state"], x["z_ref"], x["a_t"][:, None], torch.full((2, 1), t))
    v, weights = velocity_and_attention(model, x["state"], x["z_ref"], x["a_t"], t)
    assert (v - ref[:, 0]).abs().max() < 1e-5
    assert len(weights) == TINY.dit.num_layers
    for w in weights:
        assert w.shape == (2, TINY.dit.num_heads, TINY.action_tokens, TINY.prefix_tokens + TINY.action_tokens)
        assert torch.allclose(w.sum(-1), torch.ones(()), atol=1e-5)


def test_training_times_follow_the_samplers_schedule_or_the_chosen_shift():
    g = torch.Generator().manual_seed(0)
    t5, t50 = flow_times(20000, DEMO.flow_shift, g), flow_times(20000, 50.0, g)
    assert ((t5 >= 0) & (t5 <= 1)).all() and ((t50 >= 0) & (t50 <= 1)).all()
    # shift a maps u = 1/2 to a / (a + 1): the sampler's midpoint (5/6 at a = 5) splits its draws in half
    assert abs(float((t5 > DEMO.schedule()[1]).float().mean()) - 0.5) < 0.02
    assert float((t50 > 0.9).float().mean()) > 0.8


def test_a_perturbed_dataset_holds_the_clean_experts_labels_of_the_disturbed_states(tmp_path):
    meta = build_dataset(tmp_path, autoencoder.encoder_model(TINY).vae, TINY, [21], samples_per_episode=2,
                         video_share=0.5, perturbed_share=1.0)
    assert meta["perturbed_episodes"] == 1 and meta["samples"] == 2 and meta["video_samples"] == 1
    shard = torch.load(tmp_path / "shard-000021.pt", weights_only=True)
    assert shard["perturbed"].all()
    ep = perturbed_episode(21, TINY.history + 1, 12)
    for i, k in enumerate(shard["tick"].tolist()):
        _, actions = targets(ep, k)
        assert torch.allclose(shard["actions"][i], normalize_actions(actions, TINY).float(), atol=1e-6)
    data = LatentDataset(tmp_path)
    assert len(data) == 2 and len(data.fut_index) == 1
    assert data.z_fut.shape[2] == TINY.fut_latent_frames


def test_the_demo_vae_trained_as_an_autoencoder_reconstructs_better_and_its_statistics_round_trip(tmp_path):
    data = autoencoder.mosaic_histories(TINY, [3, 4], [3, 6])
    vae, history = autoencoder.train(TINY, data, minutes=5, batch=4, max_steps=20, seed=1)
    assert history[0]["step"] == 1 and history[-1]["step"] == 20
    assert history[-1]["l1"] < 0.7 * history[0]["l1"]
    mean, std = autoencoder.latent_stats(vae, data)
    assert len(mean) == len(std) == TINY.vae.z_dim and min(std) > 0
    path = autoencoder.save(vae, mean, std, tmp_path / "vae.pt", history)
    cfg, sd = autoencoder.load(path, TINY)
    assert cfg.vae.latents_mean == tuple(mean) and cfg.vae.latents_std == tuple(std)
    assert all(torch.equal(sd[k], v.float()) for k, v in vae.state_dict().items())
    with torch.no_grad():  # the served encode normalizes with the calibrated statistics
        z = type(vae)(cfg.vae).eval()
        z.load_state_dict(sd)
        clip = reference_clip(data[0]["mosaics"][None])
        mu = autoencoder.encode_mu(z, clip)
        want = (mu - torch.tensor(mean).view(1, -1, 1, 1, 1)) / torch.tensor(std).view(1, -1, 1, 1, 1)
        torch.testing.assert_close(z.encode(clip), want, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_train_demo_with_a_trained_vae_serves_its_weights_and_statistics(tmp_path):
    out = tmp_path / "run"
    assert main(["train-demo", str(out), "--preset", "tiny", "--steps", "2", "--episodes", "1",
                 "--samples-per-episode", "2", "--batch", "2", "--draws", "2", "--vae-minutes", "1",
                 "--vae-steps", "3", "--vae-episodes", "2", "--no-progress",
                 "--image-path", "direct"]) == 0  # the cheaper render: what is tested here is the VAE's way
    cfg, sd = autoencoder.load(out / "vae.pt", TINY)
    ckpt_cfg = read_config(out / "latest")["planner"]
    assert ckpt_cfg.vae == cfg.vae  # the checkpoint's config carries the trained VAE's statistics
    weights, _ = read_state_dict(out / "latest", ("action", "video"), dtype=torch.float32)
    assert all(torch.equal(weights[f"vae.{k}"], v) for k, v in sd.items())
    assert read_config(out / "latest")["training"]["vae"] == str(out / "vae.pt")


def test_a_dagger_round_records_the_models_own_states_labelled_by_the_expert(ckpt, tmp_path):
    runner = ModelRunner(ckpt)
    cfg = runner.cfg
    # the expert's futures are recorded on copies: the same driving with and without them
    plain, _, _ = drive_episode("constant_velocity", 5, cfg, 6, runner)
    record, ep, _ = drive_episode("constant_velocity", 5, cfg, 6, runner, horizon=12)
    assert record == plain and len(ep.futures) == len(ep.frames)
    # the model drives: its plans move the ego, and every visited state is labelled with the expert's future
    record, ep, mosaics = drive_episode("model", 7, cfg, 4, runner, horizon=12)
    assert len(ep.frames) == len(ep.futures) == len(mosaics) == cfg.history + record["ticks"]
    k = cfg.history
    world = World(7)
    for _ in range(k):
        world.advance()
    assert ep.frames[k].ego != world.frame().ego  # a model tick: not where the expert would have been
    expert = expert_episode(7, 13)  # before the model drives, the labels are the expert's own next ticks
    assert [f.ego for f in ep.futures[0]] == [f.ego for f in expert.frames[1:13]]
    assert all(fut[0].t == pytest.approx(f.t + 0.5) for f, fut in zip(ep.frames, ep.futures))
    records = []
    meta = build_dataset(tmp_path, autoencoder.encoder_model(cfg).vae, cfg, [7], video_share=0.5,
                         episode_fn=rollout_episodes(ckpt, seconds=2.0, stride=2, records=records))
    assert len(records) == 1 and records[0]["seed"] == 7
    shard = torch.load(tmp_path / "shard-000007.pt", weights_only=True)
    ticks = shard["tick"].tolist()
    assert ticks == list(range(cfg.history - 1, cfg.history + records[0]["ticks"], 2)) and meta["samples"] == len(ticks)
    _, ep, _ = drive_episode("model", 7, cfg, 4, runner, horizon=12)
    for i, k in enumerate(ticks):
        _, actions = targets(ep, k)
        assert torch.allclose(shard["actions"][i], normalize_actions(actions, cfg).float(), atol=1e-6)
    assert len(LatentDataset(tmp_path)) == len(ticks)


def test_the_expert_drives_the_closed_loop_without_a_failure_and_scores_one():
    res = closed_loop("expert", [3, 4], TINY, seconds=6.0)
    assert res["episodes"] == 2 and res["failure_rate"] == 0 and res["lane_keeping"] == 1.0 and res["score"] == 1.0
    assert all(e["ticks"] == 12 and e["progress_m"] > 20 for e in res["per_episode"])
    cv = closed_loop("constant_velocity", [3, 4], TINY, seconds=6.0,
                     expert_progress={e["seed"]: e["progress_m"] for e in res["per_episode"]})
    assert all(0 < e["progress"] <= 1 for e in cv["per_episode"])


def test_the_tracker_on_the_experts_own_plans_drives_curves_and_lane_changes_without_a_failure():
    """The closed loop's tracker is not what fails: fed the expert's 12 next poses each tick (seed 0 and 2 change
    lanes, seed 4 has a curve of radius ~31 m), it keeps the road, the lanes and nearly the expert's progress, and
    completes the commanded lane changes the expert completes (lane keeping counts no tick for its command alone)."""
    seeds = [0, 2, 4]
    expert = closed_loop("expert", seeds, TINY, seconds=20.0)
    completed = {e["seed"]: e["lane_change_completed"] for e in expert["per_episode"]}
    assert completed == {0: True, 2: True, 4: False}
    res = closed_loop("expert_plans", seeds, TINY, seconds=20.0, expert_completed=completed,
                      expert_progress={e["seed"]: e["progress_m"] for e in expert["per_episode"]})
    assert res["failure_rate"] == 0 and res["lane_keeping"] == 1.0
    assert res["lane_change_episodes"] == 2 and res["lane_change_completion"] == 1.0 and res["wrong_way_rate"] == 0
    assert all(e["ticks"] == 40 and e["progress"] > 0.85 for e in res["per_episode"])
    w = World(4)
    plan = expert_plan(w)
    assert plan.shape == (12, 3) and plan[0, 0] > 0 and (w.ego.x, w.ego.s) == (World(4).ego.x, World(4).ego.s)


def test_braking_samples_are_the_slowing_ones_and_the_weighted_epoch_draws_them_that_much_more_often():
    dt = TINY.action_dt

    def actions(speeds):  # straight ahead at these per-step speeds (m/s)
        return torch.tensor([[v * dt, 0.0, 0.0] for v in speeds], dtype=torch.float32)

    cruise, brake, ease = actions([8.0] * 12), actions(np.linspace(8.0, 5.0, 12)), actions(np.linspace(8.0, 7.0, 12))
    norm = normalize_actions(torch.stack([cruise, brake, ease]), TINY)
    assert braking(norm, TINY).tolist() == [False, True, False]
    data = type("Data", (), {"actions": norm.repeat_interleave(1000, dim=0), "__len__": lambda self: 3000})()
    # 1000 samples of each kind, the braking ones at 1000..1999
    g = torch.Generator().manual_seed(0)
    assert torch.equal(epoch_order(data, TINY, 0.0, g).sort().values, torch.arange(3000))
    idx = epoch_order(data, TINY, 3.0, g)
    share = ((idx >= 1000) & (idx < 2000)).double().mean().item()
    assert len(idx) == 3000 and abs(share - 4 / 6) < 0.03  # weight 4 against 1 + 1


def test_a_following_scene_adds_one_slower_vehicle_ahead_and_the_expert_brakes_behind_it_safely():
    for seed in range(600_000, 600_008):
        plain, follow = World(seed), World(seed, slow_leader=True)
        assert np.array_equal(plain.road.k, follow.road.k)
        assert follow.ego == plain.ego and follow.route == plain.route  # the rest of the seed's world is unchanged
        lead = follow.cars[-1]
        assert lead.lane == follow.ego_lane and 25 <= lead.s - follow.ego.s <= 55 and lead.v < 0.71 * follow.ego.v
        assert not any(c.lane == lead.lane and 0 < abs(c.s - lead.s) < 14 for c in follow.cars[:-1])
        v0, gaps = follow.ego.v, []
        for _ in range(30):
            f = follow.advance()
            assert not follow.collision() and not follow.off_road()
            rel = relative_pose(np.array(f.ego), f.cars)
            gaps.append(min([x for x, y, _ in rel if x > 0 and abs(y) < 1.8], default=np.inf))
        assert min(gaps) < 30  # it closes up ...
        if follow.route.lane is None:  # ... and, where it stays in the lane, ends slower than it started
            assert follow.ego.v < v0
    a, b = World(600_001, slow_leader=True), World(600_001, slow_leader=True)
    assert [(c.s, c.v, c.lane) for c in a.cars] == [(c.s, c.v, c.lane) for c in b.cars]


def test_eval_demo_checks_joint_against_cached_on_two_branches_and_says_so_when_stripped(ckpt, tmp_path):
    kw = dict(scenes_n=2, episodes=1, seconds=1.0, steps=[2], joint_scenes=1, batch=2, state_only_steps=0,
              image_path="direct", episode_skip=3)  # the cheaper render: the two forms are compared, not the path
    full = evaluate(ckpt, **kw)
    seed = split_seeds("validation_closed", 1, 3)[0]  # the closed loop starts 3 seeds into the range, as asked
    assert full["closed_loop_seeds"] == [seed, seed] and full["closed_loop"]["model"]["per_episode"][0]["seed"] == seed
    assert full["joint_vs_cached"]["within_tolerance"] and "joint_vs_cached_skipped" not in full
    strip_checkpoint(ckpt, tmp_path / "deploy")
    deploy = evaluate(tmp_path / "deploy", **kw)
    assert "joint_vs_cached" not in deploy and "action branch" in deploy["joint_vs_cached_skipped"]
    assert "max pose difference" in markdown(full) and "not run (the checkpoint holds only" in markdown(deploy)
    machine = full["machine"]  # every figure names its CPU and the kernels torch runs there
    assert machine["cpu"] == cpu_model() and machine["capability"] == torch.backends.cpu.get_cpu_capability()
    assert f"{machine['cpu']} ({machine['capability']})" in markdown(full)
    # the same planner on the same scenes: the stripped checkpoint plans what the full one does
    assert deploy["open_loop"]["methods"] == full["open_loop"]["methods"]
    # the mean attention shares on straight against lane-change scenes, from the model row's plans: each row sums to 1
    shares = full["open_loop"]["attention"]
    assert set(shares) == {"straight", "lane_change"} and sum(a["scenes"] for a in shares.values()) == 2
    for a in (a for a in shares.values() if a["scenes"]):
        assert list(a["cameras"]) == list(TINY.cameras)
        assert a["state"] + sum(a["cameras"].values()) + a["actions"] == pytest.approx(1.0, abs=1e-6)
    assert deploy["open_loop"]["attention"] == shares and "mean attention shares" in markdown(full)


def test_the_runners_attention_shares_are_an_explain_requests_and_leave_its_poses_alone(ckpt):
    runner = ModelRunner(ckpt)
    x = runner.cfg.dummy_inputs(batch=2, seed=3)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    z_ref, n0 = runner.encode(mosaics), runner.cfg.num_steps
    shares: list = []
    explained = runner.sample(ego, z_ref, [4, 5], [1, n0], shares)
    assert all(np.array_equal(explained[n], p) for n, p in runner.sample(ego, z_ref, [4, 5], [1, n0]).items())
    # the service's explain on the same inputs (its own encode path and engine: equal to float32 rounding)
    plans = runner.planner.plan(mosaics, ego, [4, 5], explain=[True, True])
    for i, plan in enumerate(plans):
        assert np.allclose(plan.poses, explained[n0][i], atol=1e-4)
        assert len(plan.attention["steps"]) == shares[0].shape[1]
        for step, want in zip(shares[0][i], plan.attention["steps"]):  # (layers, groups) against the answer's
            got = step.mean(0).tolist()
            assert got[0] == pytest.approx(want["state"], abs=1e-5)
            assert got[-1] == pytest.approx(want["actions"], abs=1e-5)
            frames = runner.cfg.ref_latent_frames
            assert got[1:1 + frames] == pytest.approx(want["cameras"][runner.cfg.cameras[0]], abs=1e-5)


def test_seed_splits_are_disjoint_and_a_later_dagger_round_can_start_on_new_roads():
    splits = [set(split_seeds(s, 1000)) for s in ("train", "dagger", "follow", "eval", "closed", "test", "test_closed")]
    assert sum(map(len, splits)) == len(set().union(*splits))
    assert split_seeds("dagger", 3, skip=60) == [500_060, 500_061, 500_062]
    assert not set(split_seeds("dagger", 60)) & set(split_seeds("dagger", 60, skip=60))
    with pytest.raises(ConfigError):
        split_seeds("dagger", 10, skip=99_995)  # would run into the following scenes' seeds
