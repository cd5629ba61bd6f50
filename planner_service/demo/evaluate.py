"""`planner-service eval-demo`: the whole evaluation of a checkpoint in the demo world, as JSON and a markdown report.

`evaluate` runs, on one split (validation for choices, test once per shipped default) and through one image path
(the service's JPEG path by default), the open loop (`open_loop`: held-out scenes, the expert and the baselines
with the driving metrics, the image swap, blanked cameras, the step ablation, the model's attention shares on
straight against lane-change scenes, disturbed histories, the joint masked path against the cached one) and the
closed loop (`closed_loop`: the model, the expert, the expert's plans, both constant-velocity baselines and the
learned state-only one over held-out episodes, the model's in worker processes if asked), with the machine, the
renderer's frames per second and optionally the encoder probe (`metrics.encoder_probe`); `markdown` writes the
report and `main` is the command. Goals: open-loop ADE at 4 s at most 0.8x constant velocity with yaw rate's,
blanked cameras worse, commanded lane changes completed in at least 80% of the episodes where the expert completes
one, wrong way at most 5%, closed-loop failures at most 5%.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from planner_service.bench.clock import cpu_model
from planner_service.checkpoint import verify_checkpoint
from planner_service.config import require
from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.closed_loop import closed_loop, episode_score, model_episodes
from planner_service.demo.data import split_seeds
from planner_service.demo.metrics import aggregate, encoder_probe
from planner_service.demo.open_loop import joint_vs_cached, open_loop, open_loop_perturbed
from planner_service.demo.runner import ModelRunner
from planner_service.demo.state_baseline import StateOnlyPlanner
from planner_service.demo.world import expert_episode

log = logging.getLogger(__name__)


BASELINES = ("expert", "expert_plans", "constant_velocity", "constant_velocity_yaw_rate", "state_only")


def renderer_fps(cfg, frames: int = 40, image_path: str = "service") -> float:
    """Six-view mosaics per second by `image_path` (the service's: 1920x1080 render, JPEG, the service's decode)."""
    ep = expert_episode(split_seeds("validation", 1)[0], frames)
    scene, render = Scene(ep.road), Mosaics(cfg, image_path)
    render(ep.frames[0], scene)
    t = time.time()
    for f in ep.frames:
        render(f, scene)
    return frames / (time.time() - t)


def evaluate(ckpt: str | Path, scenes_n: int = 300, episodes: int = 50, seconds: float = 20.0,
             steps: list[int] = (1, 2, 4, 10), joint_scenes: int = 8, batch: int = 8,
             probe_data: list[str] | None = None, jobs: int = 1, time_limit_s: float | None = None,
             split: str = "validation", image_path: str = "service", state_only_steps: int = 3000,
             episode_skip: int = 0) -> dict:
    """Everything, on `split` ("validation": open-loop scenes and closed-loop episodes of the validation ranges,
    for every model choice; "test": the test ranges, once per shipped default), images by `image_path`
    (`cameras.Mosaics`). With jobs > 1 the model's closed-loop episodes run in `jobs` worker processes (one thread
    each) while this process runs the baselines and the open loop. With `time_limit_s` the model's closed loop
    starts no episode after that many seconds; the report says how many episodes ran (seeds in order, each
    worker taking every jobs-th), from `episode_skip` seeds into the split's closed-loop range. The learned
    state-only baseline is trained first (`state_only_steps` steps, 0: left out)."""
    require(split in ("validation", "test"), f"split {split!r} is not validation or test")
    info = verify_checkpoint(ckpt)
    t0 = time.time()
    deadline = t0 + time_limit_s if time_limit_s else None
    runner = ModelRunner(ckpt)
    cfg = runner.cfg
    state_only = StateOnlyPlanner(cfg, steps=state_only_steps) if state_only_steps else None
    seeds = split_seeds(f"{split}_closed", episodes, episode_skip)
    expert = closed_loop("expert", seeds, cfg, seconds, runner)
    expert_progress = {e["seed"]: e["progress_m"] for e in expert["per_episode"]}
    expert_completed = {e["seed"]: e["lane_change_completed"] for e in expert["per_episode"]}
    kw = {"expert_progress": expert_progress, "image_path": image_path, "expert_completed": expert_completed}
    cl = {name: closed_loop(name, seeds, cfg, seconds, runner, state_only=state_only, **kw)
          for name in BASELINES if name != "state_only" or state_only is not None}
    pool, futures = None, []
    if jobs > 1:
        torch.set_num_threads(1)
        # spawn, not fork: a child forked after torch ran its thread pools can hang in them
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
        futures = [pool.submit(model_episodes, str(ckpt), seeds[i::jobs], seconds, expert_progress, deadline,
                               image_path) for i in range(jobs)]
    out = {"checkpoint": {"path": str(ckpt), "name": info.name, "sha256": info.sha256, "trained": info.trained,
                          "dtype": runner.planner.dtype_name},
           "split": split, "image_path": image_path,
           "machine": {"cpu": cpu_model(), "capability": torch.backends.cpu.get_cpu_capability(),
                       "threads": torch.get_num_threads(), "jobs": jobs}}
    if state_only is not None:
        out["state_only"] = {"train_samples": state_only.samples, "train_mse": round(state_only.train_loss, 4),
                             "steps": state_only_steps}
    out["renderer_six_view_fps"] = round(renderer_fps(cfg, image_path=image_path), 1)
    log.info("renderer %.1f six-view frames/s (%s path)", out["renderer_six_view_fps"], image_path)
    if probe_data:
        out["encoder_probe"] = encoder_probe(probe_data, cfg)
        log.info("encoder probe: %s", out["encoder_probe"])
    out["open_loop"] = open_loop(runner, scenes_n, list(steps), batch, image_path, split, state_only)
    log.info("open loop: %s", json.dumps(out["open_loop"]["methods"]))
    out["open_loop_perturbed"] = open_loop_perturbed(runner, scenes_n, batch, image_path, split, state_only)
    log.info("open loop, disturbed histories: %s", json.dumps(out["open_loop_perturbed"]["methods"]))
    if joint_scenes and "video" in info.branches:
        out["joint_vs_cached"] = joint_vs_cached(ckpt, runner, joint_scenes, image_path)
        log.info("joint vs cached: %s", out["joint_vs_cached"])
    elif joint_scenes:  # a deploy checkpoint: the joint form needs the video branch it was stripped of
        out["joint_vs_cached_skipped"] = "the checkpoint holds only the action branch"
        log.info("joint vs cached: skipped (%s)", out["joint_vs_cached_skipped"])
    t1 = time.time()
    if pool is not None:
        per_episode = sorted((e for f in futures for e in f.result()), key=lambda e: e["seed"])
        pool.shutdown()
        for e in per_episode:  # the workers scored without the expert's lane changes
            e["score"] = episode_score(e, expert_completed)
        cl["model"] = aggregate(per_episode, time.time() - t0, expert_completed)
    else:
        cl["model"] = closed_loop("model", seeds, cfg, seconds, runner, deadline=deadline, **kw)
    done = {e["seed"] for e in cl["model"]["per_episode"]}
    if len(done) < len(seeds):  # the baselines over the same episodes as the model, for a like-for-like table
        for name in BASELINES:
            if name in cl:
                cl[name] = aggregate([e for e in cl[name]["per_episode"] if e["seed"] in done], cl[name]["seconds"],
                                     expert_completed)
    out["closed_loop_episodes_planned"] = len(seeds)
    out["closed_loop_seeds"] = [seeds[0], seeds[-1]]
    log.info("closed loop: model failures %.0f%% (waited %.0f s after the open loop)",
             100 * cl["model"]["failure_rate"], time.time() - t1)
    out["closed_loop"] = cl
    out["closed_loop_seconds"] = seconds
    out["seconds"] = round(time.time() - t0, 1)
    ol = out["open_loop"]["methods"]
    olp = out["open_loop_perturbed"]["methods"]
    m = cl["model"]
    out["goals"] = {
        "ade_4s_at_most_0.8x_constant_velocity_yaw_rate":
            ol["model"]["ade_4s"] <= 0.8 * ol["constant_velocity_yaw_rate"]["ade_4s"],
        "cameras_blanked_worse": (ol["cameras_blanked"]["ade_4s"] > 1.2 * ol["model"]["ade_4s"]
                                  and olp["cameras_blanked"]["ade_4s"] > 1.2 * olp["model"]["ade_4s"]),
        "lane_change_completed_in_at_least_80_percent": (m["lane_change_completion"] or 0.0) >= 0.8,
        "wrong_way_at_most_5_percent": (m["wrong_way_rate"] or 0.0) <= 0.05,
        "closed_loop_failures_at_most_5_percent": m["failure_rate"] <= 0.05,
    }
    return out


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _pose_table(methods: dict) -> list[str]:
    lines = ["| method | ADE 4 s (m) | FDE 4 s (m) | ADE 6 s (m) | speed err 4 s (m/s) | straight: lane offset 4 s (m) "
             "| braking ADE 4 s | braking overshoot 4 s (m) | lane change right way | wrong way | sideways while "
             "expert waits (m) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in methods.items():
        lines.append(f"| {name} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | "
                     f"{_fmt(m['speed_error_4s_mps'])} | {_fmt(m['straight_lane_offset_4s_m'])} | "
                     f"{_fmt(m['braking_ade_4s'])} | {_fmt(m['braking_overshoot_4s_m'])} | "
                     f"{_fmt(m['lane_change_right_way'], '.0%')} | {_fmt(m['lane_change_wrong_way'], '.0%')} | "
                     f"{_fmt(m['sideways_while_expert_waits_m'])} |")
    return lines


def _attention_table(attention: dict) -> list[str]:
    """The model's mean attention shares per command class (`metrics.attention_by_command`), one row per class."""
    rows = {name: a for name, a in attention.items() if a["scenes"]}
    if not rows:
        return []
    cams = list(next(iter(rows.values()))["cameras"])
    lines = ["Where the model's plans look (`explain`): the action tokens' mean attention shares over the scenes and "
             "the Euler steps of the model row's plans, averaged over heads and layers, a camera's summed over its "
             "reference latent frames; straight scenes against lane-change ones (command left or right), the case for "
             "the side and rear views:", "",
             "| scenes | n | state | " + " | ".join(cams) + " | actions |", "|---|---:|" + "---:|" * (len(cams) + 2)]
    for name, a in rows.items():
        lines.append(f"| {name.replace('_', ' ')} | {a['scenes']} | {a['state']:.3f} | "
                     + " | ".join(f"{a['cameras'][c]:.3f}" for c in cams) + f" | {a['actions']:.3f} |")
    return lines


def markdown(res: dict) -> str:
    ol = res["open_loop"]
    m0 = ol["methods"]["expert"]
    lines = [f"# Demo world evaluation: `{res['checkpoint']['name']}` on the {res['split']} split", "",
             f"Checkpoint sha256 `{res['checkpoint']['sha256'][:16]}...` (trained: {res['checkpoint']['trained']}, "
             f"{res['checkpoint']['dtype']}), {res['machine']['cpu']} ({res['machine']['capability']}), "
             f"{res['machine']['threads']} threads, {res['machine']['jobs']} jobs; images through the "
             f"{res['image_path']} path; renderer {res['renderer_six_view_fps']} six-view frames/s.", "",
             f"## Open loop: {ol['scenes']} {res['split']} scenes (seeds {ol['seeds'][0]}..{ol['seeds'][1]}), "
             f"commands {ol['commands']}", "",
             f"{m0['straight_scenes']} straight, {m0['braking_scenes']} braking (the expert slows by more than 1.5 m/s "
             f"within 4 s), {m0['lane_change_scenes']} commanded lane-change (the expert moves more than 1 m "
             f"sideways within 6 s) and {m0['waiting_scenes']} waiting scenes (commanded, the expert moves less than "
             f"0.5 m). Lane offsets in the road's frame; `image_swap`: the model on the next scene's images with this "
             f"scene's state.", "", *_pose_table(ol["methods"])]
    sw = ol["image_swap"]
    lines += ["", f"Image swap: correlation of the planned lateral offset at 4 s with the image scene's expert path "
                  f"{_fmt(sw['with_image_scene'])}, with the state scene's {_fmt(sw['with_state_scene'])}."]
    lc = ol["lane_change"]
    if lc.get("scenes"):
        lines += ["", f"Scenes under a left/right command: {lc['scenes']}", "",
                  "| method | ADE 4 s | FDE 4 s | ADE 6 s | FDE 6 s |", "|---|---:|---:|---:|---:|"]
        for name in ("model", "side_rear_blanked", "constant_velocity"):
            m = lc[name]
            lines.append(f"| {name} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    if "attention" in ol:  # reports written before the shares were measured have none
        lines += ["", *_attention_table(ol["attention"])]
    if "open_loop_perturbed" in res:
        op = res["open_loop_perturbed"]
        lines += ["", f"Disturbed histories: the same seeds recorded with the disturbed expert (median |lane offset| "
                      f"{op['median_abs_lane_offset_m']:.2f} m at the current tick), the clean expert's recovering "
                      f"future as the truth, {op['scenes']} scenes", "", *_pose_table(op["methods"])]
    lines += ["", "Euler steps (same prefix and noise):", "", "| steps | ADE 4 s | FDE 4 s | ADE 6 s | FDE 6 s |",
              "|---:|---:|---:|---:|---:|"]
    for n, m in ol["step_ablation"].items():
        lines.append(f"| {n} | {m['ade_4s']:.2f} | {m['fde_4s']:.2f} | {m['ade_6s']:.2f} | {m['fde_6s']:.2f} |")
    if "joint_vs_cached" in res:
        j = res["joint_vs_cached"]
        lines += ["", f"Joint masked path (both branches, actions and future latents denoised together) vs the "
                      f"stripped cached path, {j['scenes']} scenes: max pose difference "
                      f"{j['max_abs_pose_diff_m']:.4f} m, max relative velocity difference "
                      f"{j['max_rel_velocity_diff']:.2e} (the self-check tolerance of these weights, "
                      f"{j['self_check_tolerance']:.0e}: {'within' if j['within_tolerance'] else 'NOT within'})."]
    elif "joint_vs_cached_skipped" in res:
        lines += ["", f"Joint masked path vs the stripped cached path: not run ({res['joint_vs_cached_skipped']})."]
    cl = res["closed_loop"]
    planned = res.get("closed_loop_episodes_planned", cl["model"]["episodes"])
    first, last = res["closed_loop_seeds"]
    ran = "" if planned == cl["model"]["episodes"] else f" (of {planned} planned: the time limit stopped the rest)"
    lines += ["", f"## Closed loop: {cl['model']['episodes']} {res['split']} episodes{ran} of "
                  f"{res['closed_loop_seconds']:g} s at 2 Hz (seeds {first}..{last})", "",
              "| driver | collision | off-road | collision or off-road (95% interval) | lane change completed "
              "| wrong way | lane keeping | progress | score |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in cl.items():
        lo, hi = m["failure_interval_95"]
        lines.append(f"| {name} | {m['collision_rate']:.0%} | {m['off_road_rate']:.0%} | {m['failure_rate']:.0%} "
                     f"({lo:.0%}-{hi:.0%}) | {_fmt(m['lane_change_completion'], '.0%')} of "
                     f"{m['lane_change_episodes']} | {_fmt(m['wrong_way_rate'], '.0%')} | {m['lane_keeping']:.2f} | "
                     f"{m['progress']:.2f} | {m['score']:.2f} |")
    lines += ["", "Lane change completed: the route's target lane reached within 10 s of the command, over the "
                  "episodes where the expert completes it; wrong way: more than 1 m from the start lane's centre away "
                  "from the target, over the commanded episodes. Score = NC x DAC x (5 EP + 2 LK + 5 CF) / 12 per "
                  "episode (NAVSIM-PDMS-like; CF: the command followed), averaged.", ""]
    if "state_only" in res:
        so = res["state_only"]
        lines += [f"state_only: an MLP on the ego-state history, {so['train_samples']} train-split samples, "
                  f"{so['steps']} steps, train MSE {so['train_mse']} (normalized actions).", ""]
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
                   args.probe_data, args.jobs, args.time_limit_s, args.split, args.image_path, args.state_only_steps,
                   args.episode_skip)
    text = json.dumps(res, indent=2)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(text + "\n")
        out.with_suffix(".md").write_text(markdown(res))
    print(json.dumps({k: res[k] for k in ("split", "image_path", "goals", "seconds")}))
    return 0

