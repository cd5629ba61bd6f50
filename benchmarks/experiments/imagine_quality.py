"""How good are the imagined future views? PSNR and SSIM (scikit-image) of a two-branch checkpoint's imagined frames
against the demo world's real future, beside a copy-the-last-frame baseline, per camera and per future frame.

Scenes: the demo world's test split (`planner_service.demo.data.split_seeds("test")`, the scene and tick that
`planner-service imagine --demo-seed N` draws for N = 0, 1, ...), each imagined once (`Planner.plan(imagine=...)`,
the joint masked forward and the VAE decoder, the checkpoint's own steps, seed = the scene's index). The baseline
repeats the current frame (the last of the history) for every future frame: a model that has learned nothing about
motion scores about that. Scores are computed per camera view (view_h x view_w RGB, data range 255), averaged over
the scenes; a higher PSNR / SSIM is better.

    python -m benchmarks.experiments.imagine_quality CKPT --scenes 16 --save --name imagine-quality-cpu-avx2-demo-float32

Needs a two-branch checkpoint: the embedded default `weights/demo` is a deploy (action-only) one, refused;
`planner-service fit-video-branch weights/demo runs/demo-two-branch` makes its two-branch form (the same plans).
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from benchmarks.common import add_output_flags, machine_slug, md_table, write_results
from planner_service.bench.clock import device_name
from planner_service.checkpoint import read_config
from planner_service.imagine_cli import demo_scene
from planner_service.planner import Planner

log = logging.getLogger("benchmarks.imagine_quality")
PSNR_CAP = 100.0  # dB for identical frames (skimage answers inf)


def frame_scores(pred: np.ndarray, real: np.ndarray, cameras) -> dict:
    """pred, real uint8 (T, view_h, mosaic_w, 3) -> {"psnr"|"ssim": {camera: [one score per future frame]}}."""
    w = real.shape[2] // len(cameras)
    out = {"psnr": {}, "ssim": {}}
    for c, cam in enumerate(cameras):
        p, r = pred[..., c * w:(c + 1) * w, :], real[..., c * w:(c + 1) * w, :]
        with np.errstate(divide="ignore"):  # identical frames: inf, capped
            out["psnr"][cam] = [min(PSNR_CAP, float(peak_signal_noise_ratio(rt, pt, data_range=255)))
                                for pt, rt in zip(p, r)]
        out["ssim"][cam] = [float(structural_similarity(rt, pt, channel_axis=-1, data_range=255))
                            for pt, rt in zip(p, r)]
    return out


def evaluate(ckpt: str, scenes: int, device: str = "cpu") -> dict:
    planner = Planner.from_checkpoint(ckpt, device, imagine=True)
    cfg = planner.cfg
    sums = {m: {"imagined": None, "last_frame": None} for m in ("psnr", "ssim")}
    for i in range(scenes):
        x = demo_scene(i, cfg)
        plan = planner.plan(x["mosaics"][None], x["ego_states"][None], [i], imagine=[True])[0]
        real = x["future"][:cfg.future_frames]
        last = np.repeat(x["mosaics"][-1:], len(real), axis=0)  # the baseline: the current frame, held
        for name, pred in (("imagined", plan.future), ("last_frame", last)):
            scores = frame_scores(pred, real, cfg.cameras)
            for m in sums:
                arr = np.array([scores[m][cam] for cam in cfg.cameras])  # (cameras, frames)
                sums[m][name] = arr if sums[m][name] is None else sums[m][name] + arr
        log.info("scene %d/%d (seed %d)", i + 1, scenes, x["seed"])
    info = planner.card()
    means = {m: {k: (v / scenes).tolist() for k, v in d.items()} for m, d in sums.items()}
    made = (read_config(ckpt).get("training") or {}).get("video_branch")  # fit-video-branch's record, if any
    return {"checkpoint": {"path": ckpt, "name": info["name"], "sha256": info["sha256"], "trained": info["trained"],
                           "video_branch": made},
            "machine": device_name(device), "machine_slug": machine_slug(device), "dtype": planner.dtype_name,
            "scenes": scenes, "split": "test", "cameras": list(cfg.cameras), "future_frames": cfg.future_frames,
            "frame_dt_s": cfg.action_dt, "num_steps": cfg.num_steps, "scores": means}


def markdown(r: dict) -> str:
    cams, dt = r["cameras"], r["frame_dt_s"]
    lines = ["# Imagined future views against the real future", "",
             f"Checkpoint `{r['checkpoint']['path']}` ({r['checkpoint']['name']}, "
             f"trained {r['checkpoint']['trained']}), {r['scenes']} scenes of the demo world's {r['split']} split "
             "through the service's image path, "
             f"{r['num_steps']} steps, computed in {r['dtype']} on {r['machine']} ({r['machine_slug']}). Mean over "
             "the scenes; the baseline repeats the current frame.", ""]
    made = r["checkpoint"].get("video_branch")
    if made:
        lines += [f"Its video branch was fitted with the action model of `{made['from']['path']}` frozen "
                  f"(`planner-service fit-video-branch`: the decoder {made['decoder_minutes']} min, the head "
                  f"{made['head_minutes']} min on {made['train_samples']} training samples; validation video loss "
                  f"{made['validation_video_loss_seeded_head']} with the seeded head, {made['validation_video_loss']} "
                  "fitted): the DiT's blocks never learned the future video, so this is a floor for joint "
                  "training.", ""]
    for m, unit in (("psnr", " (dB)"), ("ssim", "")):
        s = r["scores"][m]
        lines += [f"## {m.upper()}{unit} per camera (mean over the future frames)", ""]
        lines.append(md_table(["camera", "imagined", "last frame"],
                              [[cam, f"{np.mean(s['imagined'][c]):.3f}", f"{np.mean(s['last_frame'][c]):.3f}"]
                               for c, cam in enumerate(cams)]))
        lines += ["", f"## {m.upper()}{unit} per future frame (mean over the cameras)", ""]
        frames = np.array(s["imagined"]).mean(0), np.array(s["last_frame"]).mean(0)
        lines.append(md_table(["future frame", "imagined", "last frame"],
                              [[f"+{(t + 1) * dt:.1f} s", f"{a:.3f}", f"{b:.3f}"]
                               for t, (a, b) in enumerate(zip(*frames))]))
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", help="a two-branch checkpoint")
    p.add_argument("--scenes", type=int, default=16, help="test-split scenes")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--name", default="imagine-quality-cpu")
    add_output_flags(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    r = evaluate(args.checkpoint, args.scenes, args.device)
    text = markdown(r)
    write_results(args.name, r, text, args)
    print(text)
    print(json.dumps({m: {k: float(np.mean(v)) for k, v in d.items()} for m, d in r["scores"].items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
