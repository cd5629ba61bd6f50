"""Does a demo checkpoint read its cameras? The action velocity's sensitivity to the images, and where the action
queries look.

On held-out-by-nothing training samples of a latent dataset (`planner_service.demo.data`; the question is what the
network does with an input, not how well it generalizes), at the sampler's second flow time and fixed noise:
- the mean absolute change of the action velocity, relative to its mean magnitude, when each sample gets another
  sample's reference latents (`images_swapped`), all-zero latents (`images_zeroed`), or another sample's ego
  state (`states_swapped`). A planner that reads the road changes its plan with the road: `images_swapped`
  near zero while `images_zeroed` is large means it uses only what every image has in common;
- per DiT block, the attention mass of the action queries on the state tokens, the image tokens and the action
  tokens, and the largest weight one image token gets (uniform attention over the image tokens is 1 / their
  count: weights near that average the view away).

    python -m benchmarks.experiments.demo_image_use weights/demo --data runs/data/perturbed/part-0 --save --name demo-image-use-cpu
"""

from __future__ import annotations

import argparse
import json
import logging

import torch

from benchmarks.common import add_output_flags, md_table, write_results
from planner_service.checkpoint import read_config
from planner_service.demo.action_attention import velocity_and_attention
from planner_service.demo.data import LatentDataset
from planner_service.demo.train import TrainConfig, load_weights, training_model

log = logging.getLogger("benchmarks.demo_image_use")


def load(ckpt: str):
    cfg = read_config(ckpt)["planner"].replace(dtype="float32")
    model = training_model(TrainConfig(preset=cfg.name), cfg).eval()
    return model, load_weights(model, ckpt)


def measure(ckpt: str, data_dirs: list[str], samples: int, seed: int = 0) -> dict:
    model, info = load(ckpt)
    cfg = model.cfg
    data = LatentDataset(data_dirs)
    idx = torch.linspace(0, len(data) - 1, samples).long()  # spread over the dataset's episodes
    batch = data.batch(idx)
    state, z = batch["state"], batch["z_ref"]
    g = torch.Generator().manual_seed(seed)
    a_t = torch.randn(samples, cfg.action_tokens, cfg.action_dim, generator=g)
    t = cfg.schedule()[1]
    other = torch.roll(torch.arange(samples), 1)  # every sample's neighbour in the spread: another episode
    v, weights = velocity_and_attention(model, state, z, a_t, t)
    scale = float(v.abs().mean())

    def change(state_, z_):
        return float((velocity_and_attention(model, state_, z_, a_t, t)[0] - v).abs().mean()) / scale

    n_state, n_img = cfg.history, cfg.prefix_tokens - cfg.history
    blocks = []
    for i, w in enumerate(weights):
        blocks.append({"block": i, "state_mass": float(w[..., :n_state].sum(-1).mean()),
                       "image_mass": float(w[..., n_state:cfg.prefix_tokens].sum(-1).mean()),
                       "action_mass": float(w[..., cfg.prefix_tokens:].sum(-1).mean()),
                       "max_image_token_weight": float(w[..., n_state:cfg.prefix_tokens].amax(-1).mean())})
    return {"checkpoint": {"path": ckpt, "name": info.name, "sha256": info.sha256, "version": info.version},
            "samples": samples, "flow_time": t, "velocity_mean_abs": scale,
            "relative_change": {"images_swapped": change(state, z[other]),
                                "images_zeroed": change(state, torch.zeros_like(z)),
                                "states_swapped": change(state[other], z)},
            "uniform_image_weight": 1.0 / n_img, "attention": blocks}


def markdown(results: list[dict], data_dirs: list[str]) -> str:
    lines = ["# Does the demo checkpoint read its cameras?", "",
             f"Data: {', '.join(data_dirs)}; {results[0]['samples']} samples spread over it, flow time "
             f"{results[0]['flow_time']:.4f} (the sampler's second), fixed noise. Relative change of the action "
             "velocity when the input part is replaced by another sample's (or zeros):", ""]
    lines.append(md_table(["checkpoint", "images swapped", "images zeroed", "states swapped"],
                      [[r["label"],
                        f"{r['relative_change']['images_swapped']:.4f}", f"{r['relative_change']['images_zeroed']:.3f}",
                        f"{r['relative_change']['states_swapped']:.3f}"] for r in results]))
    for r in results:
        lines += ["", f"Action-query attention of {r['label']} (uniform over the image tokens: "
                      f"{r['uniform_image_weight']:.5f} each):", ""]
        lines.append(md_table(["block", "on state", "on images", "on actions", "max on one image token"],
                          [[b["block"], f"{b['state_mass']:.3f}", f"{b['image_mass']:.3f}", f"{b['action_mass']:.3f}",
                            f"{b['max_image_token_weight']:.4f}"] for b in r["attention"]]))
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--data", nargs="+", required=True, help="latent dataset folders (shard-*.pt)")
    p.add_argument("--samples", type=int, default=48)
    p.add_argument("--labels", nargs="*", default=None, help="a name per checkpoint for the tables (default: path)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--name", default="demo-image-use-cpu")
    add_output_flags(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    labels = args.labels or []
    results = [measure(c, args.data, args.samples) for c in args.checkpoints]
    for i, r in enumerate(results):
        ck = r["checkpoint"]
        r["label"] = labels[i] if i < len(labels) else f"`{ck['path']}` (v{ck['version']}, sha256 {ck['sha256'][:12]})"
    text = markdown(results, args.data)
    write_results(args.name, {"data": args.data, "results": results}, text, args)
    print(text)
    print(json.dumps([{"checkpoint": r["checkpoint"]["path"], **r["relative_change"]} for r in results]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
