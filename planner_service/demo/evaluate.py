"""`planner-service eval-demo`: the whole evaluation of a checkpoint in the demo world, as JSON and a markdown report.

`evaluate` runs the open loop (`open_loop`: held-out scenes, the baselines, blanked cameras, the step ablation,
disturbed histories, the joint masked path against the cached one) and the closed loop (`closed_loop`: the model,
the expert, the expert's plans and constant velocity over held-out episodes, the model's in worker processes if
asked), with the renderer's frames per second and optionally the encoder probe (`metrics.encoder_probe`); `markdown`
writes the report and `main` is the command. Goals: open-loop ADE at 4 s at most half of constant velocity's,
blanked cameras worse, closed-loop failures at most 5%.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from planner_service.checkpoint import verify_checkpoint
from planner_service.demo.cameras import Scene, render_mosaic, view_rig
from planner_service.demo.closed_loop import closed_loop, model_episodes
from planner_service.demo.data import split_seeds
from planner_service.demo.metrics import aggregate, encoder_probe
from planner_service.demo.open_loop import joint_vs_cached, open_loop, open_loop_perturbed
from planner_service.demo.runner import ModelRunner
from planner_service.demo.world import expert_episode

log = logging.getLogger(__name__)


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
        futures = [pool.submit(model_episodes, str(ckpt), seeds[i::jobs], seconds, expert_progress, deadline)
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
                      f"stripped cached path, {j['scenes']} scenes: max pose difference "
                      f"{j['max_abs_pose_diff_m']:.4f} m, max relative velocity difference "
                      f"{j['max_rel_velocity_diff']:.2e} (the self-check tolerance of these weights, "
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

