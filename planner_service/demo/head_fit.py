"""A trained checkpoint's action head output layer refitted by least squares on the frozen model's own features.

Why: the flow loss is quadratic in the action head's last Linear (dim -> 3) given everything before it, so its
minimum over that layer alone is a ridge regression with a closed form. SGD had not reached it: on the embedded
default the per-token least-squares layer cut the flow loss on its own features by a third and ADE at 4 s on
validation from 2.11 to 1.24 m through the service's image path (benchmarks/results/experiments/
demo-diagnose-cpu.md), while a ridge readout of the same features reached 0.70 m: the encoder and the backbone
carry the plan; the head's readout was what lost it.

1. data: expert episodes of the train split (a `perturbed_share` of them disturbed, as the trainer draws them),
   through the service's image path, encoded by the checkpoint's own VAE (`build_dataset`);
2. features: per sample, `draws` noisy action sets at flow times from the trainer's distribution (`flow_times`,
   the sampler's shift) through the whole frozen model on the cached path (float32): the head Linear's input
   (B, A, D) and the flow target eps - A_0;
3. fit: [features, 1] -> target by ridge (float64, `ridge` relative to the Gram matrix's mean diagonal); every
   other tensor is copied bitwise (`check_rest`).
The flow loss of the old and the new layer on those features goes to config.json's `training.head_fit`.

    planner-service fit-action-head CKPT OUT [--episodes 60 --draws 8 --jobs 2]
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from planner_service.checkpoint import load_checkpoint, read_config, read_state_dict, save_checkpoint
from planner_service.demo.data import LatentDataset, build_dataset, split_seeds
from planner_service.demo.train import flow_times
from planner_service.demo.video_branch import _pool_map
from planner_service.planner import load_model

log = logging.getLogger(__name__)

HEAD = ("sv.action_head.head.weight", "sv.action_head.head.bias")  # (3, D), (3,)


@dataclasses.dataclass(frozen=True)
class HeadFitConfig:
    episodes: int = 60
    samples_per_episode: int = 12
    perturbed_share: float = 0.5  # the recipe's first stage draws this share of disturbed episodes
    draws: int = 8  # noisy action sets per sample
    ridge: float = 1e-3
    batch: int = 16
    jobs: int = 2
    seed: int = 0


def _part(args: tuple) -> dict:
    """One worker's samples: the checkpoint's own encoder, float32, the service's image path."""
    ckpt, out, cfg, seeds, hc = args
    torch.set_num_threads(1)
    encoder = load_checkpoint(ckpt, "cpu", torch.float32)[0].vae
    return build_dataset(out, encoder, cfg, seeds, samples_per_episode=hc.samples_per_episode, video_share=0.0,
                         perturbed_share=hc.perturbed_share, log_every=10)


def head_data(ckpt: str | Path, work: Path, hc: HeadFitConfig) -> LatentDataset:
    cfg = read_config(ckpt)["planner"]
    parts = [work / f"part-{i}" for i in range(max(1, hc.jobs))]
    seeds = split_seeds("train", hc.episodes)
    todo = [(str(ckpt), str(p), cfg, seeds[i::len(parts)], hc) for i, p in enumerate(parts)
            if not (p / "meta.json").exists()]
    _pool_map(_part, todo, hc.jobs)
    return LatentDataset([str(p) for p in parts])


@torch.inference_mode()
def head_features(model, data: LatentDataset, hc: HeadFitConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(X (N * draws * A, D) float32: the head Linear's inputs, Y (same rows, 3): the flow targets eps - A_0)."""
    linear, seen = model.sv.action_head.head, []
    hook = linear.register_forward_hook(lambda mod, args, out: seen.append(args[0].float()))
    g = torch.Generator().manual_seed(hc.seed)
    xs, ys = [], []
    try:
        for i in range(0, len(data), hc.batch):
            b = data.batch(torch.arange(i, min(i + hc.batch, len(data))))
            a0 = b["actions"]  # (B, A, 3)
            cache = model.encode_prefix(b["state"], b["z_ref"])
            for _ in range(hc.draws):
                t = flow_times(len(a0), model.cfg.flow_shift, g)  # (B,)
                eps = torch.randn(a0.shape, generator=g)
                seen.clear()
                model.action_velocity(cache, (1 - t)[:, None, None] * a0 + t[:, None, None] * eps, t)
                xs.append(seen[0].reshape(-1, seen[0].shape[-1]))
                ys.append((eps - a0).reshape(-1, a0.shape[-1]))
    finally:
        hook.remove()
    return torch.cat(xs), torch.cat(ys)


def fit_linear(x: torch.Tensor, y: torch.Tensor, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Ridge regression of y (N, k) on [x, 1] (N, D + 1), float64: (weight (k, D), bias (k,)) float32."""
    a = torch.cat([x, torch.ones(len(x), 1)], 1).double()
    gram = a.T @ a
    gram += ridge * gram.diagonal().mean() * torch.eye(len(gram), dtype=gram.dtype)
    sol = torch.linalg.solve(gram, a.T @ y.double())  # (D + 1, k)
    return sol[:-1].T.float().contiguous(), sol[-1].float().contiguous()


def flow_mse(x: torch.Tensor, y: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> float:
    return float(((x @ weight.float().T + bias.float() - y) ** 2).mean())


def fit(ckpt: str | Path, out: str | Path, hc: HeadFitConfig = HeadFitConfig(), work: str | Path | None = None) -> Path:
    """The checkpoint `out` (must not exist): `ckpt` with the action head's last Linear refitted, every other
    tensor and branch as stored. `work` (default out + ".work") keeps the rendered data for a rerun."""
    ckpt, out = Path(ckpt), Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    data = head_data(ckpt, work, hc)
    model, _ = load_model(ckpt, "cpu", "float32")  # the exact model: bf16 weights widen without loss
    x, y = head_features(model, data, hc)
    old_w, old_b = (t.detach().float() for t in (model.sv.action_head.head.weight, model.sv.action_head.head.bias))
    weight, bias = fit_linear(x, y, hc.ridge)
    before, after = flow_mse(x, y, old_w, old_b), flow_mse(x, y, weight, bias)
    log.info("action head flow loss on %d feature rows: %.4f -> %.4f", len(x), before, after)
    raw = read_config(ckpt)
    branches = tuple(raw.get("branches") or ("action",))
    sd, info = read_state_dict(ckpt, branches, "cpu")
    sd = {**sd, HEAD[0]: weight.to(sd[HEAD[0]].dtype), HEAD[1]: bias.to(sd[HEAD[1]].dtype)}
    record = {**dataclasses.asdict(hc), "from": {"path": str(ckpt), "name": raw.get("name"),
                                                  "version": raw.get("version")},
              "refitted": list(HEAD), "samples": len(data), "feature_rows": len(x),
              "flow_loss_before": round(before, 5), "flow_loss_after": round(after, 5),
              "seconds": round(time.time() - t0)}
    save_checkpoint(sd, info.config, out, branches, trained=bool(raw.get("trained")), dtype=info.config.dtype,
                    name=raw.get("name"), version=f"{raw.get('version', '1')}+head",
                    training={**(raw.get("training") or {}), "head_fit": record})
    check_rest(ckpt, out)
    (work / "fit.json").write_text(json.dumps(record, indent=2) + "\n")
    return out


def check_rest(source: str | Path, fitted: str | Path) -> None:
    """ValueError unless every tensor of `fitted` but the head's last Linear equals `source`'s, bitwise."""
    branches = tuple(read_config(source).get("branches") or ("action",))
    a, _ = read_state_dict(source, branches, "cpu")
    b, _ = read_state_dict(fitted, branches, "cpu")
    diff = [k for k in a if k not in HEAD and (k not in b or a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k]))]
    if diff or set(a) != set(b):
        raise ValueError(f"{fitted} differs from {source} beyond the action head's Linear: {diff[:3]}")
