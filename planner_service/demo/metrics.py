"""The demo evaluation's figures: open-loop displacement errors, the state-only baselines, closed-loop rates and
the encoder probe.

- `pose_metrics`: ADE and FDE over the 8 NAVSIM poses (4 s) and over all 12 (6 s), metres, in the current
  rear-axle frame;
- `constant_velocity`: the current ego velocity extrapolated, optionally on the arc of the current yaw rate ay / v
  (a state-only baseline that knows the road's curvature under the car);
- `aggregate`: rates and means over closed-loop episode records (collision, off-road, lane keeping, progress,
  score);
- `encoder_probe`: how much of the road a VAE encoder keeps, a linear ridge probe from its latents.

What it does not know: models and planners (it takes arrays and records), the renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from planner_service.demo.data import targets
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

