"""The demo trainer: flow matching on the joint sequence [S, V_ref, A_t, V_fut_t] under the action-centered mask.

Training form (docs/design.md#training-form):
- x_t = (1 - t) x_0 + t eps for the normalized actions A_0 and the future latents Z_0^fut alike, one t per
  sample; targets v_a = eps_a - A_0 and v_z = eps_z - Z_0^fut; loss
  lambda_act mean||v_a_hat - v_a||^2 + lambda_vid mean||v_z_hat - v_z||^2;
- t sampling: u ~ U(0, 1), t = alpha u / (1 + (alpha - 1) u) with the sampler's shift alpha = cfg.flow_shift (5):
  the distribution of the sampler's own shifted schedule, which spends its steps near t = 1;
- prefix tokens S, V_ref at t = 0; A_t and V_fut_t at t; V_fut on the 3D RoPE grid after V_ref;
- the mask: S and V_ref see S + V_ref, A sees S + V_ref + A, V_fut sees everything.

The forward is the model's own joint training form, `SVWAM.training_velocity` (the real DiT blocks, with
gradients). It takes `draws` noisy action sets per sample: draw 0 is the joint sequence's A (the one V_fut attends
to); further draws are extra action queries against the same prefix, each seeing S + V_ref + its own actions only,
which under the mask is exactly the action part of another joint sequence with the same prefix. Prefix compute is
shared, so the action loss gets several noise/t draws for the price of one prefix. Video supervision runs on the
samples that carry future latents, every `video_every`-th step (the action loss of a step does not depend on V_fut,
by the mask).

AdamW, bf16 autocast on a CPU with native bf16, float32 elsewhere (fp32 master weights, the model's fp32 residual
stream), gradient clipping, a weight EMA that the checkpoints hold; the VAE (encoder fixed; see the evaluation
notes) is frozen. Periodic checkpoints in the project's format with both branches, `trained: true` and this
training config.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from planner_service.checkpoint import read_state_dict, save_checkpoint
from planner_service.config import PlannerConfig, preset
from planner_service.demo import autoencoder
from planner_service.demo.closed_loop import drive_episode
from planner_service.demo.data import HORIZON, LatentDataset, build_dataset, split_seeds
from planner_service.demo.runner import ModelRunner
from planner_service.demo.world import FRAME_DT
from planner_service.geometry import denormalize_actions, normalize_state
from planner_service.kernels.linear import onednn_bf16
from planner_service.model.seeded import seeded_model
from planner_service.model.sv_wam import SVWAM

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "demo"
    steps: int = 4000
    time_budget_s: float | None = None  # stop (and decay the learning rate) by wall clock as well
    batch: int = 8
    draws: int = 4  # noisy action sets per sample, sharing one prefix pass
    video_weight: float = 0.25  # lambda_vid (lambda_act = 1)
    video_every: int = 4  # a step with the video term every this many steps (0: never)
    video_batch: int = 2
    lr: float = 3e-4
    min_lr_ratio: float = 0.1
    warmup: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema: float = 0.999
    seed: int = 0  # model init (0: the embedded default's seed, so the VAE is the same fixed encoder)
    data_seed: int = 0
    checkpoint_every: int = 500
    threads: int | None = None
    autocast: bool = True
    init: str | None = None  # start from this checkpoint's weights (both branches) instead of the seeded init
    state_dropout: float = 0.0  # share of samples whose lateral-acceleration history reads zero (see below)
    t_shift: float | None = None  # the action draws' t distribution shift (None: the sampler's, cfg.flow_shift)
    vae: str | None = None  # a trained demo VAE (`autoencoder.save`): its weights and latent statistics, frozen
    brake_weight: float = 0.0  # braking samples (`braking`) are drawn 1 + this many times as often


def flow_times(n: int, shift: float, g: torch.Generator) -> Tensor:
    """(n,) flow times t = shift u / (1 + (shift - 1) u), u ~ U(0, 1): the sampler's schedule distribution."""
    u = torch.rand(n, generator=g)
    return shift * u / (1 + (shift - 1) * u)


def flow_loss(model: SVWAM, batch: dict, draws: int, g: torch.Generator, video_weight: float = 0.0,
              with_video: bool = False, t_shift: float | None = None) -> tuple[Tensor, dict]:
    """The section-8 loss on one batch (normalized states/actions, latents); returns (loss, parts). t_shift:
    the t distribution's shift (None: the sampler's); a larger one puts more of the draws near t = 1, where the
    velocity target is all conditional mean (v = eps - A_0 with eps = A_t)."""
    a0 = batch["actions"]  # (B, A, 3)
    b = a0.shape[0]
    shift = model.cfg.flow_shift if t_shift is None else t_shift
    t = flow_times(b * draws, shift, g).view(b, draws)
    eps = torch.randn(b, draws, *a0.shape[1:], generator=g)
    a_t = (1 - t)[..., None, None] * a0[:, None] + t[..., None, None] * eps
    z_t = eps_z = None
    if with_video:
        z0 = batch["z_fut"]
        eps_z = torch.randn(z0.shape, generator=g)
        tz = t[:, 0].view(b, 1, 1, 1, 1)
        z_t = (1 - tz) * z0 + tz * eps_z
    v_a, v_z = model.training_velocity(batch["state"], batch["z_ref"], a_t, t, z_t)
    loss_a = F.mse_loss(v_a.float(), eps - a0[:, None])
    parts = {"action": float(loss_a.detach())}
    loss = loss_a
    if with_video:
        loss_z = F.mse_loss(v_z.float(), eps_z - batch["z_fut"])
        loss = loss + video_weight * loss_z
        parts["video"] = float(loss_z.detach())
    return loss, parts


AY = 7  # the ego state's lateral acceleration column: [c_left, c_straight, c_right, c_unknown, vx, vy, ax, ay]


def drop_lateral_state(state: Tensor, cfg: PlannerConfig, share: float, g: torch.Generator) -> Tensor:
    """state (B, history, 8) normalized with a `share` of its samples' lateral acceleration ay (v^2 kappa, the
    path curvature the car is on) set to the normalized value of zero, in every history tick. Past-motion
    dropout as in ChauffeurNet: the current curvature alone predicts most of a lane-keeping plan, so a model
    that always sees it copies it and never learns to read the road (measured on this world: with every camera
    blanked the plan did not change); on the dropped samples only the cameras tell where the lane goes. (811
    steps of it did not yet make the demo preset read its cameras:
    benchmarks/results/experiments/demo-image-use-cpu-amx-demo-bfloat16.md.)"""
    drop = torch.rand(state.shape[0], generator=g) < share
    if not drop.any():
        return state
    zero = normalize_state(torch.zeros(1, cfg.state_dim), cfg)[0, AY]
    state = state.clone()
    state[drop, :, AY] = zero
    return state


BRAKE_DROP = 1.5  # m/s: a sample "brakes" when the expert's speed falls by more than this within the horizon


def braking(actions: Tensor, cfg: PlannerConfig) -> Tensor:
    """(N,) bool: samples whose expert future (normalized actions (N, A, 3)) slows by more than BRAKE_DROP from its
    first step's speed (per-step forward distance over action_dt) to its slowest step: behind a slower leader or
    before a curve, the states the closed loop's collisions come from."""
    v = denormalize_actions(actions.float(), cfg)[..., 0] / cfg.action_dt  # (N, A) m/s
    return v[:, 0] - v.min(dim=1).values > BRAKE_DROP


def epoch_order(data, cfg: PlannerConfig, brake_weight: float, g: torch.Generator) -> Tensor:
    """One epoch's sample indices (len(data),): a permutation, or with `brake_weight` > 0 a draw with replacement
    in which each braking sample is 1 + brake_weight times as likely as any other."""
    if brake_weight <= 0:
        return torch.randperm(len(data), generator=g)
    w = 1.0 + brake_weight * braking(data.actions, cfg).double()
    return torch.multinomial(w, len(data), replacement=True, generator=g)


def demo_config(tc: TrainConfig) -> PlannerConfig:
    """The run's config: the preset's, with the trained VAE's latent statistics when `tc.vae` names one."""
    cfg = preset(tc.preset)
    return autoencoder.load(tc.vae, cfg)[0] if tc.vae else cfg


def training_model(tc: TrainConfig, cfg: PlannerConfig) -> SVWAM:
    """The trainer's model: both branches, float32, trainable, the seeded init of `tc.seed` (`seeded_model`) with
    the trained demo VAE's weights where `tc.vae` names one; the VAE frozen."""
    model = seeded_model(cfg, tc.seed, inference=False)
    if tc.vae:
        model.vae.load_state_dict(autoencoder.load(tc.vae, cfg)[1])
    model.vae.requires_grad_(False)
    return model


def load_weights(model: SVWAM, ckpt: str | Path):
    """Every tensor of a checkpoint (both branches, verified) into the training model in float32, strictly;
    returns its CheckpointInfo."""
    sd, info = read_state_dict(ckpt, ("action", "video"), "cpu", dtype=torch.float32)
    model.load_state_dict({k: v.clone() for k, v in sd.items()})  # owned copies, not views of the mapped file
    return info


def make_optimizer(model: SVWAM, tc: TrainConfig) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        if n.startswith("vae."):
            continue
        (decay if p.ndim >= 2 else no_decay).append(p)
    return torch.optim.AdamW([{"params": decay, "weight_decay": tc.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=tc.lr, betas=(0.9, 0.99))


def lr_at(tc: TrainConfig, progress: float, step: int) -> float:
    """Linear warm-up, then cosine from lr to min_lr_ratio * lr over the run's progress (steps or time)."""
    warm = min(1.0, (step + 1) / max(tc.warmup, 1))
    cos = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return tc.lr * warm * (tc.min_lr_ratio + (1 - tc.min_lr_ratio) * cos)


def save(model: SVWAM, ema: dict[str, Tensor] | None, cfg: PlannerConfig, out: Path, tc: TrainConfig,
         step: int, extra: dict) -> Path:
    """A checkpoint of the EMA weights (or the live ones), both branches, trained: true, the training config."""
    sd = model.state_dict()
    if ema is not None:
        sd = {k: ema.get(k, v) for k, v in sd.items()}
    path = out / f"step-{step:06d}"
    training = {**dataclasses.asdict(tc), **extra, "step": step, "ema_weights": ema is not None,
                "form": "flow matching x_t = (1 - t) x_0 + t eps, targets eps - x_0, prefix at t = 0, "
                        "action-centered mask; t = a u / (1 + (a - 1) u), u ~ U(0, 1)"}
    save_checkpoint(sd, cfg, path, ("action", "video"), trained=True, name=f"sv-wam-{cfg.name}-demo-world",
                    version=str(step), training=training)
    latest = out / "latest"
    latest.unlink(missing_ok=True)
    latest.symlink_to(path.name)
    return path


def train(tc: TrainConfig, data_dirs, out: str | Path, progress_bar: bool = True) -> Path:
    """Train on the latent dataset in `data_dirs`; periodic checkpoints under out/step-N; returns the last."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if tc.threads:
        torch.set_num_threads(tc.threads)
    if tc.autocast and not onednn_bf16():
        # No native bf16 on this CPU (AVX2 only): a 512x512 bf16 matmul runs at 1.3 GFLOP/s there, float32 at 144.
        log.warning("this CPU has no native bfloat16 kernels: training in float32 (no autocast)")
        tc = dataclasses.replace(tc, autocast=False)
    cfg = demo_config(tc)
    data = LatentDataset(data_dirs)
    log.info("dataset: %d samples, %d with future latents", len(data), len(data.fut_index))
    torch.manual_seed(tc.seed)
    model = training_model(tc, cfg).train()
    if tc.init:
        load_weights(model, tc.init)
        log.info("weights from %s", tc.init)
    opt = make_optimizer(model, tc)
    params = dict((n, p) for n, p in model.named_parameters() if not n.startswith("vae."))
    ema = {n: p.detach().clone() for n, p in params.items()} if tc.ema > 0 else None
    g = torch.Generator().manual_seed(tc.data_seed)
    perm, pos = epoch_order(data, cfg, tc.brake_weight, g), 0
    vperm, vpos = (torch.randperm(len(data.fut_index), generator=g), 0) if len(data.fut_index) else (None, 0)
    t0 = time.time()
    history = []
    run = {"dataset_samples": len(data), "dataset_video_samples": int(len(data.fut_index)),
           "data": [str(d) for d in ([data_dirs] if isinstance(data_dirs, (str, Path)) else data_dirs)]}
    (out / "train_config.json").write_text(json.dumps({**dataclasses.asdict(tc), **run}, indent=2) + "\n")
    last = None
    step = 0
    ema_a = None
    for step in range(tc.steps):
        elapsed = time.time() - t0
        if tc.time_budget_s is not None and elapsed > tc.time_budget_s:
            break
        progress = max(step / tc.steps, elapsed / tc.time_budget_s if tc.time_budget_s else 0.0)
        lr = lr_at(tc, progress, step)
        for group in opt.param_groups:
            group["lr"] = lr
        if pos + tc.batch > len(data):
            perm, pos = epoch_order(data, cfg, tc.brake_weight, g), 0
        batch = data.batch(perm[pos:pos + tc.batch])
        pos += tc.batch
        if tc.state_dropout > 0:
            batch["state"] = drop_lateral_state(batch["state"], cfg, tc.state_dropout, g)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.autocast):
            loss, parts = flow_loss(model, batch, tc.draws, g, t_shift=tc.t_shift)
        loss.backward()
        if vperm is not None and tc.video_every and step % tc.video_every == 0 and tc.video_weight > 0:
            if vpos + tc.video_batch > len(vperm):
                vperm, vpos = torch.randperm(len(data.fut_index), generator=g), 0
            vb = data.video_batch(vperm[vpos:vpos + tc.video_batch])
            vpos += tc.video_batch
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.autocast):
                vloss, vparts = flow_loss(model, vb, 1, g, tc.video_weight, with_video=True)
            vloss.backward()
            parts["video"] = vparts["video"]
        gnorm = float(torch.nn.utils.clip_grad_norm_(list(params.values()), tc.grad_clip))
        opt.step()
        opt.zero_grad(set_to_none=True)
        if ema is not None:
            decay = min(tc.ema, (1 + step) / (10 + step))
            with torch.no_grad():
                for n, p in params.items():
                    ema[n].lerp_(p.detach(), 1 - decay)
        ema_a = parts["action"] if ema_a is None else 0.98 * ema_a + 0.02 * parts["action"]
        rec = {"step": step, "t_s": round(time.time() - t0, 1), "lr": lr, "loss_action": parts["action"],
               "loss_action_smooth": ema_a, "grad_norm": gnorm}
        if "video" in parts:
            rec["loss_video"] = parts["video"]
        history.append(rec)
        if progress_bar and (step % 10 == 0):
            sys.stderr.write(f"\rstep {step}/{tc.steps} {rec['t_s']:.0f}s loss {ema_a:.4f} "
                             f"(video {parts.get('video', float('nan')):.4f}) lr {lr:.2e}   ")
            sys.stderr.flush()
        if step % 50 == 0:
            log.info(json.dumps(rec))
        if tc.checkpoint_every and step > 0 and step % tc.checkpoint_every == 0:
            last = save(model, ema, cfg, out, tc, step, {**run, "seconds": round(time.time() - t0, 1)})
            _write_history(out, history)
    steps_done = len(history)  # optimizer steps taken (the loop may stop on the time budget)
    last = save(model, ema, cfg, out, tc, steps_done, {**run, "seconds": round(time.time() - t0, 1)})
    _write_history(out, history)
    if progress_bar:
        sys.stderr.write("\n")
    log.info("trained %d steps in %.0f s -> %s", steps_done, time.time() - t0, last)
    return last


def _write_history(out: Path, history: list[dict]) -> None:
    with open(out / "history.jsonl", "w") as f:
        for rec in history:
            f.write(json.dumps(rec) + "\n")


def rollout_episodes(ckpt: str | Path, seconds: float = 20.0, stride: int = 2, records: list | None = None,
                     image_path: str = "service"):
    """episode_fn for `data.build_dataset`: the closed-loop episode of `ckpt`'s planner on a seed (the eval's
    loop, `closed_loop.drive_episode`), every `stride`-th tick a sample labelled with the clean expert's future
    from the state the plans drove into. Each episode's record (failure, ticks) goes to `records`."""
    runner = ModelRunner(ckpt)
    ticks = round(seconds / FRAME_DT)

    def episode_fn(seed: int):
        record, ep, mosaics = drive_episode("model", seed, runner.cfg, ticks, runner, horizon=HORIZON,
                                            image_path=image_path)
        if records is not None:
            records.append(record)
        return ep, mosaics, list(range(runner.cfg.history - 1, len(ep.frames), stride)), False

    return episode_fn


def _dataset_part(args: tuple) -> dict:
    """One worker's share of the data (one thread): build_dataset over its seeds; with `policy` (a checkpoint)
    the episodes are that planner's closed-loop rollouts (a DAgger round), their records in rollouts.json."""
    out, tc, seeds, kwargs = args
    torch.set_num_threads(1)
    cfg = demo_config(tc)
    kwargs = dict(kwargs)
    policy, records = kwargs.pop("policy", None), []
    if policy:
        kwargs["episode_fn"] = rollout_episodes(policy, records=records, image_path=kwargs.get("image_path", "service"))
    meta = build_dataset(out, autoencoder.encoder_model(cfg, tc.seed, tc.vae).vae, cfg, seeds, **kwargs)
    if policy:
        (Path(out) / "rollouts.json").write_text(json.dumps({"policy": str(policy), "episodes": records}) + "\n")
    return meta


def make_data(out: str | Path, tc: TrainConfig, seeds: list[int], jobs: int = 1, **kwargs) -> list[str]:
    """The latent dataset for `seeds` under out/part-i (i < jobs; one process each, seeds dealt round-robin),
    encoded by the run's frozen VAE (`tc.seed`'s seeded one, or `tc.vae`), unless already made; returns the part
    folders. `policy=CKPT` records that planner's closed-loop rollouts instead of the expert's episodes."""
    out = Path(out)
    parts = [out / f"part-{i}" for i in range(max(1, jobs))]
    todo = [(str(p), tc, seeds[i::len(parts)], kwargs) for i, p in enumerate(parts)
            if not (p / "meta.json").exists()]
    if len(todo) == 1:
        _dataset_part(todo[0])
    elif todo:
        with multiprocessing.get_context("spawn").Pool(len(todo)) as pool:
            pool.map(_dataset_part, todo)
    return [str(p) for p in parts]


def run(out: str | Path, tc: TrainConfig, data: list[str] | None = None, episodes: int = 200,
        samples_per_episode: int = 12, video_share: float = 0.125, perturbed_share: float = 0.0, jobs: int = 1,
        progress_bar: bool = True, vae_minutes: float = 0.0, vae_steps: int | None = None, vae_episodes: int = 60,
        dagger: str | None = None, dagger_episodes: int = 0, dagger_skip: int = 0, leader_episodes: int = 0,
        image_path: str = "service") -> Path:
    """`planner-service train-demo`: with `vae_minutes` > 0 (and no `tc.vae`), first train the demo VAE as an
    autoencoder into out/vae.pt (`autoencoder.make`, on `vae_episodes` rendered episodes); make the latent dataset under out/data (training seeds,
    `jobs` processes) unless `data` names prepared ones; with `dagger` (a checkpoint), add a DAgger round's data
    under out/dagger: that planner's closed-loop rollouts on `dagger_episodes` seeds of their own (after the first
    `dagger_skip`, so a later round can drive new roads), labelled by the expert; with `leader_episodes`, add that
    many of the expert's following scenes (a slower vehicle ahead in its lane, `World(slow_leader=True)`) under
    out/follow; every mosaic by `image_path` (`cameras.Mosaics`); then train; returns the last checkpoint."""
    out = Path(out)
    if vae_minutes > 0 and not tc.vae:
        path = autoencoder.make(out / "vae.pt", preset(tc.preset), vae_minutes, episodes=vae_episodes, seed=tc.seed,
                                 max_steps=vae_steps, image_path=image_path)
        tc = dataclasses.replace(tc, vae=str(path))
    if not data:
        data = make_data(out / "data", tc, split_seeds("train", episodes), jobs,
                         samples_per_episode=samples_per_episode, video_share=video_share,
                         perturbed_share=perturbed_share, image_path=image_path)
    if dagger and dagger_episodes > 0:
        data = [*data, *make_data(out / "dagger", tc, split_seeds("dagger", dagger_episodes, dagger_skip), jobs,
                                  video_share=video_share, policy=dagger, image_path=image_path)]
    if leader_episodes > 0:
        data = [*data, *make_data(out / "follow", tc, split_seeds("follow", leader_episodes), jobs,
                                  samples_per_episode=samples_per_episode, video_share=video_share, slow_leader=True,
                                  image_path=image_path)]
    return train(tc, data, out, progress_bar=progress_bar)
