"""The demo evaluation's figures: open-loop displacement errors, the state-only baselines, closed-loop rates and
the encoder probe.

- `pose_metrics`: ADE and FDE over the 8 NAVSIM poses (4 s) and over all 12 (6 s), metres, in the current
  rear-axle frame;
- `constant_velocity`: the current ego velocity extrapolated, optionally on the arc of the current yaw rate ay / v
  (a state-only baseline that knows the road's curvature under the car);
- `aggregate`: rates and means over closed-loop episode records (collision, off-road, lane keeping, progress,
  score);
- `encoder_probe`: how much of the road a VAE encoder keeps, a linear ridge probe from its latents;
- `driving_metrics`: what ADE hides, per scene in the lane frame (Frenet d of the planned poses): the lateral
  offset from the lane centre at 4 s under a straight command, the mean-speed error over 4 s, the braking scenes
  (the expert slows by more than 1.5 m/s within 4 s: their ADE and the overshoot at 4 s), and the commanded lane
  changes (the expert moves more than 1 m sideways within 6 s: the plan's share that goes more than half that
  way, and the wrong-way share, more than 0.5 m the other way; where the expert waits, the plan's sideways move);
- `swap_correlation`: the image-swap test's correlation of planned lateral offsets at 4 s with the other scene's
  expert path and with this scene's;
- `wilson`: the 95% interval of a rate;
- `attention_by_command`: the mean attention shares of the action tokens (`planner_service.explain`) on straight
  scenes against lane-change ones (command left or right), the paper's case for the side and rear views measured.

What it does not know: models and planners (it takes arrays and records), the renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from planner_service.demo.data import targets
from planner_service.explain import share_fields
from planner_service.demo.world import expert_episode, perturbed_episode


def ade_fde(pred: np.ndarray, gt: np.ndarray, n: int) -> tuple[float, float]:
    """(mean displacement over the first n poses, mean displacement at pose n) of (..., 12, 3) poses, metres."""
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


def pose_metrics(pred: np.ndarray, target: np.ndarray, cfg) -> dict:
    """ADE and FDE (metres) of plans (N, 12, 3) against the truth over the 8 NAVSIM poses (4 s) and all 12 (6 s)."""
    a8, f8 = ade_fde(pred, target, cfg.navsim_poses)
    a12, f12 = ade_fde(pred, target, cfg.action_tokens)
    return {"ade_4s": a8, "fde_4s": f8, "ade_6s": a12, "fde_6s": f12}


BRAKE_MPS = 1.5  # a braking scene: the expert's speed drops by more than this within 4 s
LANE_CHANGE_M = 1.0  # a commanded lane change in the open loop: the expert moves this far sideways within 6 s
WAIT_M = 0.5  # the expert waits: it moves less than this sideways within 6 s under a left/right command


def lane_frame_d(road, frame, poses: np.ndarray) -> np.ndarray:
    """Frenet d (K,) of poses (K, 3) in the rear-axle frame of `frame` (whose road is `road`), metres left."""
    ex, ey, eh = frame.ego
    c, s_ = np.cos(eh), np.sin(eh)
    out, s_guess = [], frame.s
    for x, y in poses[:, :2]:
        s_guess, d = road.to_frenet(ex + c * x - s_ * y, ey + s_ * x + c * y, s_guess)
        out.append(d)
    return np.array(out)


def path_length(poses: np.ndarray) -> float:
    """Metres along poses (K, 3) from the origin."""
    return float(np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], poses[:, :2]]), axis=0), axis=1).sum())


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """The 95% Wilson interval [lo, hi] of the rate k / n (n > 0)."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(float(mid - half), 3), round(float(mid + half), 3)]


def driving_metrics(pred: np.ndarray, target: np.ndarray, scenes: list[dict], cfg) -> dict:
    """What a plan (N, 12, 3) does against the expert's (N, 12, 3) per scene (each with its `road`, `frame`,
    `command`, the current speed `v`): see the module docstring. Metres and m/s."""
    n4 = cfg.navsim_poses
    straight_off, speed_err, brake_ade, brake_over, right, wrong, waits = [], [], [], [], [], [], []
    for p, g, sc in zip(pred, target, scenes):
        road, frame = sc["road"], sc["frame"]
        d_p, d_g = lane_frame_d(road, frame, p), lane_frame_d(road, frame, g)
        speed_err.append(abs(path_length(p[:n4]) - path_length(g[:n4])) / (n4 * 0.5))
        if sc["command"] == "straight":
            lane = road.lane_of(frame.d)
            straight_off.append(abs(d_p[n4 - 1] - float(road.lane_offset(lane))))
        v_end = np.linalg.norm(g[n4 - 1, :2] - g[n4 - 2, :2]) / 0.5
        if frame.v - v_end > BRAKE_MPS:
            brake_ade.append(float(np.linalg.norm(p[:n4, :2] - g[:n4, :2], axis=1).mean()))
            brake_over.append(float(p[n4 - 1, 0] - g[n4 - 1, 0]))
        if sc["command"] in ("left", "right"):
            sign = 1.0 if sc["command"] == "left" else -1.0
            moved_g, moved_p = float(np.max(sign * (d_g - frame.d))), sign * (d_p - frame.d)  # towards the command
            if moved_g > LANE_CHANGE_M:
                right.append(bool(moved_p.max() > 0.5 * moved_g))
                wrong.append(bool(moved_p.min() < -0.5))
            elif abs(d_g[-1] - frame.d) < WAIT_M:
                waits.append(abs(d_p[-1] - frame.d))

    def mean(x):
        return float(np.mean(x)) if x else None

    return {"speed_error_4s_mps": mean(speed_err), "straight_lane_offset_4s_m": mean(straight_off),
            "straight_scenes": len(straight_off), "braking_scenes": len(brake_ade), "braking_ade_4s": mean(brake_ade),
            "braking_overshoot_4s_m": mean(brake_over), "lane_change_scenes": len(right),
            "lane_change_right_way": mean(right), "lane_change_wrong_way": mean(wrong),
            "waiting_scenes": len(waits), "sideways_while_expert_waits_m": mean(waits)}


def attention_by_command(shares: torch.Tensor, lane_change: list[bool], cfg) -> dict:
    """shares (N, steps, layers, groups) of N scenes' plans, lane_change (N,) -> per class ("straight", "lane_change")
    its scene count and the mean over its scenes, Euler steps and layers of the state's share, each camera's (summed
    over its reference latent frames) and the actions' (each class's shares sum to 1)."""
    out = {}
    for name, want in (("straight", False), ("lane_change", True)):
        rows = shares[[i for i, lc in enumerate(lane_change) if lc == want]]  # (n, steps, layers, groups)
        out[name] = {"scenes": len(rows)}
        if len(rows):
            f = share_fields(rows.double().mean(dim=(0, 1, 2)), cfg)
            out[name].update(state=f["state"], cameras={cam: sum(v) for cam, v in f["cameras"].items()},
                             actions=f["actions"])
    return out


def swap_correlation(swapped: np.ndarray, own_target: np.ndarray, other_target: np.ndarray, n: int) -> dict:
    """Pearson correlation of the lateral offsets at pose n of plans made on another scene's images
    (`swapped`, N) with that scene's expert path and with this scene's (N, 12, 3 each)."""
    y = swapped[:, n - 1, 1]

    def corr(t):
        return float(np.corrcoef(y, t[:, n - 1, 1])[0, 1]) if len(y) > 2 else None

    return {"with_image_scene": corr(other_target), "with_state_scene": corr(own_target)}


def aggregate(episodes: list[dict], seconds: float, expert_completed: dict | None = None) -> dict:
    """Rates and means over per-episode records; the failure rate with its 95% interval; the commanded lane
    changes completed over the episodes where the expert completes one (`expert_completed` {seed: bool}; all
    commanded episodes without it) and the wrong-way rate over the commanded ones."""
    n = len(episodes)
    if n == 0:
        return {"episodes": 0, "seconds": round(seconds, 1), "per_episode": []}
    failures = sum(e["collision"] or e["off_road"] for e in episodes)
    commanded = [e for e in episodes if e.get("lane_change_commanded")]
    counted = [e for e in commanded if expert_completed is None or expert_completed.get(e["seed"])]
    return {
        "episodes": n,
        "failure_interval_95": wilson(failures, n),
        "lane_change_episodes": len(counted),
        "lane_change_completion": (sum(e["lane_change_completed"] for e in counted) / len(counted)
                                   if counted else None),
        "wrong_way_rate": sum(e["wrong_way"] for e in commanded) / len(commanded) if commanded else None,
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

