"""Does the flow head lose what the model knows? A trained checkpoint's action head output layer refitted by least
squares on the frozen model's own features, and how the refit drives.

Why: a ridge readout of the features the action head reads (benchmarks/experiments/demo_diagnose.py) plans with
0.70 m ADE at 4 s on validation where the flow planner has 2.11 m, so the encoder and the backbone carry the plan.
The flow loss is quadratic in the head's last Linear (dim -> 3) given everything before it, so its minimum over
that layer alone has a closed form. This writes that refit (or a blend of it with the trained layer) as a
checkpoint for `eval-demo`; the four validation evals are in
benchmarks/results/experiments/demo-head-refit-cpu-avx512-demo-bfloat16.md. Measured on the embedded default:
the refit halves the open-loop error and drives worse in closed loop, so the recipe does not use it.

1. data: expert episodes of the train split (a `perturbed_share` of them disturbed, as the trainer draws them)
   and, with `dagger_episodes`, the checkpoint's own closed-loop rollouts labelled by the expert (a DAgger round,
   `train.rollout_episodes`: the states its plans drive into), through the service's image path, encoded by the
   checkpoint's own VAE (`build_dataset`);
2. features: per sample, `draws` noisy action sets at flow times from the trainer's distribution (`flow_times`,
   the sampler's shift) through the whole frozen model on the cached path (float32): the head Linear's input
   (B, A, D) and the flow target eps - A_0;
3. fit: [features, 1] -> target by ridge (float64, `ridge` relative to the Gram matrix's mean diagonal), each
   braking sample weighted 1 + `brake_weight`; the layer written is (1 - blend) trained + blend refit in the
   output `rows` asked for (the trained rows elsewhere), and every other tensor is copied bitwise
   (`check_rest`). The flow loss of the old and the written layer on those features goes to config.json's
   `training.head_fit`.

    OMP_NUM_THREADS=1 python -m benchmarks.experiments.demo_head_refit weights/demo runs/demo-head --episodes 60
    planner-service eval-demo runs/demo-head --split validation --scenes 60 --episodes 24 --steps 2 --out runs/val-head
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from planner_service.checkpoint import load_checkpoint, read_config, read_state_dict, save_checkpoint
from planner_service.demo.data import LatentDataset, build_dataset, split_seeds
from planner_service.demo.train import braking, flow_times, rollout_episodes
from planner_service.demo.video_branch import check_unchanged, pool_map
from planner_service.planner import load_model

log = logging.getLogger(__name__)

HEAD = ("sv.action_head.head.weight", "sv.action_head.head.bias")  # (3, D), (3,)


@dataclasses.dataclass(frozen=True)
class HeadFitConfig:
    episodes: int = 60
    samples_per_episode: int = 12
    perturbed_share: float = 0.5  # the recipe's first stage draws this share of disturbed episodes
    dagger_episodes: int = 0  # the checkpoint's own closed-loop rollouts, labelled by the expert
    brake_weight: float = 0.0  # braking samples weigh 1 + this (the recipe's DAgger stage draws them 4x: 3)
    blend: float = 1.0  # the layer written: (1 - blend) trained + blend refit
    rows: str = "012"  # the outputs refitted (0 dx, 1 dy, 2 dpsi); the others keep the trained layer's rows
    draws: int = 8  # noisy action sets per sample
    ridge: float = 1e-3
    batch: int = 16
    jobs: int = 2
    seed: int = 0


PARTS = 2  # each dataset's parts (seeds dealt round-robin), whatever the number of jobs, so a rerun reuses them


def _part(args: tuple) -> dict:
    """One part of the samples: the checkpoint's own encoder, float32, the service's image path; `rollouts`: the
    checkpoint's own closed-loop episodes instead of the expert's."""
    ckpt, out, cfg, seeds, hc, rollouts = args
    torch.set_num_threads(1)
    encoder = load_checkpoint(ckpt, "cpu", torch.float32)[0].vae
    episode_fn = rollout_episodes(ckpt) if rollouts else None
    return build_dataset(out, encoder, cfg, seeds, samples_per_episode=hc.samples_per_episode, video_share=0.0,
                         perturbed_share=hc.perturbed_share, log_every=10, episode_fn=episode_fn)


def head_data(ckpt: str | Path, work: Path, hc: HeadFitConfig) -> LatentDataset:
    cfg = read_config(ckpt)["planner"]
    sets = [("expert", split_seeds("train", hc.episodes), False)]
    if hc.dagger_episodes:
        sets.append(("dagger", split_seeds("dagger", hc.dagger_episodes), True))
    parts, todo = [], []
    for name, seeds, rollouts in sets:
        for i in range(PARTS):
            part = work / name / f"part-{i}"
            parts.append(part)
            if not (part / "meta.json").exists():
                todo.append((str(ckpt), str(part), cfg, seeds[i::PARTS], hc, rollouts))
    pool_map(_part, todo, hc.jobs)
    return LatentDataset([str(p) for p in parts])


@torch.inference_mode()
def head_features(model, data: LatentDataset, hc: HeadFitConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(X (N * draws * A, D) float32: the head Linear's inputs, Y (same rows, 3): the flow targets eps - A_0,
    w (same rows,): each row's weight, 1 + brake_weight for a braking sample's)."""
    linear, seen = model.sv.action_head.head, []
    hook = linear.register_forward_hook(lambda mod, args, out: seen.append(args[0].float()))
    g = torch.Generator().manual_seed(hc.seed)
    xs, ys, ws = [], [], []
    try:
        for i in range(0, len(data), hc.batch):
            b = data.batch(torch.arange(i, min(i + hc.batch, len(data))))
            a0 = b["actions"]  # (B, A, 3)
            w = (1.0 + hc.brake_weight * braking(a0, model.cfg).float())[:, None].expand(-1, a0.shape[1])  # (B, A)
            cache = model.encode_prefix(b["state"], b["z_ref"])
            for _ in range(hc.draws):
                t = flow_times(len(a0), model.cfg.flow_shift, g)  # (B,)
                eps = torch.randn(a0.shape, generator=g)
                seen.clear()
                model.action_velocity(cache, (1 - t)[:, None, None] * a0 + t[:, None, None] * eps, t)
                xs.append(seen[0].reshape(-1, seen[0].shape[-1]))
                ys.append((eps - a0).reshape(-1, a0.shape[-1]))
                ws.append(w.reshape(-1))
    finally:
        hook.remove()
    return torch.cat(xs), torch.cat(ys), torch.cat(ws)


def fit_linear(x: torch.Tensor, y: torch.Tensor, ridge: float, w: torch.Tensor | None = None,
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted ridge regression of y (N, k) on [x, 1] (N, D + 1), row weights w (N,) (None: all 1), float64:
    (weight (k, D), bias (k,)) float32."""
    a = torch.cat([x, torch.ones(len(x), 1)], 1).double()
    wa = a if w is None else a * w.double()[:, None]
    gram = wa.T @ a
    gram += ridge * gram.diagonal().mean() * torch.eye(len(gram), dtype=gram.dtype)
    sol = torch.linalg.solve(gram, wa.T @ y.double())  # (D + 1, k)
    return sol[:-1].T.float().contiguous(), sol[-1].float().contiguous()


def flow_mse(x: torch.Tensor, y: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, w: torch.Tensor) -> float:
    """The row-weighted mean squared flow error of a Linear (weight, bias) on features x."""
    err = ((x @ weight.float().T + bias.float() - y) ** 2).mean(1)
    return float((err * w).sum() / w.sum())


def fit(ckpt: str | Path, out: str | Path, hc: HeadFitConfig = HeadFitConfig(), work: str | Path | None = None) -> Path:
    """The checkpoint `out` (must not exist): `ckpt` with the action head's last Linear refitted, every other
    tensor and branch as stored. `work` (default out + ".work") keeps the rendered data for a rerun."""
    ckpt, out = Path(ckpt), Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    data = head_data(ckpt, work, hc)
    model, _ = load_model(ckpt, "cpu", "float32")  # the exact model: bf16 weights widen without loss
    x, y, w = head_features(model, data, hc)
    old_w, old_b = (t.detach().float() for t in (model.sv.action_head.head.weight, model.sv.action_head.head.bias))
    weight, bias = fit_linear(x, y, hc.ridge, w)
    keep = torch.tensor([str(i) not in hc.rows for i in range(len(old_b))])  # (3,) rows left as trained
    weight, bias = torch.lerp(old_w, weight, hc.blend), torch.lerp(old_b, bias, hc.blend)
    weight[keep], bias[keep] = old_w[keep], old_b[keep]
    before, after = flow_mse(x, y, old_w, old_b, w), flow_mse(x, y, weight, bias, w)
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
    check_unchanged(ckpt, out, branches, changed=HEAD)
    (work / "fit.json").write_text(json.dumps(record, indent=2) + "\n")
    return out


def check_rest(source: str | Path, fitted: str | Path) -> None:
    """ValueError unless every tensor of `fitted` but the head's last Linear equals `source`'s, bitwise."""
    check_unchanged(source, fitted, tuple(read_config(source).get("branches") or ("action",)), changed=HEAD)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("ckpt", help="a trained checkpoint (every other tensor is kept as it is)")
    p.add_argument("out", help="the checkpoint to write (must not exist)")
    for field in dataclasses.fields(HeadFitConfig):
        p.add_argument("--" + field.name.replace("_", "-"), type=type(field.default), default=field.default,
                       help="default: %(default)s")
    p.add_argument("--work", default=None, help="rendered data, kept for a rerun (default: OUT.work)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    hc = HeadFitConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(HeadFitConfig)})
    print(f"wrote {fit(args.ckpt, args.out, hc, args.work)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
