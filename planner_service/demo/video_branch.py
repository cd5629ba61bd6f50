"""A deploy checkpoint's video branch, fitted with its action model frozen: a two-branch checkpoint whose action
branch is bitwise the given one, so `imagine` can show the future while every plan stays the one evaluated.

Why this form: the video branch is Wan's video head (`dit.head.*`) and the VAE decoder (`vae.conv2.*`,
`vae.decoder.*`) (docs/design.md#checkpoint-format), and no action token reads either (the action-centered mask:
actions see S + V_ref + A only). Fitting them with every other weight frozen therefore cannot move a plan, while
joint training of both branches costs the whole demo recipe (`weights/make_demo.sh`) again.
What it is not: the paper's joint training. The DiT's blocks were trained for the action tokens only; here the
head learns to read the future-video tokens' features off those frozen blocks, so its imagined views are a floor
for what joint training gives (measured: benchmarks/experiments/imagine_quality.py).

1. decoder: the autoencoder's L1 reconstruction of 5-frame clips (`autoencoder.train(decoder_only=True)`), from
   the seeded decoder, the served encoder frozen;
2. head: the flow-matching video term of the trainer's loss (`train.flow_loss`) on samples whose future latents
   the served encoder made, through the service's image path, from the seeded head, every other weight frozen.
The video loss on validation scenes before and after goes to config.json's `training.video_branch`.

    planner-service fit-video-branch weights/demo OUT [--decoder-minutes 15 --head-minutes 10 --jobs 2]
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import time
from pathlib import Path

import torch

from planner_service.checkpoint import load_checkpoint, read_config, read_state_dict, save_checkpoint
from planner_service.checkpoint.format import is_video_key
from planner_service.config import PlannerConfig
from planner_service.demo import autoencoder
from planner_service.demo.data import LatentDataset, build_dataset, split_seeds
from planner_service.demo.train import flow_loss
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import SVWAM

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class FitConfig:
    decoder_minutes: float = 15.0
    decoder_episodes: int = 30
    decoder_ticks: tuple[int, ...] = tuple(range(3, 40, 3))  # each episode's clips: the autoencoder's ticks
    head_minutes: float = 10.0
    head_episodes: int = 40  # training episodes whose samples all carry future latents
    samples_per_episode: int = 6
    validation_episodes: int = 8
    batch: int = 8
    lr: float = 1e-3
    jobs: int = 2
    seed: int = 0


def _histories(args: tuple) -> list[dict]:
    cfg, seeds, ticks = args
    torch.set_num_threads(1)
    return autoencoder.mosaic_histories(cfg, seeds, list(ticks), "service")


def _video_part(args: tuple) -> dict:
    """One worker's samples with future latents: the served encoder (float32, as this CPU serves it)."""
    ckpt, out, cfg, seeds, per_episode = args
    torch.set_num_threads(1)
    encoder = load_checkpoint(ckpt, "cpu", torch.float32)[0].vae
    return build_dataset(out, encoder, cfg, seeds, samples_per_episode=per_episode, video_share=1.0, log_every=5)


def pool_map(fn, work: list, jobs: int) -> list:
    if jobs <= 1 or len(work) <= 1:
        return [fn(w) for w in work]
    with multiprocessing.get_context("spawn").Pool(min(jobs, len(work))) as pool:
        return pool.map(fn, work)


def video_data(ckpt: str | Path, out: Path, cfg: PlannerConfig, seeds: list[int], fc: FitConfig) -> LatentDataset:
    parts = [out / f"part-{i}" for i in range(max(1, fc.jobs))]
    todo = [(str(ckpt), str(p), cfg, seeds[i::len(parts)], fc.samples_per_episode) for i, p in enumerate(parts)
            if not (p / "meta.json").exists()]
    pool_map(_video_part, todo, fc.jobs)
    return LatentDataset([str(p) for p in parts])


def two_branch_model(ckpt: str | Path, seed: int) -> tuple[SVWAM, dict, PlannerConfig]:
    """float32 training model: the checkpoint's action branch (widened exactly from its stored dtype), the seeded
    video branch of `seed`; every weight frozen. Returns it, the action tensors as read, the config."""
    action, info = read_state_dict(ckpt, ("action",), "cpu", dtype=torch.float32)
    model = seeded_model(info.config, seed, branches=("action", "video"), inference=False)
    missing = model.load_state_dict({k: v.clone() for k, v in action.items()}, strict=False).missing_keys
    if any(not is_video_key(k) for k in missing):
        raise ValueError(f"{ckpt} lacks action-branch tensors: {[k for k in missing if not is_video_key(k)][:3]}")
    return model.requires_grad_(False), action, info.config


@torch.no_grad()
def video_loss(model: SVWAM, data: LatentDataset, seed: int = 1, batch: int = 8) -> float:
    """Mean flow-matching video loss over every sample with future latents (fixed noise and t)."""
    g, total, n = torch.Generator().manual_seed(seed), 0.0, len(data.fut_index)
    for i in range(0, n, batch):
        idx = torch.arange(i, min(i + batch, n))
        _, parts = flow_loss(model, data.video_batch(idx), 1, g, 1.0, with_video=True)
        total += parts["video"] * len(idx)
    return total / n


def fit_head(model: SVWAM, data: LatentDataset, fc: FitConfig) -> list[dict]:
    """Adam on `dit.head` alone for fc.head_minutes (cosine to a tenth of fc.lr); returns the loss history."""
    head = list(model.dit.head.parameters())
    for p in head:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head, lr=fc.lr, weight_decay=0.0)
    g = torch.Generator().manual_seed(fc.seed)
    budget, t0, step, history = fc.head_minutes * 60, time.time(), 0, []
    model.train()
    while (elapsed := time.time() - t0) < budget:
        for group in opt.param_groups:
            group["lr"] = fc.lr * (0.1 + 0.45 * (1 + torch.cos(torch.tensor(elapsed / budget * torch.pi)).item()))
        idx = torch.randint(len(data.fut_index), (fc.batch,), generator=g)
        loss, parts = flow_loss(model, data.video_batch(idx), 1, g, 1.0, with_video=True)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head, 1.0)
        opt.step()
        step += 1
        if step % 20 == 0 or step == 1:
            history.append({"step": step, "video": round(parts["video"], 4), "seconds": round(elapsed, 1)})
            log.info("head step %d, video loss %.4f, %.0f s", step, parts["video"], elapsed)
    model.requires_grad_(False).eval()
    return history


def fit(ckpt: str | Path, out: str | Path, fc: FitConfig = FitConfig(), work: str | Path | None = None) -> Path:
    """The two-branch checkpoint `out` (must not exist): `ckpt`'s action branch and a fitted video branch. `work`
    (default out + ".work") keeps the trained decoder and the rendered data, so a rerun skips what was made."""
    ckpt, out = Path(ckpt), Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(fc.seed)
    model, action, cfg = two_branch_model(ckpt, fc.seed)
    t0 = time.time()
    decoder = work / "decoder.pt"
    if decoder.exists():
        blob = torch.load(decoder, weights_only=True)
        model.vae.load_state_dict(blob["state_dict"])
        vae_history = blob["history"]
    else:
        seeds = split_seeds("train", fc.decoder_episodes)
        work_items = [(cfg, seeds[i::fc.jobs], fc.decoder_ticks) for i in range(fc.jobs)]
        clips = [h for part in pool_map(_histories, work_items, fc.jobs) for h in part]
        log.info("decoder data: %d clips, %.0f s", len(clips), time.time() - t0)
        _, vae_history = autoencoder.train(cfg, clips, fc.decoder_minutes, seed=fc.seed, vae=model.vae,
                                           decoder_only=True)  # in place
        autoencoder.save(model.vae, list(cfg.vae.latents_mean), list(cfg.vae.latents_std), decoder, vae_history)
    model.requires_grad_(False)
    train_data = video_data(ckpt, work / "train", cfg, split_seeds("train", fc.head_episodes), fc)
    val_data = video_data(ckpt, work / "validation", cfg, split_seeds("validation", fc.validation_episodes), fc)
    before = video_loss(model, val_data)
    head_history = fit_head(model, train_data, fc)
    after = video_loss(model, val_data)
    log.info("validation video loss %.4f -> %.4f", before, after)
    raw = read_config(ckpt)
    record = {**dataclasses.asdict(fc), "from": {"path": str(ckpt), "name": raw.get("name"),
                                                  "version": raw.get("version")},
              "frozen": "every action-branch weight (bitwise the source's); only dit.head, vae.conv2, vae.decoder "
                        "learned", "train_samples": len(train_data.fut_index),
              "validation_samples": len(val_data.fut_index), "validation_video_loss_seeded_head": round(before, 4),
              "validation_video_loss": round(after, 4), "decoder_l1_last": vae_history[-1]["l1"] if vae_history else None,
              "head_steps": head_history[-1]["step"] if head_history else 0, "seconds": round(time.time() - t0)}
    training = {**(raw.get("training") or {}), "video_branch": record}
    sd = {k: (action[k] if k in action else v) for k, v in model.state_dict().items()}
    save_checkpoint(sd, cfg, out, ("action", "video"), trained=bool(raw.get("trained")), dtype=cfg.dtype, name=raw.get("name"),
                    version=f"{raw.get('version', '1')}+video", training=training)
    check_action_branch(ckpt, out)
    (work / "fit.json").write_text(json.dumps({**record, "decoder_history": vae_history,
                                               "head_history": head_history}, indent=2) + "\n")
    return out


def check_action_branch(source: str | Path, fitted: str | Path, verify: bool = True) -> None:
    """ValueError unless every action-branch tensor of `fitted` equals `source`'s, bitwise, in its stored dtype."""
    check_unchanged(source, fitted, ("action",), verify=verify)


def check_unchanged(source: str | Path, fitted: str | Path, branches: tuple[str, ...], changed: tuple[str, ...] = (),
                    verify: bool = True) -> None:
    """ValueError unless `fitted` holds the same `branches` keys as `source` and every tensor but those named in
    `changed` equals `source`'s, bitwise, in its stored dtype."""
    a, _ = read_state_dict(source, branches, "cpu")
    b, _ = read_state_dict(fitted, branches, "cpu", verify=verify)
    diff = [k for k in a if k not in changed
            and (k not in b or a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k]))]
    if diff or set(b) != set(a):
        beyond = f" beyond {', '.join(changed)}" if changed else ""
        raise ValueError(f"{fitted}'s {' and '.join(branches)} branch differs from {source}'s{beyond}: {diff[:3]}")
