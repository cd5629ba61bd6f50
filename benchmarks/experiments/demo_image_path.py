"""The demo's two image paths compared: views rendered straight at the model's size ("direct", what the
checkpoints before the service path were trained and evaluated on) against the service's mosaic of the rig's six
1920x1080 JPEGs ("service": render at the sensor size, JPEG quality 90 as `drive` sends them, the service's own
decode, resize and crop, `planner_service.preprocess.decode_camera_set`).

Measured on validation-split scenes (`data.split_seeds("validation")`, the open loop's ticks):
- pixels: the mean absolute difference (8-bit units), its 99th percentile and maximum, and the share of values
  more than 8 off;
- cost: milliseconds per six-view mosaic of each path (render; render + encode + decode), one thread;
- the planner (a checkpoint, e.g. the embedded default): ADE at 4 s on each path over the same scenes, the
  paired difference with a bootstrap 95% interval, and the share of scenes the service path is worse in.

    OMP_NUM_THREADS=1 python -m benchmarks.experiments.demo_image_path weights/demo --scenes 48 \
        --out benchmarks/results/experiments
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import numpy as np
import torch

from benchmarks.common import add_output_flags, md_table, write_results
from planner_service.config import preset
from planner_service.demo.cameras import Mosaics, Scene
from planner_service.demo.metrics import ade_fde
from planner_service.demo.open_loop import scenes
from planner_service.demo.runner import ModelRunner

log = logging.getLogger("benchmarks.demo_image_path")


def pixels_and_cost(cfg, items: list[dict]) -> dict:
    """Pixel difference and per-mosaic cost of the two paths on each scene's current frame."""
    direct, service = Mosaics(cfg, "direct"), Mosaics(cfg, "service")
    diffs, cost = [], {"direct": 0.0, "service": 0.0}
    for it in items:
        sc = it["scene"]
        scene = Scene(sc["road"])
        out = {}
        for name, render in (("direct", direct), ("service", service)):
            t = time.perf_counter()
            out[name] = render(sc["frame"], scene)
            cost[name] += time.perf_counter() - t
        diffs.append(np.abs(out["direct"].astype(np.int16) - out["service"].astype(np.int16)))
    d = np.stack(diffs)
    return {"mean_abs": round(float(d.mean()), 3), "p99": float(np.percentile(d, 99)), "max": int(d.max()),
            "share_over_8": round(float((d > 8).mean()), 4),
            "ms_per_mosaic": {k: round(1e3 * v / len(items), 1) for k, v in cost.items()}}


def planner_ade(ckpt: str, count: int, batch: int = 8, seed: int = 0) -> dict:
    """ADE at 4 s of the checkpoint's plans on both paths (same scenes, states, noise), paired."""
    runner = ModelRunner(ckpt)
    cfg, n0 = runner.cfg, runner.cfg.num_steps
    per_path = {}
    for path in ("direct", "service"):
        items = scenes(count, cfg, image_path=path)
        gt = np.stack([it["sample"]["poses"] for it in items])
        ego = np.stack([it["sample"]["ego_states"] for it in items])
        plans = []
        for i in range(0, len(items), batch):
            part = items[i:i + batch]
            z = torch.cat([runner.encode(it["sample"]["mosaics"][None]) for it in part])
            plans.append(runner.sample(ego[i:i + batch], z, [it["seed"] for it in part], [n0])[n0])
        pred = np.concatenate(plans)
        per_path[path] = np.array([ade_fde(p, g, cfg.navsim_poses)[0] for p, g in zip(pred, gt)])
    diff = per_path["service"] - per_path["direct"]
    rng = np.random.default_rng(seed)
    boot = [rng.choice(diff, len(diff)).mean() for _ in range(2000)]
    return {"scenes": len(diff), "ade_4s": {k: round(float(v.mean()), 3) for k, v in per_path.items()},
            "paired_diff": round(float(diff.mean()), 3),
            "paired_diff_ci95": [round(float(np.percentile(boot, q)), 3) for q in (2.5, 97.5)],
            "service_worse_share": round(float((diff > 0).mean()), 3)}


def markdown(res: dict) -> str:
    px, pl = res["pixels"], res.get("planner")
    lines = ["# The demo's image paths: rendered at the view size vs the service's mosaic of 1920x1080 JPEGs", "",
             f"{res['scenes']} validation scenes (current frame of each), preset `{res['preset']}`, one thread. "
             f"Command: `{res['command']}`", "",
             md_table(["measure", "value"], [
                 ["mean abs difference (8-bit)", px["mean_abs"]], ["99th percentile", px["p99"]], ["max", px["max"]],
                 ["share of values > 8 off", f"{px['share_over_8']:.1%}"],
                 ["ms per mosaic, direct", px["ms_per_mosaic"]["direct"]],
                 ["ms per mosaic, service (render 1920x1080 + JPEG + decode)", px["ms_per_mosaic"]["service"]]])]
    if pl:
        lines += ["", f"Planner `{res['checkpoint']}`, {pl['scenes']} scenes, same states and noise:", "",
                  md_table(["path", "ADE 4 s (m)"], [[k, v] for k, v in pl["ade_4s"].items()]), "",
                  f"Paired difference service - direct: {pl['paired_diff']:+.3f} m (bootstrap 95% interval "
                  f"{pl['paired_diff_ci95'][0]:+.3f} to {pl['paired_diff_ci95'][1]:+.3f}); the service path is "
                  f"worse in {pl['service_worse_share']:.0%} of the scenes."]
    lines += ["", "Decision: the two paths do not agree within a small bound (edges are anti-aliased by the 1920 -> 455 "
                  "area resize and the JPEG, hard in the small render), so training data, `eval-demo` and `drive` all "
                  "use the service path (`cameras.Mosaics`, the default); `direct` stays as an option for the "
                  "checkpoints trained on it."]
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?", default=None, help="a planner to score on both paths (default: none)")
    p.add_argument("--scenes", type=int, default=48)
    p.add_argument("--preset", default="demo", help="the config whose view size is compared without a checkpoint")
    p.add_argument("--name", default="demo-image-path-cpu")
    add_output_flags(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(1)
    cfg = ModelRunner(args.checkpoint).cfg if args.checkpoint else preset(args.preset)
    items = scenes(args.scenes, cfg, image_path="direct")
    res = {"scenes": len(items), "preset": cfg.name, "checkpoint": args.checkpoint,
           "command": "OMP_NUM_THREADS=1 python -m benchmarks.experiments.demo_image_path "
                      + (f"{args.checkpoint} " if args.checkpoint else "") + f"--scenes {args.scenes} --out benchmarks/results/experiments",
           "pixels": pixels_and_cost(cfg, items)}
    log.info("pixels: %s", res["pixels"])
    if args.checkpoint:
        res["planner"] = planner_ade(args.checkpoint, args.scenes)
    text = markdown(res)
    write_results(args.name, res, text, args)
    print(text)
    print(json.dumps(res.get("planner", res["pixels"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
