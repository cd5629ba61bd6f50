"""Samples of the demo world in the planner's own frame and units, and the latent dataset the trainer reads.

A sample at 2 Hz tick k of an expert episode (`planner_service.demo.world`):
- `mosaics`: uint8 (history, view_h, mosaic_w, 3) RGB, ticks k-3 .. k (oldest first), views in the config's
  camera order, made by `cameras.Mosaics` (by default the service's own mosaic of the rig's 1920x1080 JPEGs);
- `ego_states`: (history, 8) raw `[c_left, c_straight, c_right, c_unknown, vx, vy, ax, ay]` per tick, each in
  that tick's own rear-axle frame (vy = 0: the car does not slip; ay = v^2 kappa);
- `poses`: (12, 3) the expert's rear-axle poses at ticks k+1 .. k+12 (0.5 s apart) in tick k's rear-axle frame
  (x forward, y left, heading; in a perturbed episode the clean expert's from tick k's disturbed state,
  `world.expert_future`), `actions` (12, 3) the per-step SE(2) increments (dx, dy, dpsi), each in the
  frame of the pose it starts from, so `geometry.integrate_se2(actions) == poses`; `actions_norm` normalized
  with the paper's constants (`geometry.normalize_actions`);
- `future`: uint8 (future_frames, view_h, mosaic_w, 3), ticks k+1 .. k+12: the video branch's supervision.

The dataset (`build_dataset`) stores what the trainer needs per sample, with the fixed VAE encoder already
applied: `state` normalized (history, 8), `actions` normalized (12, 3), `z_ref` (z_dim, 2, h, w) from the
reference clip [f_{k-3}, f_{k-3}, f_{k-2}, f_{k-1}, f_k] exactly as the planner builds it, and for a share of
the samples `z_fut` (z_dim, 3, h, w): the last three latent frames of the causal encoding of the 17-frame clip
[reference clip, f_{k+1} .. f_{k+12}] (the VAE is causal, so its first two latent frames are z_ref).
Stored bf16 in `.pt` shards, with `meta.json` (seeds, counts, the VAE checkpoint's weights digest).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from planner_service.config import PlannerConfig, require
from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.world import COMMANDS, Episode, Perturbation, expert_episode, perturbed_episode
from planner_service.geometry import normalize_actions, normalize_state
from planner_service.preprocess import reference_clip

log = logging.getLogger(__name__)

HORIZON = 12  # future ticks per sample (the action tokens)


def relative_pose(a, b) -> np.ndarray:
    """Pose b (x, y, heading) expressed in pose a's frame: a^-1 (*) b. Broadcasts over leading dims."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dth = np.arctan2(np.sin(b[..., 2] - a[..., 2]), np.cos(b[..., 2] - a[..., 2]))
    return np.stack([c * dx + s * dy, -s * dx + c * dy, dth], -1)


def ego_state(frame) -> np.ndarray:
    """Raw ego state (8,) of a recorded tick: command one-hot, vx, vy, ax, ay in its own rear-axle frame."""
    onehot = [float(frame.command == c) for c in COMMANDS]
    return np.array([*onehot, frame.v, 0.0, frame.a, frame.v * frame.v * frame.kappa], dtype=np.float32)


def future_frames(ep: Episode, k: int, horizon: int = HORIZON) -> list:
    """The expert's ticks after k: recorded ones, or (a perturbed episode) the clean expert's from tick k."""
    return ep.futures[k][:horizon] if ep.futures is not None else ep.frames[k + 1:k + 1 + horizon]


def targets(ep: Episode, k: int, horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """(poses (H, 3) in tick k's frame, actions (H, 3) per-step increments) of the expert's ticks after k."""
    world = np.array([f.ego for f in [ep.frames[k], *future_frames(ep, k, horizon)]])  # (H+1, 3)
    poses = relative_pose(world[0], world[1:])
    actions = relative_pose(world[:-1], world[1:])
    return poses.astype(np.float32), actions.astype(np.float32)


def sample_at(ep: Episode, k: int, cfg: PlannerConfig, mosaics: list[np.ndarray] | None = None,
              with_future: bool = False, image_path: str = "service") -> dict:
    """The sample at tick k (needs ticks k-history+1 .. k+12); mosaics: the episode's rendered ticks (or None:
    rendered here by `image_path`, `cameras.Mosaics`)."""
    n = cfg.history
    if mosaics is None or with_future:
        scene, render = Scene(ep.road), Mosaics(cfg, image_path)
    if mosaics is None:
        mosaics = [None] * (k - n + 1) + [render(f, scene) for f in ep.frames[k - n + 1:k + 1]]
    poses, actions = targets(ep, k)
    out = {
        "mosaics": np.stack(mosaics[k - n + 1:k + 1]),
        "ego_states": np.stack([ego_state(f) for f in ep.frames[k - n + 1:k + 1]]),
        "poses": poses,
        "actions": actions,
        "actions_norm": normalize_actions(actions, cfg).numpy(),
        "command": ep.frames[k].command,
        "lateral_offset": float(ep.frames[k].d - ep.road.lane_offset(ep.road.lane_of(ep.frames[k].d))),
    }
    if with_future:
        out["future"] = np.stack([render(f, scene) for f in future_frames(ep, k, cfg.future_frames)])
    return out


def clip_tensor(frames: np.ndarray) -> torch.Tensor:
    """uint8 (T, H, W, 3) -> float32 (1, 3, 1 + T, H, W) in [-1, 1], the first frame repeated (the planner's clip)."""
    return reference_clip(frames[None])


def recorded_episode(seed: int, cfg: PlannerConfig, samples_per_episode: int, lane_change_prob: float = 0.5,
                     perturbed_share: float = 0.0, perturbation: Perturbation = Perturbation(),
                     slow_leader: bool = False, image_path: str = "service") -> tuple:
    """The expert's episode of `seed` (disturbed for a `perturbed_share` of the seeds, drawn per seed; with
    `slow_leader`, the world's following scene, clean): (Episode, its mosaics by `image_path`, the sample ticks,
    perturbed)."""
    n = cfg.history
    perturbed = not slow_leader and bool(np.random.default_rng([seed, 2]).random() < perturbed_share)
    if perturbed:
        ep = perturbed_episode(seed, n - 1 + samples_per_episode, HORIZON, lane_change_prob, perturbation)
    else:
        ep = expert_episode(seed, n - 1 + samples_per_episode + HORIZON, lane_change_prob, slow_leader)
    scene, render = Scene(ep.road), Mosaics(cfg, image_path)
    mosaics = [render(f, scene) for f in ep.frames[:n - 1 + samples_per_episode]]
    return ep, mosaics, list(range(n - 1, n - 1 + samples_per_episode)), perturbed


def build_dataset(out: str | Path, vae, cfg: PlannerConfig, seeds: list[int], samples_per_episode: int = 20,
                  video_share: float = 0.25, lane_change_prob: float = 0.5, perturbed_share: float = 0.0,
                  perturbation: Perturbation = Perturbation(), log_every: int = 20, episode_fn=None,
                  slow_leader: bool = False, image_path: str = "service") -> dict:
    """Episodes of the expert for `seeds`, rendered and encoded by the (fixed) `vae`, into `out`/shard-*.pt.

    Each episode gives `samples_per_episode` samples at consecutive ticks; a `video_share` of them (every
    round(1 / video_share)-th) also get future latents. A `perturbed_share` of the episodes (drawn per seed) are
    recorded with the disturbed expert (`world.perturbed_episode`): off-centre histories, the clean expert's
    recovering futures as labels. `episode_fn(seed) -> (Episode, mosaics, ticks, perturbed)` replaces the
    expert as the source of the episodes (a DAgger round: the states a model's plans drive into, with the
    expert's futures as labels; `evaluate.drive_episode`). `slow_leader`: the world's following scene (a slower
    vehicle ahead in the ego's lane, `World`). `image_path`: how the mosaics are made (`cameras.Mosaics`; the
    service's JPEG path by default). Returns the meta dict (also written to meta.json)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    every = max(1, round(1 / video_share)) if video_share > 0 else 0
    if episode_fn is None:
        def episode_fn(seed):
            return recorded_episode(seed, cfg, samples_per_episode, lane_change_prob, perturbed_share,
                                    perturbation, slow_leader, image_path)
    t0, count, n_video, n_perturbed = time.time(), 0, 0, 0
    for si, seed in enumerate(seeds):
        ep, mosaics, ticks, perturbed = episode_fn(seed)
        n_perturbed += int(perturbed)
        rec = {k: [] for k in ("state", "actions", "z_ref", "z_fut", "has_fut", "command", "seed", "tick")}
        for k in ticks:
            video = every > 0 and (count % every == 0)
            s = sample_at(ep, k, cfg, mosaics, with_future=video, image_path=image_path)
            frames = np.concatenate([s["mosaics"], s["future"]]) if video else s["mosaics"]
            with torch.inference_mode():
                z = vae.encode(clip_tensor(frames))[0]  # (z_dim, F, h, w)
            rec["state"].append(normalize_state(s["ego_states"], cfg))
            rec["actions"].append(torch.from_numpy(s["actions_norm"]))
            rec["z_ref"].append(z[:, :cfg.ref_latent_frames].to(torch.bfloat16))
            rec["z_fut"].append(z[:, cfg.ref_latent_frames:].to(torch.bfloat16) if video else None)
            rec["has_fut"].append(video)
            rec["command"].append(COMMANDS.index(s["command"]))
            rec["seed"].append(seed)
            rec["tick"].append(k)
            count += 1
            n_video += int(video)
        if not ticks:
            continue
        shard = {
            "state": torch.stack(rec["state"]), "actions": torch.stack(rec["actions"]),
            "z_ref": torch.stack(rec["z_ref"]),
            "z_fut": [z for z in rec["z_fut"]],
            "has_fut": torch.tensor(rec["has_fut"]), "command": torch.tensor(rec["command"]),
            "seed": torch.tensor(rec["seed"]), "tick": torch.tensor(rec["tick"]),
            "perturbed": torch.tensor([perturbed] * len(rec["seed"])),
        }
        torch.save(shard, out / f"shard-{seed:06d}.pt")
        if (si + 1) % log_every == 0 or si + 1 == len(seeds):
            dt = time.time() - t0
            log.info("episodes %d/%d, samples %d (%d with video), %.1f s, %.2f s/sample", si + 1, len(seeds), count,
                     n_video, dt, dt / max(count, 1))
    meta = {"seeds": [int(s) for s in seeds], "samples": count, "video_samples": n_video,
            "samples_per_episode": samples_per_episode, "lane_change_prob": lane_change_prob,
            "video_share": video_share, "perturbed_share": perturbed_share, "slow_leader": slow_leader,
            "image_path": image_path,
            "perturbation": dataclasses.asdict(perturbation),
            "perturbed_episodes": n_perturbed, "seconds": round(time.time() - t0, 1)}
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


class LatentDataset:
    """All shards of a dataset directory (or several) in memory: normalized states/actions, bf16 latents."""

    def __init__(self, dirs):
        dirs = [Path(d) for d in ([dirs] if isinstance(dirs, (str, Path)) else dirs)]
        state, actions, z_ref, fut_idx, z_fut, command = [], [], [], [], [], []
        base = 0
        for d in dirs:
            for p in sorted(d.glob("shard-*.pt")):
                try:
                    sh = torch.load(p, weights_only=True)
                except (RuntimeError, EOFError, OSError) as e:  # a shard cut short by a stopped writer
                    log.warning("skipping unreadable shard %s (%s)", p, e)
                    continue
                state.append(sh["state"])
                actions.append(sh["actions"])
                z_ref.append(sh["z_ref"])
                command.append(sh["command"])
                for i, z in enumerate(sh["z_fut"]):
                    if z is not None:
                        fut_idx.append(base + i)
                        z_fut.append(z)
                base += len(sh["state"])
        if not state:
            raise FileNotFoundError(f"no shard-*.pt under {[str(d) for d in dirs]}")
        self.state = torch.cat(state).float()
        self.actions = torch.cat(actions).float()
        self.z_ref = torch.cat(z_ref)
        self.command = torch.cat(command)
        self.fut_index = torch.tensor(fut_idx, dtype=torch.long)
        self.z_fut = torch.stack(z_fut) if z_fut else None

    def __len__(self) -> int:
        return len(self.state)

    def batch(self, idx: torch.Tensor) -> dict:
        return {"state": self.state[idx], "actions": self.actions[idx], "z_ref": self.z_ref[idx].float()}

    def video_batch(self, idx: torch.Tensor) -> dict:
        """Samples fut_index[idx] with their future latents."""
        j = self.fut_index[idx]
        return {"state": self.state[j], "actions": self.actions[j], "z_ref": self.z_ref[j].float(),
                "z_fut": self.z_fut[idx].float()}


# First seed of each range; a range ends where the next begins (the last at 6_000_000).
SPLITS = {"train": 0, "dagger": 500_000, "follow": 600_000,  # training: expert, DAgger rollouts, following scenes
          "validation": 1_000_000, "validation_closed": 2_000_000,  # model choices, as often as needed
          "drive": 3_000_000,  # `planner-service drive`'s default seeds
          "test": 4_000_000, "test_closed": 5_000_000}  # the reported table, once per shipped default
SPLIT_ALIASES = {"eval": "validation", "closed": "validation_closed"}  # the names before the test split


def split_seeds(split: str, count: int, skip: int = 0) -> list[int]:
    """`count` seeds of a range of `SPLITS` (open-loop scenes of `validation` / `test`, closed-loop episodes of
    `validation_closed` / `test_closed`; `eval` and `closed` are the validation ranges' earlier names, the
    ranges every checkpoint before the test split was chosen on); `skip` starts that many seeds into the range."""
    base = SPLITS[SPLIT_ALIASES.get(split, split)]
    end = min([b for b in SPLITS.values() if b > base], default=6_000_000)
    require(skip >= 0 and base + skip + count <= end, f"{split} seeds {skip}..{skip + count} run past its range")
    return list(range(base + skip, base + skip + count))
