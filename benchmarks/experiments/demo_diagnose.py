"""Where the demo planner's gap is: learning curves from the recorded runs, and, on the same validation scenes
through the service's image path, what a state-only learner and a regression head on the same frozen encoder
reach next to the flow-matching planner.

- `curves`: every recorded demo evaluation (benchmarks/results/experiments/demo-eval-*.json, the runs in the
  order docs/demo.md tells them) with its open-loop ADE at 4 s, the two constant-velocity baselines and the
  closed-loop failure rate; and the action loss over the recorded training curves (demo-train-*.json);
- `heads` (a short run): on `--episodes` train-split episodes of the expert (samples every tick, mosaics by the
  service's path, encoded by the checkpoint's own frozen VAE), kernel ridge regression from (a) the ego-state
  history alone and (b) the state with the reference latents to the 12 normalized actions (the regression head
  a flow head is compared with, on the same encoder), and (c) the same ridge from what the flow head itself reads:
  the action tokens' last hidden states (B, 12, D) after the whole DiT against the cached prefix, at flow time 1
  with the noise's mean (zeros) as input, so one deterministic pass of the trained encoder and backbone
  (`flow_features`); scored with the learned state-only MLP
  (`state_baseline.StateOnlyPlanner`), constant velocity with yaw rate and the checkpoint's planner itself on
  `--scenes` validation scenes (`open_loop.scenes`), the planner at 2, 4 and 10 Euler steps (one prefix pass).

    OMP_NUM_THREADS=1 python -m benchmarks.experiments.demo_diagnose weights/demo --episodes 150 --scenes 60 \\
        --out benchmarks/results/experiments
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import add_output_flags, md_table, write_results
from planner_service.demo.data import HORIZON, recorded_episode, sample_at, split_seeds
from planner_service.demo.metrics import constant_velocity, pose_metrics
from planner_service.demo.open_loop import scenes
from planner_service.demo.runner import ModelRunner
from planner_service.demo.state_baseline import StateOnlyPlanner
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_actions, normalize_state

log = logging.getLogger("benchmarks.demo_diagnose")
EXPERIMENTS = Path(__file__).resolve().parents[1] / "results" / "experiments"
# the recorded runs in the order of docs/demo.md ("How the runs got here")
ORDER = ["first-default-577-steps", "disturbed", "trained-vae", "trained-vae-2", "dagger", "dagger-round3",
         "dagger-round3-lowlr", "brake-weight-1", "brake-weight", "dagger-round4", "dagger-round4-longer",
         "following-scenes", "dagger-round5", "long-run", "dagger-round6"]


def curves() -> dict:
    evals = []
    for name in ORDER:
        path = EXPERIMENTS / f"demo-eval-cpu-amx-demo-bfloat16-{name}.json"
        if not path.exists():
            continue
        d = json.loads(path.read_text())
        m = d["open_loop"]["methods"]
        evals.append({"run": name, "ade_4s": round(m["model"]["ade_4s"], 2),
                      "cv_ade_4s": round(m["constant_velocity"]["ade_4s"], 2),
                      "cvyr_ade_4s": round(m["constant_velocity_yaw_rate"]["ade_4s"], 2),
                      "blanked_ade_4s": round(m["cameras_blanked"]["ade_4s"], 2),
                      "failure_rate": d["closed_loop"]["model"]["failure_rate"]})
    losses = []
    for path in sorted(glob.glob(str(EXPERIMENTS.parent / "**" / "demo-train-*.json"), recursive=True)):
        d = json.loads(Path(path).read_text())
        if "loss_curve" in d:
            curve = [(c["steps"][1], c["loss_action_mean"]) for c in d["loss_curve"]]
        else:  # phases: the action loss over each phase's first and last 50 steps
            curve = [(f"{ph['phase']} first 50", ph["loss_action_first_50"]) for ph in d["phases"]]
            curve = [x for ph, first in zip(d["phases"], curve)
                     for x in (first, (f"{ph['phase']} last 50", ph["loss_action_last_50"]))]
        losses.append({"file": Path(path).stem, "steps": d.get("steps"), "loss_action": curve})
    return {"evals": evals, "training_losses": losses}


def kernel_ridge(x_tr: torch.Tensor, y_tr: torch.Tensor, x_te: torch.Tensor, ridge: float) -> torch.Tensor:
    """Linear kernel ridge regression, float64, features centred and scaled per column on the training set."""
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    ym = y_tr.mean(0)
    k = a @ a.T
    alpha = torch.linalg.solve(k + ridge * k.diagonal().mean() * torch.eye(len(a), dtype=k.dtype), y_tr - ym)
    return b @ (a.T @ alpha) + ym


@torch.inference_mode()
def flow_features(runner: ModelRunner, ego_states: np.ndarray, z_ref: torch.Tensor) -> torch.Tensor:
    """(B, 12 * D) float32: the action tokens' hidden states that the action head reads (its input), after every
    block against the cached prefix, at t = 1 with zero actions (the noise's mean): what the flow head sees of the
    scene on its first step, without the noise."""
    m, cfg, seen = runner.model, runner.cfg, []
    state = normalize_state(torch.as_tensor(ego_states, dtype=torch.float32), cfg).to(m.device)
    cache = m.encode_prefix(state, z_ref)
    hook = m.sv.action_head.register_forward_hook(lambda mod, args, out: seen.append(args[0]))
    try:
        m.action_velocity(cache, torch.zeros(len(ego_states), cfg.action_tokens, cfg.action_dim), 1.0)
    finally:
        hook.remove()
    return seen[0].float().flatten(1).cpu()


def heads(ckpt: str, episodes: int, scene_count: int, ridge: float) -> dict:
    runner = ModelRunner(ckpt)
    cfg, n0 = runner.cfg, runner.cfg.num_steps
    t0 = time.time()
    feats_s, feats_z, feats_f, targets_ = [], [], [], []
    for seed in split_seeds("train", episodes):
        ep, mosaics, ticks, _ = recorded_episode(seed, cfg, 12)
        for k in ticks:
            s = sample_at(ep, k, cfg, mosaics)
            feats_s.append(normalize_state(s["ego_states"], cfg).flatten())
            z = runner.encode(s["mosaics"][None])
            feats_z.append(z[0].flatten().float())
            feats_f.append(flow_features(runner, s["ego_states"][None], z)[0])
            targets_.append(normalize_actions(s["actions"], cfg).flatten())
    data_s = time.time() - t0
    items = scenes(scene_count, cfg)
    gt = np.stack([it["sample"]["poses"] for it in items])
    ego = np.stack([it["sample"]["ego_states"] for it in items])
    te_s = torch.stack([normalize_state(e, cfg).flatten() for e in ego])
    te_z = torch.stack([runner.encode(it["sample"]["mosaics"][None])[0].flatten().float() for it in items])
    tr_s, tr_z, tr_f, y = torch.stack(feats_s), torch.stack(feats_z), torch.stack(feats_f), torch.stack(targets_)

    def poses(a_norm: torch.Tensor) -> np.ndarray:
        return integrate_se2(denormalize_actions(a_norm.float().view(-1, HORIZON, 3), cfg)).numpy()

    # the latents weighted to the state's width: each block carries the same total scale
    w = (tr_s.shape[1] / tr_z.shape[1]) ** 0.5
    plans = {
        "ridge_state_only": poses(kernel_ridge(tr_s.double(), y.double(), te_s.double(), ridge)),
        "ridge_state_and_latents": poses(kernel_ridge(torch.cat([tr_s, w * tr_z], 1).double(), y.double(),
                                                      torch.cat([te_s, w * te_z], 1).double(), ridge)),
        "mlp_state_only": StateOnlyPlanner(cfg).plan(ego),
        "constant_velocity_yaw_rate": np.stack([constant_velocity(e[-1], runner.planner.times, yaw_rate=True)
                                                for e in ego]),
    }
    z = torch.cat([runner.encode(it["sample"]["mosaics"][None]) for it in items])
    te_f = torch.cat([flow_features(runner, ego[i:i + 8], z[i:i + 8]) for i in range(0, len(items), 8)])
    plans["ridge_flow_features"] = poses(kernel_ridge(tr_f.double(), y.double(), te_f.double(), ridge))
    steps = sorted({n0, 4, 10})
    sampled = [runner.sample(ego[i:i + 8], z[i:i + 8], [it["seed"] for it in items[i:i + 8]], steps)
               for i in range(0, len(items), 8)]
    for n in steps:
        plans["flow_planner" if n == n0 else f"flow_planner_{n}_steps"] = np.concatenate([b[n] for b in sampled])
    return {"train_samples": len(y), "train_episodes": episodes, "scenes": len(items), "ridge": ridge,
            "data_seconds": round(data_s, 1),
            "methods": {k: {m: round(v, 3) for m, v in pose_metrics(p, gt, cfg).items()} for k, p in plans.items()}}


def markdown(res: dict) -> str:
    c = res["curves"]
    lines = ["# Where the demo planner's gap is", "", f"Command: `{res['command']}`", "",
             "## Learning curves from the recorded runs (AMX CPU, direct image path, the old metrics)", "",
             md_table(["run", "ADE 4 s", "constant velocity", "constant velocity + yaw rate", "cameras blanked",
                       "closed-loop failures"],
                      [[e["run"], e["ade_4s"], e["cv_ade_4s"], e["cvyr_ade_4s"], e["blanked_ade_4s"],
                        f"{e['failure_rate']:.0%}"] for e in c["evals"]])]
    for t in c["training_losses"]:
        lines += ["", f"Action loss of `{t['file']}` ({t['steps']} steps), by last step: "
                  + ", ".join(f"{s}: {v:.3f}" for s, v in t["loss_action"])]
    if "heads" in res:
        h = res["heads"]
        lines += ["", f"## Heads on the same inputs: {h['train_samples']} train samples ({h['train_episodes']} "
                      f"episodes, {h['data_seconds']} s to render and encode), {h['scenes']} validation scenes, the "
                      f"service's image path", "",
                  md_table(["method", "ADE 4 s", "FDE 4 s", "ADE 6 s", "FDE 6 s"],
                           [[k, m["ade_4s"], m["fde_4s"], m["ade_6s"], m["fde_6s"]] for k, m in h["methods"].items()])]
    lines += ["", res.get("finding", "")]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?", default=None, help="the planner whose encoder the heads use")
    p.add_argument("--episodes", type=int, default=40, help="train-split episodes for the ridge heads")
    p.add_argument("--scenes", type=int, default=40, help="validation scenes")
    p.add_argument("--ridge", type=float, default=1e-2, help="ridge, relative to the kernel's mean diagonal")
    p.add_argument("--name", default="demo-diagnose-cpu")
    add_output_flags(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(1)
    res = {"command": "OMP_NUM_THREADS=1 python -m benchmarks.experiments.demo_diagnose "
                      + (f"{args.checkpoint} --episodes {args.episodes} --scenes {args.scenes} " if args.checkpoint
                         else "") + "--out benchmarks/results/experiments", "curves": curves()}
    if args.checkpoint:
        res["heads"] = heads(args.checkpoint, args.episodes, args.scenes, args.ridge)
    text = markdown(res)
    write_results(args.name, res, text, args)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
