"""Open-loop evaluation in the demo world: the planner's plans on held-out scenes against the expert's future.

One scene per seed of a held-out split (`data.split_seeds`: `validation` for choices, `test` for the reported
table, never used in training) at a seeded tick; the planner's inputs as the service builds them (by default the
rig's JPEGs through the service's decode, `cameras.Mosaics`; the reference clip, raw ego states). Reported per
method (`metrics.pose_metrics`: ADE and FDE over the 8 NAVSIM poses and over all 12, metres, in the current
rear-axle frame; `metrics.driving_metrics`: lane offset, speed error, braking and commanded lane changes):
- `expert`: the truth itself (zero errors; its driving figures are the reference);
- `model`: the deployed path (video branch stripped, prefix K/V cache, `cfg.num_steps` Euler steps);
- `constant_velocity`, `constant_velocity_yaw_rate`: the state-only baselines (`metrics.constant_velocity`);
- `state_only`: the learned state-only MLP (`state_baseline.StateOnlyPlanner`), when one is given;
- `image_swap`: the model on the next scene's images with this scene's state (`metrics.swap_correlation`: do
  its lateral offsets follow the other scene's path?);
- `cameras_blanked`: every view black; `side_rear_blanked` (lane-change scenes, command left/right): all but
  the front view black, the same scenes with all views beside it;
- the step ablation: 1, 2, 4, 10 Euler steps on the same prefix and noise;
- `attention`: the model's mean attention shares (`metrics.attention_by_command`: state, each camera, actions) on
  straight scenes against lane-change ones, from the model row's own plans (`ModelRunner.sample`'s `shares`);
- disturbed histories (`open_loop_perturbed`): the same held-out seeds recorded with the disturbed expert, the
  clean expert's recovery from there as the truth: where the plan must read the lane offset from the cameras.
Plus `joint_vs_cached`: the joint masked path (both branches, [S, V_ref, A_t, V_fut_t] under the mask, actions and
future latents denoised together) against the stripped cached path on the trained weights.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from planner_service.checkpoint import load_checkpoint
from planner_service.config import CAMERAS, self_check_tolerance
from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.data import sample_at, split_seeds
from planner_service.demo.metrics import (attention_by_command, constant_velocity, driving_metrics, pose_metrics,
                                          swap_correlation)
from planner_service.demo.runner import ModelRunner
from planner_service.demo.world import expert_episode, perturbed_episode
from planner_service.engine import action_noise, seeded_noise
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state
from planner_service.model.sv_wam import euler
from planner_service.preprocess import reference_clip

SIDE_REAR = tuple(c for c in CAMERAS if c != "front")


def scenes(count: int, cfg, rng_seed: int = 0, perturbed: bool = False, image_path: str = "service",
           split: str = "validation") -> list[dict]:
    """Held-out scenes: (seed, tick) with the sample and its rendered variants. perturbed: the disturbed
    expert's history (off the lane centre, as under a tracker) with the clean expert's future as the truth."""
    rng = np.random.default_rng(rng_seed)
    out = []
    render = Mosaics(cfg, image_path)
    for seed in split_seeds(split, count):
        k = int(rng.integers(cfg.history - 1, cfg.history - 1 + 24))
        ep = perturbed_episode(seed, k + 1, 12) if perturbed else expert_episode(seed, k + 13)
        scene = Scene(ep.road)
        frames = ep.frames[k - cfg.history + 1:k + 1]
        mosaics = [render(f, scene) for f in frames]
        s = sample_at(ep, k, cfg, [None] * (k - cfg.history + 1) + mosaics)
        item = {"seed": seed, "tick": k, "sample": s, "lane_change": s["command"] in ("left", "right"),
                "scene": {"road": ep.road, "frame": ep.frames[k], "command": s["command"]}}
        if item["lane_change"]:
            item["front_only"] = np.stack([render(f, scene, blank=set(SIDE_REAR)) for f in frames])
        out.append(item)
    return out


def _plans(runner: ModelRunner, items: list[dict], ego: np.ndarray, steps: list[int], batch: int,
           shares: list | None = None) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """({steps: poses (N, 12, 3)} of the scenes' plans, poses (N, 12, 3) with every camera black, poses (N, 12, 3)
    on the next scene's images (the image swap)), batched, each scene's seeded noise; the blanked and swapped plans
    at the default step count. With a list `shares`, the default-step plans' attention shares are appended to it
    (one (b, steps, layers, groups) tensor per batch)."""
    cfg = runner.cfg
    n0 = cfg.num_steps
    blank_z = runner.encode(np.zeros((1, cfg.history, cfg.view_height, cfg.mosaic_width, 3), np.uint8))
    z_all = torch.cat([runner.encode(it["sample"]["mosaics"][None]) for it in items])
    z_swap = torch.roll(z_all, -1, 0)  # scene i gets scene i + 1's images
    preds, blank, swap = {n: [] for n in steps}, [], []
    for i in range(0, len(items), batch):
        part = items[i:i + batch]
        seeds = [it["seed"] for it in part]
        e = ego[i:i + batch]
        for n, poses in runner.sample(e, z_all[i:i + batch], seeds, steps, shares).items():
            preds[n].append(poses)
        blank.append(runner.sample(e, blank_z.expand(len(part), *blank_z.shape[1:]), seeds, [n0])[n0])
        swap.append(runner.sample(e, z_swap[i:i + batch], seeds, [n0])[n0])
    return {n: np.concatenate(v) for n, v in preds.items()}, np.concatenate(blank), np.concatenate(swap)


def _methods(plans: dict[str, np.ndarray], ego: np.ndarray, gt: np.ndarray, items: list[dict], runner: ModelRunner,
             state_only=None) -> dict:
    """The open-loop table: the expert, the model, the state-only baselines (the learned one when given) and the
    model's variants in `plans` (cameras blanked, images swapped); each with its pose and driving metrics."""
    cfg, times = runner.cfg, runner.planner.times
    rows = {"expert": gt, "model": plans["model"],
            "constant_velocity": np.stack([constant_velocity(e[-1], times) for e in ego]),
            "constant_velocity_yaw_rate": np.stack([constant_velocity(e[-1], times, yaw_rate=True) for e in ego])}
    if state_only is not None:
        rows["state_only"] = state_only.plan(ego)
    rows.update({k: v for k, v in plans.items() if k != "model"})
    sc = [it["scene"] for it in items]
    return {name: {**pose_metrics(p, gt, cfg), **driving_metrics(p, gt, sc, cfg)} for name, p in rows.items()}


def open_loop_perturbed(runner: ModelRunner, count: int, batch: int = 8, image_path: str = "service",
                        split: str = "validation", state_only=None) -> dict:
    """The held-out seeds again with the disturbed expert's history: does the plan steer back to the lane
    centre (which only the cameras show), against blanked cameras and the state-only baselines."""
    n0 = runner.cfg.num_steps
    items = scenes(count, runner.cfg, rng_seed=2, perturbed=True, image_path=image_path, split=split)
    gt = np.stack([it["sample"]["poses"] for it in items])
    ego = np.stack([it["sample"]["ego_states"] for it in items])
    preds, blank, _ = _plans(runner, items, ego, [n0], batch)
    offsets = [abs(it["sample"]["lateral_offset"]) for it in items]
    return {"scenes": len(items), "median_abs_lane_offset_m": float(np.median(offsets)),
            "methods": _methods({"model": preds[n0], "cameras_blanked": blank}, ego, gt, items, runner, state_only)}


def open_loop(runner: ModelRunner, count: int, steps: list[int], batch: int = 8, image_path: str = "service",
              split: str = "validation", state_only=None) -> dict:
    cfg = runner.cfg
    n0 = cfg.num_steps
    steps = sorted({*steps, n0})  # the default step count is the table's model row
    t0 = time.time()
    items = scenes(count, cfg, image_path=image_path, split=split)
    render_s = time.time() - t0
    gt = np.stack([it["sample"]["poses"] for it in items])
    ego = np.stack([it["sample"]["ego_states"] for it in items])
    t1 = time.time()
    shares: list[torch.Tensor] = []
    preds, blank, swap = _plans(runner, items, ego, steps, batch, shares)
    lc_full = [i for i, it in enumerate(items) if it["lane_change"]]
    lc_front = [runner.sample(ego[i:i + 1], runner.encode(items[i]["front_only"][None]), [items[i]["seed"]],
                              [n0])[n0][0] for i in lc_full]
    model_s = time.time() - t1

    def metrics(pred, target):
        return pose_metrics(pred, target, cfg)

    lc = {"scenes": len(lc_full)}
    if lc_full:
        idx = np.array(lc_full)
        cv = np.stack([constant_velocity(e[-1], runner.planner.times) for e in ego[idx]])
        lc.update({"model": metrics(preds[n0][idx], gt[idx]), "side_rear_blanked": metrics(np.stack(lc_front), gt[idx]),
                   "constant_velocity": metrics(cv, gt[idx])})
    return {
        "scenes": len(items), "split": split, "image_path": image_path, "seeds": [items[0]["seed"], items[-1]["seed"]],
        "steps_default": n0,
        "methods": _methods({"model": preds[n0], "cameras_blanked": blank, "image_swap": swap}, ego, gt, items,
                            runner, state_only),
        "image_swap": swap_correlation(swap, gt, np.roll(gt, -1, 0), cfg.navsim_poses),
        "lane_change": lc,
        "attention": attention_by_command(torch.cat(shares), [it["lane_change"] for it in items], cfg),
        "step_ablation": {str(n): metrics(preds[n], gt) for n in steps},
        "commands": {c: int(sum(it["sample"]["command"] == c for it in items)) for c in ("left", "straight", "right")},
        "seconds": {"render": round(render_s, 1), "model": round(model_s, 1)},
    }


@torch.inference_mode()
def joint_vs_cached(ckpt: str | Path, runner: ModelRunner, count: int, image_path: str = "service") -> dict:
    """The joint masked form (both branches; actions and future latents denoised together over the joint
    sequence with the explicit mask tensor) against the deployed cached path, same weights, inputs and noise."""
    full, _ = load_checkpoint(ckpt, branches=("action", "video"))
    cfg = full.cfg
    items = scenes(count, cfg, rng_seed=1, image_path=image_path)
    worst_pose, worst_rel = 0.0, 0.0
    lh, lw = cfg.latent_hw
    for it in items:
        s = it["sample"]
        seeds = [it["seed"]]
        plan = runner.planner.plan(s["mosaics"][None], s["ego_states"][None], seeds)[0]
        z_ref = full.vae.encode(reference_clip(s["mosaics"][None]))
        state = normalize_state(torch.as_tensor(s["ego_states"][None]), cfg)
        a1 = action_noise(cfg, seeds)
        z1 = seeded_noise([it["seed"] + 1], [(cfg.vae.z_dim, cfg.fut_latent_frames, lh, lw)])[0]

        def vel(x, t):
            return full.joint_velocity(state, z_ref, x[0], x[1], t, mask="tensor")

        a0, _ = euler(vel, (a1, z1), cfg.schedule())
        poses = integrate_se2(denormalize_actions(a0.float(), cfg)).numpy()[0]
        worst_pose = max(worst_pose, float(np.abs(poses - plan.poses).max()))
        t = cfg.schedule()[0]
        v_joint, _ = full.joint_velocity(state, z_ref, a1, z1, t, mask="tensor")
        cache = runner.model.encode_prefix(state, z_ref)
        v_cached = runner.model.action_velocity(cache, a1, t)
        worst_rel = max(worst_rel, float((v_joint - v_cached).abs().max() / v_joint.abs().max()))
    tol = self_check_tolerance(runner.planner.dtype_name)
    return {"scenes": len(items), "max_abs_pose_diff_m": worst_pose, "max_rel_velocity_diff": worst_rel,
            "self_check_tolerance": tol, "within_tolerance": worst_rel <= tol}

