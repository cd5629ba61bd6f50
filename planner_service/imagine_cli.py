"""`planner-service imagine CKPT --images DIR | --synthetic | --demo-seed N --out DIR`: the imagined future views of a
two-branch checkpoint, as pictures and JSON.

Inputs: the 24 files of `planner-service plan --images`, the synthetic road scenes, or a scene of the demo world's
test split (`--demo-seed N`: the N-th test seed, at a seeded tick), which also gives the real future and the expert's
path. The planner loads both branches (`Planner.from_checkpoint(imagine=True)`; a deploy checkpoint is refused
naming `strip`), plans once with the imagined future (`planner_service.imagine`: the joint masked forward, the same
seed and `num_steps` steps as the deployed plan, then the VAE decoder) and writes under --out: `imagine.gif`,
`imagine.png` (`imagine_view`) and `imagine.json` (both plans, their largest pose difference, the stage timings).
`planner_service.cli` registers it through `add_imagine_command`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

IMAGINE_FILES = "imagine"  # the files' stem under --out


def demo_scene(index: int, cfg) -> dict:
    """The demo world's test-split scene `index`: mosaics, ego states, the real future frames and expert poses."""
    from planner_service.demo.data import sample_at, split_seeds
    from planner_service.demo.world import expert_episode

    seed = split_seeds("test", 1, skip=index)[0]
    k = int(np.random.default_rng(seed).integers(cfg.history - 1, cfg.history - 1 + 24))
    ep = expert_episode(seed, k + 1 + max(12, cfg.future_frames))
    s = sample_at(ep, k, cfg, with_future=True)
    return {"seed": seed, "tick": k, "mosaics": s["mosaics"], "ego_states": s["ego_states"], "future": s["future"],
            "expert": s["poses"], "command": s["command"]}


def _inputs(args: argparse.Namespace, cfg) -> dict:
    from planner_service.offline import read_images
    from planner_service.preprocess import decode_frames
    from planner_service.samples import sample_ego_states, sample_images
    from planner_service.schemas import EgoState

    if args.demo_seed is not None:
        return demo_scene(args.demo_seed, cfg)
    if args.synthetic:
        images = sample_images(history=cfg.history, cameras=cfg.cameras, seed=args.seed)
    else:
        images = read_images(args.images)
    ego = np.asarray([EgoState.model_validate(s).vector() for s in sample_ego_states(cfg.history)], np.float32)
    return {"mosaics": decode_frames(images, cfg), "ego_states": ego, "future": None, "expert": None}


def _imagine(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError
    from planner_service.config import ConfigError
    from planner_service.imagine_view import EXPERT_COLOR, JOINT_COLOR, PLAN_COLOR, write_pictures
    from planner_service.planner import Planner
    from planner_service.preprocess import InputError

    try:
        planner = Planner.from_checkpoint(args.checkpoint, args.device, imagine=True)
        x = _inputs(args, planner.cfg)
    except (CheckpointError, ConfigError, InputError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    cfg = planner.cfg
    plan = planner.plan(x["mosaics"][None], x["ego_states"][None], [args.seed], imagine=[True])[0]
    paths = [("plan (deployed)", plan.poses, PLAN_COLOR), ("plan (joint)", plan.future_poses, JOINT_COLOR)]
    if x["expert"] is not None:
        paths.append(("expert", x["expert"], EXPERT_COLOR))
    written = write_pictures(Path(args.out), IMAGINE_FILES, plan.future, x["future"], paths, cfg.cameras,
                             cfg.action_dt)
    report = {"checkpoint": str(args.checkpoint), "seed": args.seed, "num_steps": cfg.num_steps,
              "scene": {k: x[k] for k in ("seed", "tick", "command") if k in x},
              "trajectory": plan.poses.tolist(), "joint_trajectory": plan.future_poses.tolist(),
              "max_abs_pose_diff_m": float(np.abs(plan.poses - plan.future_poses).max()),
              "timing_ms": plan.timing_ms, "files": [str(p) for p in written]}
    out = Path(args.out) / f"{IMAGINE_FILES}.json"
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("max_abs_pose_diff_m", "timing_ms", "files")}, indent=2))
    return 0


def add_imagine_command(command) -> None:
    """Adds `imagine` through `command(name, help, handler) -> ArgumentParser` (the CLI's own)."""
    p = command("imagine", "imagine the six future views with a two-branch checkpoint (joint masked forward + VAE "
                "decoder) and draw them under the real future, with the plan", _imagine)
    p.add_argument("checkpoint", metavar="CKPT", help="a two-branch checkpoint (not a stripped deploy one)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of the 24 images named {camera}_{t}.jpg|png (t = 0 oldest)")
    src.add_argument("--synthetic", action="store_true", help="drawn road-scene JPEGs")
    src.add_argument("--demo-seed", type=int, metavar="N", help="the demo world's N-th test-split scene (with its "
                     "real future and the expert's path)")
    p.add_argument("--out", required=True, help="folder for imagine.gif, imagine.png and imagine.json")
    p.add_argument("--seed", type=int, default=0, help="noise seed (and the synthetic scene's)")
    p.add_argument("--device", default="cpu", help="torch device")
