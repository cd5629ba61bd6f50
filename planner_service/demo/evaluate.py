"""Evaluation of a checkpoint in the demo world: open loop on held-out scenes, closed loop on held-out episodes.

Open loop (`open_loop`): one scene per held-out seed (`data.split_seeds("eval")`, never used in training) at a
seeded tick; the planner's inputs exactly as the service builds them (views rendered at the view size with the
service's crop intrinsics, the reference clip, raw ego states). Reported per method: ADE and FDE over the 8
NAVSIM poses (4 s) and over all 12 (6 s), metres, in the current rear-axle frame. Methods:
- `model`: the deployed path (video branch stripped, prefix K/V cache, `cfg.num_steps` Euler steps);
- `constant_velocity`: the current ego velocity extrapolated; `constant_velocity_yaw_rate`: with the current
  yaw rate ay / v as well (a state-only baseline that knows the road's curvature under the car);
- `cameras_blanked`: every view black; `side_rear_blanked` (lane-change scenes, command left/right): all but
  the front view black, the same scenes with all views beside it;
- the step ablation: 1, 2, 4, 10 Euler steps on the same prefix and noise;
- disturbed histories (`open_loop_perturbed`): the same held-out seeds recorded with the disturbed expert, the
  clean expert's recovery from there as the truth: where the plan must read the lane offset from the cameras.
Plus the joint masked path (both branches, [S, V_ref, A_t, V_fut_t] under the mask, actions and future
latents denoised together) against the stripped cached path on the trained weights.

Closed loop (`closed_loop`): the planner drives 20 s at 2 Hz from the world's state after 1.5 s of expert
driving (the history). Each tick: render, plan, then a tracker follows the plan for 0.5 s (pure pursuit on the
planned path, acceleration to the planned distance). An episode ends at its first collision or off-road
event. Per episode: collision, off-road (a footprint corner past the road edge), lane keeping (share of ticks
within 0.75 m of a lane centre, ticks under a lane-change command count as kept), progress (metres along the
road over the expert's on the same seed, capped at 1) and a score in the spirit of NAVSIM's PDMS:
NC x DAC x (5 EP + 2 LK) / 7 (no-collision and drivable-area multipliers, ego progress and lane keeping
weighted). The expert, the expert's plans (its own 12 next poses each tick, through the same tracker: what
the loop scores when the plan is right) and constant velocity run through the same loop.

Timing: renderer frames per second (six views at the view size) are measured here too.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import platform
import time
from pathlib import Path

import numpy as np
import torch

from planner_service.config import CAMERAS, self_check_tolerance
from planner_service.demo.cameras import Scene, render_mosaic, view_rig
from planner_service.demo.data import ego_state, relative_pose, sample_at, split_seeds, targets
from planner_service.demo.world import (A_MAX, A_MIN, FRAME_DT, SUBSTEPS, Episode, World, expert_episode,
                                        expert_future, perturbed_episode)
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_state

log = logging.getLogger(__name__)

SIDE_REAR = tuple(c for c in CAMERAS if c != "front")
LANE_KEEP_M = 0.75


def ade_fde(pred: np.ndarray, gt: np.ndarray, n: int) -> tuple[float, float]:
    err = np.linalg.norm(pred[..., :n, :2] - gt[..., :n, :2], axis=-1)  # (..., n)
    return float(err.mean()), float(err[..., n - 1].mean())


def constant_velocity(ego: np.ndarray, times: np.ndarray, yaw_rate: bool = False) -> np.ndarray:
    """(12, 3) poses from the current raw ego state (8,): straight at (vx, vy), or on the arc of yaw rate ay/v."""
    vx, vy, ay = float(ego[4]), float(ego[5]), float(ego[7])
    if not yaw_rate or vx < 0.5:
        return np.stack([vx * times, vy * times, np.zeros_like(times)], -1)
    w = ay / vx
    th = w * times
    if abs(w) < 1e-6:
        return np.stack([vx * times, 0 * times, th], -1)
    return np.stack([vx * np.sin(th) / w, vx * (1 - np.cos(th)) / w, th], -1)


def schedule(n: int, shift: float) -> list[float]:
    return [shift * u / (1 + (shift - 1) * u) for u in (1 - i / n for i in range(n + 1))]


class ModelRunner:
    """The stripped model (action branch, cached path) at the model level, so the ablations share work."""

    def __init__(self, ckpt: str | Path):
        from planner_service.planner import Planner

        self.planner = Planner.from_checkpoint(ckpt)  # hash-verified, video branch stripped, cached engine
        self.model, self.cfg = self.planner.model, self.planner.cfg
        self.blank_cache: dict[tuple, torch.Tensor] = {}

    @torch.inference_mode()
    def encode(self, mosaics: np.ndarray) -> torch.Tensor:
        from planner_service.preprocess import reference_clip

        return self.model.vae.encode(reference_clip(mosaics, device=self.model.device))

    @torch.inference_mode()
    def sample(self, ego_states: np.ndarray, z_ref: torch.Tensor, seeds: list[int], steps: list[int]) -> dict:
        """{steps: poses (B, 12, 3)} for each step count, one prefix pass, the planner's seeded noise."""
        from planner_service.engine import action_noise
        from planner_service.model.sv_wam import euler

        cfg, m = self.cfg, self.model
        state = normalize_state(torch.as_tensor(ego_states, dtype=torch.float32), cfg).to(m.device)
        cache = m.encode_prefix(state, z_ref)
        noise = action_noise(cfg, seeds, m.device)
        out = {}
        for n in steps:
            a0 = euler(lambda a, t: m.action_velocity(cache, a, t), noise, schedule(n, cfg.flow_shift))
            out[n] = integrate_se2(denormalize_actions(a0.float().cpu(), cfg)).numpy()
        return out


def scenes(count: int, cfg, rng_seed: int = 0, perturbed: bool = False) -> list[dict]:
    """Held-out scenes: (seed, tick) with the sample and its rendered variants. perturbed: the disturbed
    expert's history (off the lane centre, as under a tracker) with the clean expert's future as the truth."""
    rng = np.random.default_rng(rng_seed)
    out = []
    cams = view_rig(cfg)
    for seed in split_seeds("eval", count):
        k = int(rng.integers(cfg.history - 1, cfg.history - 1 + 24))
        ep = perturbed_episode(seed, k + 1, 12) if perturbed else expert_episode(seed, k + 13)
        scene = Scene(ep.road)
        frames = ep.frames[k - cfg.history + 1:k + 1]
        mosaics = [render_mosaic(f, scene, cams) for f in frames]
        s = sample_at(ep, k, cfg, [None] * (k - cfg.history + 1) + mosaics)
        item = {"seed": seed, "tick": k, "sample": s, "lane_change": s["command"] in ("left", "right")}
        if item["lane_change"]:
            item["front_only"] = np.stack([render_mosaic(f, scene, cams, blank=set(SIDE_REAR)) for f in frames])
        out.append(item)
    return out


def _metrics(pred: np.ndarray, target: np.ndarray, cfg) -> dict:
    a8, f8 = ade_fde(pred, target, cfg.navsim_poses)
    a12, f12 = ade_fde(pred, target, cfg.action_tokens)
    return {"ade_4s": a8, "fde_4s": f8, "ade_6s": a12, "fde_6s": f12}


def _plans(runner: ModelRunner, items: list[dict], ego: np.ndarray, steps: list[int], batch: int
           ) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """({steps: poses (N, 12, 3)} of the scenes' plans, poses (N, 12, 3) with every camera black), batched, each
    scene's seeded noise; the blanked plans at the default step count."""
    cfg = runner.cfg
    n0 = cfg.num_steps
    blank_z = runner.encode(np.zeros((1, cfg.history, cfg.view_height, cfg.mosaic_width, 3), np.uint8))
    preds, blank = {n: [] for n in steps}, []
    for i in range(0, len(items), batch):
        part = items[i:i + batch]
        seeds = [it["seed"] for it in part]
        zs = torch.cat([runner.encode(it["sample"]["mosaics"][None]) for it in part])
        e = ego[i:i + batch]
        for n, poses in runner.sample(e, zs, seeds, steps).items():
            preds[n].append(poses)
        blank.append(runner.sample(e, blank_z.expand(len(part), *blank_z.shape[1:]), seeds, [n0])[n0])
    return {n: np.concatenate(v) for n, v in preds.items()}, np.concatenate(blank)


def _methods(model: np.ndarray, blank: np.ndarray, ego: np.ndarray, gt: np.ndarray, runner: ModelRunner) -> dict:
    """The open-loop table: the model, the two state-only baselines and the model with its cameras blanked."""
    cfg, times = runner.cfg, runner.planner.times
    return {
        "model": _metrics(model, gt, cfg),
        "constant_velocity": _metrics(np.stack([constant_velocity(e[-1], times) for e in ego]), gt, cfg),
        "constant_velocity_yaw_rate": _metrics(
            np.stack([constant_velocity(e[-1], times, yaw_rate=True) for e in ego]), gt, cfg),
        "cameras_blanked": _metrics(blank, gt, cfg),
    }


def open_loop_perturbed(runner: ModelRunner, count: int, batch: int = 8) -> dict:
    """The held-out seeds again with the disturbed expert's history: does the plan steer back to the lane
    centre (which only the cameras show), against blanked cameras and the state-only baselines."""
    n0 = runner.cfg.num_steps
    items = scenes(count, runner.cfg, rng_seed=2, perturbed=True)
    gt = np.stack([it["sample"]["poses"] for it in items])
    ego = np.stack([it["sample"]["ego_states"] for it in items])
    preds, blank = _plans(runner, items, ego, [n0], batch)
    offsets = [abs(it["sample"]["lateral_offset"]) for it in items]
    return {"scenes": len(items), "median_abs_lane_offset_m": float(np.median(offsets)),
            "methods": _methods(preds[n0], blank, ego, gt, runner)}


def open_loop(runner: ModelRunner, count: int, steps: list[int], batch: int = 8) -> dict:
    cfg = runner.cfg
    n0 = cfg.num_steps
    t0 = time.time()
    items = scenes(count, cfg)
    render_s = time.time() - t0
    gt = np.stack([it["sample"]["poses"] for it in items])
    ego = np.stack([it["sample"]["ego_states"] for it in items])
    t1 = time.time()
    preds, blank = _plans(runner, items, ego, steps, batch)
    lc_full = [i for i, it in enumerate(items) if it["lane_change"]]
    lc_front = [runner.sample(ego[i:i + 1], runner.encode(items[i]["front_only"][None]), [items[i]["seed"]],
                              [n0])[n0][0] for i in lc_full]
    model_s = time.time() - t1

    def metrics(pred, target):
        return _metrics(pred, target, cfg)

    lc = {"scenes": len(lc_full)}
    if lc_full:
        idx = np.array(lc_full)
        cv = np.stack([constant_velocity(e[-1], runner.planner.times) for e in ego[idx]])
        lc.update({"model": metrics(preds[n0][idx], gt[idx]), "side_rear_blanked": metrics(np.stack(lc_front), gt[idx]),
                   "constant_velocity": metrics(cv, gt[idx])})
    return {
        "scenes": len(items), "seeds": [items[0]["seed"], items[-1]["seed"]], "steps_default": n0,
        "methods": _methods(preds[n0], blank, ego, gt, runner), "lane_change": lc,
        "step_ablation": {str(n): metrics(preds[n], gt) for n in steps},
        "commands": {c: int(sum(it["sample"]["command"] == c for it in items)) for c in ("left", "straight", "right")},
        "seconds": {"render": round(render_s, 1), "model": round(model_s, 1)},
    }


@torch.inference_mode()
def joint_vs_cached(ckpt: str | Path, runner: ModelRunner, count: int) -> dict:
    """The joint masked form (both branches; actions and future latents denoised together over the joint
    sequence with the explicit mask tensor) against the deployed cached path, same weights, inputs and noise."""
    from planner_service.checkpoint import load_checkpoint
    from planner_service.engine import action_noise, seeded_noise
    from planner_service.model.sv_wam import euler

    full, _ = load_checkpoint(ckpt, branches=("action", "video"))
    cfg = full.cfg
    items = scenes(count, cfg, rng_seed=1)
    worst_pose, worst_rel = 0.0, 0.0
    lh, lw = cfg.latent_hw
    for it in items:
        s = it["sample"]
        seeds = [it["seed"]]
        plan = runner.planner.plan(s["mosaics"][None], s["ego_states"][None], seeds)[0]
        z_ref = full.vae.encode(__import__("planner_service.preprocess", fromlist=["reference_clip"]).reference_clip(
            s["mosaics"][None]))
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


# -- closed loop -------------------------------------------------------------------------------------------

def tracker(plan_poses: np.ndarray, v: float) -> tuple[float, float]:
    """(curvature, acceleration) that follow a plan (12, 3) in the current frame for the next 0.5 s: pure
    pursuit on the planned polyline at a speed-dependent look-ahead, acceleration to cover the first
    planned step's distance in 0.5 s."""
    pts = np.concatenate([[[0.0, 0.0]], plan_poses[:, :2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    look = float(np.clip(0.9 * v + 3.0, 4.0, 16.0))
    if cum[-1] < 0.5:
        return 0.0, A_MIN
    look = min(look, float(cum[-1]))
    x = float(np.interp(look, cum, pts[:, 0]))
    y = float(np.interp(look, cum, pts[:, 1]))
    kappa = 2 * y / max(x * x + y * y, 1e-6)
    d1 = float(cum[1])
    a = 2 * (d1 - v * FRAME_DT) / FRAME_DT ** 2
    return kappa, float(np.clip(a, A_MIN, A_MAX))


def expert_plan(world: World, ticks: int = 12) -> np.ndarray:
    """(ticks, 3) the clean expert's own next poses from the world's state, in the current rear-axle frame."""
    e = world.ego
    return relative_pose((e.x, e.y, e.heading), np.array([f.ego for f in expert_future(world, ticks)]))


def plan_poses(policy: str, runner: ModelRunner | None, world: World, mosaics: list, frames: list, seed: int,
               tick: int, cfg) -> np.ndarray | None:
    """The (12, 3) plan of `policy` at the latest recorded tick (None: the expert drives itself)."""
    if policy == "expert_plans":
        return expert_plan(world, cfg.action_tokens)
    ego = np.stack([ego_state(x) for x in frames[-cfg.history:]])
    if policy == "model":
        z = runner.encode(np.stack(mosaics[-cfg.history:])[None])
        return runner.sample(ego[None], z, [seed * 1000 + tick], [cfg.num_steps])[cfg.num_steps][0]
    if policy == "constant_velocity":
        return constant_velocity(ego[-1], runner.planner.times if runner else np.arange(1, 13) * 0.5)
    return None


def drive_episode(policy: str, seed: int, cfg, ticks: int, runner: ModelRunner | None = None,
                  horizon: int = 0) -> tuple[dict, Episode, list]:
    """One closed-loop episode: `cfg.history` ticks of the expert, then `policy` plans every tick and the
    tracker follows the plan, until `ticks` ticks or the first collision or off-road event.

    Returns (the episode's record, the recorded Episode, the rendered mosaics (model only)). With `horizon` > 0
    the Episode also holds the clean expert's `horizon` ticks ahead of every recorded tick (`futures`): the
    states this policy visits, labelled with the expert's recovery from each (the data of a DAgger round)."""
    cams = view_rig(cfg)
    w = World(seed)
    scene = Scene(w.road)
    ep = Episode(seed, w.road, [], futures=[] if horizon else None)

    def record(frame):  # the world's current tick, with the expert's future from it (on a copy)
        ep.frames.append(frame)
        if horizon:
            ep.futures.append(expert_future(w, horizon))

    record(w.frame())
    for _ in range(cfg.history - 1):
        record(w.advance())
    frames = ep.frames
    mosaics = [render_mosaic(f, scene, cams) for f in frames] if policy == "model" else []
    s_start = w.ego.s
    collided = off = False
    kept = done = 0
    for tick in range(ticks):
        poses = plan_poses(policy, runner, w, mosaics, frames, seed, tick, cfg)
        for _ in range(SUBSTEPS):
            w.step(None if poses is None else tracker(poses, w.ego.v))
            collided |= w.collision()
            off |= w.off_road()
            if collided or off:
                break
        record(w.frame())
        if policy == "model":
            mosaics.append(render_mosaic(frames[-1], scene, cams))
        done = tick + 1
        lane_err = abs(w.ego.d - float(w.road.lane_offset(w.road.lane_of(w.ego.d))))
        kept += int(lane_err < LANE_KEEP_M or frames[-1].command in ("left", "right"))
        if collided or off:
            break
    result = {"seed": seed, "collision": bool(collided), "off_road": bool(off), "ticks": done,
              "lane_keeping": kept / ticks, "progress_m": round(w.ego.s - s_start, 2)}
    return result, ep, mosaics


def closed_loop(policy, seeds: list[int], cfg, seconds: float = 20.0, runner: ModelRunner | None = None,
                expert_progress: dict | None = None, deadline: float | None = None) -> dict:
    """Drive each seed's world with `policy` in {"model", "expert", "expert_plans", "constant_velocity"} (the
    expert's plans: its own 12 next poses through the tracker, the check that the tracker can follow a right
    plan); per-episode records."""
    ticks = round(seconds / FRAME_DT)
    episodes = []
    t0 = time.time()
    for seed in seeds:
        if deadline is not None and time.time() > deadline:  # out of wall-clock: report the episodes done
            log.warning("closed loop (%s): time limit reached after %d of %d episodes", policy, len(episodes),
                        len(seeds))
            break
        episodes.append(drive_episode(policy, seed, cfg, ticks, runner)[0])
    for e in episodes:
        ref = (expert_progress or {}).get(e["seed"])
        e["progress"] = min(1.0, e["progress_m"] / ref) if ref else 1.0
        nc, dac = float(not e["collision"]), float(not e["off_road"])
        e["score"] = nc * dac * (5 * e["progress"] + 2 * e["lane_keeping"]) / 7
    return aggregate(episodes, time.time() - t0)


def aggregate(episodes: list[dict], seconds: float) -> dict:
    """Rates and means over per-episode records."""
    n = len(episodes)
    if n == 0:
        return {"episodes": 0, "seconds": round(seconds, 1), "per_episode": []}
    return {
        "episodes": n,
        "collision_rate": sum(e["collision"] for e in episodes) / n,
        "off_road_rate": sum(e["off_road"] for e in episodes) / n,
        "failure_rate": sum(e["collision"] or e["off_road"] for e in episodes) / n,
        "lane_keeping": float(np.mean([e["lane_keeping"] for e in episodes])),
        "progress": float(np.mean([e["progress"] for e in episodes])),
        "progress_m": float(np.mean([e["progress_m"] for e in episodes])),
        "score": float(np.mean([e["score"] for e in episodes])),
        "seconds": round(seconds, 1),
        "per_episode": episodes,
    }


def _model_episodes(ckpt: str, seeds: list[int], seconds: float, expert_progress: dict,
                    deadline: float | None) -> list[dict]:
    """A worker's share of the model's closed-loop episodes (one thread)."""
    torch.set_num_threads(1)
    runner = ModelRunner(ckpt)
    return closed_loop("model", seeds, runner.cfg, seconds, runner, expert_progress, deadline)["per_episode"]


def encoder_probe(data_dirs, cfg, max_samples: int = 1200, ridge: float = 10.0, seed: int = 0) -> dict:
    """How much of the road the fixed random VAE encoder keeps: a linear ridge probe from the front view's slot
    of the last reference latent frame (as docs/design.md#training-form) to quantities the planner needs, R^2 on a
    held-out fifth of the samples (split by episode). Labels are re-simulated from each sample's (seed, tick), with
    the disturbed expert for the perturbed episodes."""
    feats, labels, groups = [], [], []
    front = list(cfg.cameras).index("front")
    _, lw = cfg.latent_hw
    wv = lw // len(cfg.cameras)
    for d in [Path(x) for x in data_dirs]:
        for p in sorted(d.glob("shard-*.pt")):
            try:
                sh = torch.load(p, weights_only=True)
            except (RuntimeError, EOFError, OSError):
                continue
            seed_ = int(sh["seed"][0])
            ticks = sh["tick"].tolist()
            perturbed = bool(sh.get("perturbed", torch.zeros(1, dtype=torch.bool))[0])
            ep = perturbed_episode(seed_, max(ticks) + 1, 12) if perturbed else expert_episode(seed_, max(ticks) + 13)
            for i, k in enumerate(ticks):
                f = ep.frames[k]
                lane_c = float(ep.road.lane_offset(ep.road.lane_of(f.d)))
                ahead = float(np.mean(ep.road.curvature_at(f.s + np.arange(10.0, 40.0, 2.0))))
                poses, _ = targets(ep, k)
                feats.append(sh["z_ref"][i, :, -1, :, front * wv:(front + 1) * wv].float().reshape(-1))
                labels.append([ahead * 100, f.d - lane_c, poses[7, 1]])
                groups.append(seed_)
            if len(feats) >= max_samples:
                break
    x, y, g = torch.stack(feats).double(), torch.tensor(labels, dtype=torch.float64), np.array(groups)
    r2, held_out = ridge_r2(x, y, g, ridge)
    names = PROBE_NAMES
    return {"samples": len(x), "held_out": held_out, "r2": dict(zip(names, [round(float(v), 3) for v in r2]))}


PROBE_NAMES = ("curvature_10_40m_ahead", "lateral_offset_in_lane", "expert_lateral_position_at_4s")


def ridge_r2(x: torch.Tensor, y: torch.Tensor, groups: np.ndarray, ridge: float = 10.0) -> tuple[torch.Tensor, int]:
    """Kernel ridge regression from features x (N, F) to labels y (N, K), float64; R^2 per label on every fifth
    group (episode) held out; returns (r2 (K,), held-out count)."""
    test = torch.from_numpy(np.isin(groups, np.unique(groups)[::5]))
    xm, ym = x[~test].mean(0), y[~test].mean(0)
    xtr, ytr = x[~test] - xm, y[~test] - ym
    kernel = xtr @ xtr.T
    eye = torch.eye(len(xtr), dtype=torch.float64)
    alpha = torch.linalg.solve(kernel + ridge * kernel.diagonal().mean() * 1e-3 * eye, ytr)
    pred = (x[test] - xm) @ (xtr.T @ alpha) + ym
    r2 = 1 - ((pred - y[test]) ** 2).sum(0) / ((y[test] - y[test].mean(0)) ** 2).sum(0)
    return r2, int(test.sum())


def renderer_fps(cfg, frames: int = 40) -> float:
    ep = expert_episode(split_seeds("eval", 1)[0], frames)
    scene, cams = Scene(ep.road), view_rig(cfg)
    render_mosaic(ep.frames[0], scene, cams)
    t = time.time()
    for f in ep.frames:
        render_mosaic(f, scene, cams)
    return frames / (time.time() - t)


def evaluate(ckpt: str | Path, scenes_n: int = 300, episodes: int = 50, seconds: float = 20.0,
             steps: list[int] = (1, 2, 4, 10), joint_scenes: int = 8, batch: int = 8,
             probe_data: list[str] | None = None, jobs: int = 1, time_limit_s: float | None = None) -> dict:
    """Everything. With jobs > 1 the model's closed-loop episodes run in `jobs` worker processes (one thread
    each) while this process runs the baselines and the open loop. With `time_limit_s` the model's closed loop
    starts no episode after that many seconds; the report says how many episodes ran (seeds in order, each
    worker taking every jobs-th)."""
    from concurrent.futures import ProcessPoolExecutor

    from planner_service.checkpoint import verify_checkpoint

    info = verify_checkpoint(ckpt)
    t0 = time.time()
    deadline = t0 + time_limit_s if time_limit_s else None
    runner = ModelRunner(ckpt)
    cfg = runner.cfg
    seeds = split_seeds("closed", episodes)
    cl = {"expert": closed_loop("expert", seeds, cfg, seconds, runner)}
    expert_progress = {e["seed"]: e["progress_m"] for e in cl["expert"]["per_episode"]}
    cl["expert"] = closed_loop("expert", seeds, cfg, seconds, runner, expert_progress)
    cl["expert_plans"] = closed_loop("expert_plans", seeds, cfg, seconds, runner, expert_progress)
    cl["constant_velocity"] = closed_loop("constant_velocity", seeds, cfg, seconds, runner, expert_progress)
    pool, futures = None, []
    if jobs > 1:
        torch.set_num_threads(1)
        # spawn, not fork: a child forked after torch ran its thread pools can hang in them
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
        futures = [pool.submit(_model_episodes, str(ckpt), seeds[i::jobs], seconds, expert_progress, deadline)
                   for i in range(jobs)]
    out = {"checkpoint": {"path": str(ckpt), "name": info.name, "sha256": info.sha256, "trained": info.trained,
                          "dtype": runner.planner.dtype_name},
           "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                       "jobs": jobs}}
    out["renderer_six_view_fps"] = round(renderer_fps(cfg), 1)
    log.info("renderer %.1f six-view frames/s", out["renderer_six_view_fps"])
    if probe_data:
        out["encoder_probe"] = encoder_probe(probe_data, cfg)
        log.info("encoder probe: %s", out["encoder_probe"])
    out["open_loop"] = open_loop(runner, scenes_n, list(steps), batch)
    log.info("open loop: %s", json.dumps(out["open_loop"]["methods"]))
    out["open_loop_perturbed"] = open_loop_perturbed(runner, scenes_n, batch)
    log.info("open loop, disturbed histories: %s", json.dumps(out["open_loop_perturbed"]["methods"]))
    if joint_scenes and "video" in info.branches:
        out["joint_vs_cached"] = joint_vs_cached(ckpt, runner, joint_scenes)
        log.info("joint vs cached: %s", out["joint_vs_cached"])
    elif joint_scenes:  # a deploy checkpoint: the joint form needs the video branch it was stripped of
        out["joint_vs_cached_skipped"] = "the checkpoint holds only the action branch"
        log.info("joint vs cached: skipped (%s)", out["joint_vs_cached_skipped"])
    t1 = time.time()
    if pool is not None:
        per_episode = sorted((e for f in futures for e in f.result()), key=lambda e: e["seed"])
        pool.shutdown()
        cl["model"] = aggregate(per_episode, time.time() - t0)
    else:
        cl["model"] = closed_loop("model", seeds, cfg, seconds, runner, expert_progress, deadline)
    done = {e["seed"] for e in cl["model"]["per_episode"]}
    if len(done) < len(seeds):  # the baselines over the same episodes as the model, for a like-for-like table
        for name in ("expert", "expert_plans", "constant_velocity"):
            cl[name] = aggregate([e for e in cl[name]["per_episode"] if e["seed"] in done], cl[name]["seconds"])
    out["closed_loop_episodes_planned"] = len(seeds)
    log.info("closed loop: model failures %.0f%% (waited %.0f s after the open loop)",
             100 * cl["model"]["failure_rate"], time.time() - t1)
    out["closed_loop"] = cl
    out["closed_loop_seconds"] = seconds
    out["seconds"] = round(time.time() - t0, 1)
    ol = out["open_loop"]["methods"]
    olp = out["open_loop_perturbed"]["methods"]
    out["goals"] = {
        "ade_4s_at_most_half_of_constant_velocity": ol["model"]["ade_4s"] <= 0.5 * ol["constant_velocity"]["ade_4s"],
        "cameras_blanked_worse": (ol["cameras_blanked"]["ade_4s"] > 1.2 * ol["model"]["ade_4s"]
                                  and olp["cameras_blanked"]["ade_4s"] > 1.2 * olp["model"]["ade_4s"]),
        "closed_loop_failures_at_most_5_percent": cl["model"]["failure_rate"] <= 0.05,
    }
    return out


def markdown(res: dict) -> str:
    ol = res["open_loop"]
    lines = [f"# Demo world evaluation: `{res['checkpoint']['name']}`", "",
             f"Checkpoint sha256 `{res['checkpoint']['sha256'][:16]}...` (trained: {res['checkpoint']['trained']}, "
             f"{res['checkpoint']['dtype']}), CPU, {res['machine']['threads']} threads; "
             f"renderer {res['renderer_six_view_fps']} six-view frames/s at 448x224.", "",
             f"## Open loop: {ol['scenes']} held-out scenes (seeds {ol['seeds'][0]}..{ol['seeds'][1]}), "
             f"commands {ol['commands']}", "",
             "| method | ADE 4 s (m) | FDE 4 s (m) | ADE 6 s (m) | FDE 6 s (m) |", "|---|---:|---:|---:|---:|"]
    for name, m in ol["methods"].items():
        lines.append(f"| {name} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    lc = ol["lane_change"]
    if lc.get("scenes"):
        lines += ["", f"Lane-change scenes (command left/right): {lc['scenes']}", "",
                  "| method | ADE 4 s | FDE 4 s | ADE 6 s | FDE 6 s |", "|---|---:|---:|---:|---:|"]
        for name in ("model", "side_rear_blanked", "constant_velocity"):
            m = lc[name]
            lines.append(f"| {name} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    if "open_loop_perturbed" in res:
        op = res["open_loop_perturbed"]
        lines += ["", f"Disturbed histories: the same held-out seeds recorded with the disturbed expert (median "
                      f"|lane offset| {op['median_abs_lane_offset_m']:.2f} m at the current tick), the clean expert's "
                      f"recovering future as the truth, {op['scenes']} scenes", "",
                  "| method | ADE 4 s | FDE 4 s | ADE 6 s | FDE 6 s |", "|---|---:|---:|---:|---:|"]
        for name, m in op["methods"].items():
            lines.append(f"| {name} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    lines += ["", "Euler steps (same prefix and noise):", "", "| steps | ADE 4 s | FDE 4 s | ADE 6 s | FDE 6 s |",
              "|---:|---:|---:|---:|---:|"]
    for n, m in ol["step_ablation"].items():
        lines.append(f"| {n} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    if "joint_vs_cached" in res:
        j = res["joint_vs_cached"]
        lines += ["", f"Joint masked path (both branches, actions and future latents denoised together) vs the "
                      f"stripped cached path, {j['scenes']} scenes: max pose difference {j['max_abs_pose_diff_m']:.4f} m, "
                      f"max relative velocity difference {j['max_rel_velocity_diff']:.2e} (the self-check tolerance of these weights, "
                      f"{j['self_check_tolerance']:.0e}: {'within' if j['within_tolerance'] else 'NOT within'})."]
    elif "joint_vs_cached_skipped" in res:
        lines += ["", f"Joint masked path vs the stripped cached path: not run ({res['joint_vs_cached_skipped']})."]
    cl = res["closed_loop"]
    planned = res.get("closed_loop_episodes_planned", cl["model"]["episodes"])
    ran = "" if planned == cl["model"]["episodes"] else f" (of {planned} planned: the time limit stopped the rest)"
    lines += ["", f"## Closed loop: {cl['model']['episodes']} held-out episodes{ran} of "
                  f"{res['closed_loop_seconds']:g} s at 2 Hz", "",
              "| driver | collision | off-road | collision or off-road | lane keeping | progress | score |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for name, m in cl.items():
        lines.append(f"| {name} | {m['collision_rate']:.0%} | {m['off_road_rate']:.0%} | {m['failure_rate']:.0%} | "
                     f"{m['lane_keeping']:.2f} | {m['progress']:.2f} | {m['score']:.2f} |")
    lines += ["", "Score = NC x DAC x (5 EP + 2 LK) / 7 per episode (NAVSIM-PDMS-like), averaged.", ""]
    if "encoder_probe" in res:
        p = res["encoder_probe"]
        lines += [f"Fixed random VAE encoder, linear ridge probe from the front slot of the last reference latent "
                  f"frame ({p['samples']} training-set samples, {p['held_out']} held out by episode), R^2: "
                  + ", ".join(f"{k} {v}" for k, v in p["r2"].items()) + ".", ""]
    lines += ["## Goals", ""]
    for k, v in res["goals"].items():
        lines.append(f"- {k.replace('_', ' ')}: {'met' if v else 'NOT met'}")
    return "\n".join(lines) + "\n"


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    res = evaluate(args.ckpt, args.scenes, args.episodes, args.seconds, args.steps, args.joint_scenes, args.batch,
                   args.probe_data, args.jobs, args.time_limit_s)
    text = json.dumps(res, indent=2)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(text + "\n")
        out.with_suffix(".md").write_text(markdown(res))
    print(json.dumps({k: res[k] for k in ("goals", "seconds")}))
    return 0

