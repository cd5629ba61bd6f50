"""The demo world's commands: `train-demo`, `fit-video-branch`, `eval-demo` and `drive` (their flags and handlers).

`planner_service.cli` registers them through `add_demo_commands`; the demo modules are imported only when one of
these commands runs, so the service's own commands never load the demo world.
"""

from __future__ import annotations

import argparse
import logging

from planner_service.config import PRESETS
from planner_service.demo import IMAGE_PATHS

PRESET_NAMES = list(PRESETS)


def at_least_one(text: str) -> int:
    """An argparse type: an int >= 1 (the evaluation's closed loop needs an episode to score)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _train_demo(args: argparse.Namespace) -> int:
    from planner_service.demo.train import TrainConfig, run

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    tc = TrainConfig(preset=args.preset, steps=args.steps, time_budget_s=args.time_budget_s, batch=args.batch,
                     draws=args.draws, video_weight=args.video_weight, video_every=args.video_every, lr=args.lr,
                     seed=args.seed, data_seed=args.seed, checkpoint_every=args.checkpoint_every,
                     threads=args.threads, warmup=min(100, max(1, args.steps // 10)), init=args.init,
                     state_dropout=args.state_dropout, t_shift=args.t_shift, vae=args.vae,
                     brake_weight=args.brake_weight)
    last = run(args.out, tc, data=args.data, episodes=args.episodes, samples_per_episode=args.samples_per_episode,
               video_share=args.video_share, perturbed_share=args.perturbed_share, jobs=args.jobs,
               progress_bar=not args.no_progress, vae_minutes=args.vae_minutes, vae_steps=args.vae_steps,
               vae_episodes=args.vae_episodes,
               dagger=args.dagger, dagger_episodes=args.dagger_episodes, dagger_skip=args.dagger_skip,
               leader_episodes=args.leader_episodes, image_path=args.image_path)
    print(f"wrote {last}")
    return 0


def _fit_video_branch(args: argparse.Namespace) -> int:
    from planner_service.demo.video_branch import FitConfig, fit

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    fc = FitConfig(decoder_minutes=args.decoder_minutes, decoder_episodes=args.decoder_episodes,
                   head_minutes=args.head_minutes, head_episodes=args.head_episodes, jobs=args.jobs, seed=args.seed)
    print(f"wrote {fit(args.ckpt, args.out, fc, args.work)}")
    return 0


def _eval_demo(args: argparse.Namespace) -> int:
    from planner_service.demo.evaluate import main as eval_main

    return eval_main(args)


def _drive(args: argparse.Namespace) -> int:
    from planner_service.demo.drive import main as drive_main

    return drive_main(args)


def add_demo_commands(command) -> None:
    """Adds the demo's commands through `command(name, help, handler) -> ArgumentParser` (the CLI's own)."""
    p = command("train-demo", "train a planner in the demo world (flow matching, joint masked form)", _train_demo)
    p.add_argument("out", metavar="OUT", help="run folder: data/, step-N checkpoints, history.jsonl")
    p.add_argument("--preset", choices=PRESET_NAMES, default="demo", help="planner config")
    p.add_argument("--steps", type=int, default=4000, help="optimizer steps")
    p.add_argument("--time-budget-s", type=float, default=None,
                   help="also stop (and decay the lr) by wall clock (default: no limit)")
    p.add_argument("--batch", type=int, default=8, help="samples per step")
    p.add_argument("--draws", type=int, default=4, help="noisy action draws per sample sharing one prefix pass")
    p.add_argument("--video-weight", type=float, default=0.25, help="lambda_vid of the future-video loss")
    p.add_argument("--video-every", type=int, default=4, help="a video-loss step every N steps (0: never)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate (AdamW; warm-up, then cosine to 0.1 x)")
    p.add_argument("--seed", type=int, default=0, help="model init (0 = the embedded default's encoder) and data")
    p.add_argument("--data", nargs="*", default=None, help="prepared latent dataset folders (default: make OUT/data)")
    p.add_argument("--episodes", type=int, default=200, help="training episodes to render when making the data")
    p.add_argument("--samples-per-episode", type=int, default=12, help="samples drawn from each rendered episode")
    p.add_argument("--video-share", type=float, default=0.125, help="share of samples with future latents")
    p.add_argument("--perturbed-share", type=float, default=0.0,
                   help="share of episodes recorded with the disturbed expert (off-centre states, clean labels)")
    p.add_argument("--jobs", type=int, default=1, help="processes rendering and encoding the data (1 thread each)")
    p.add_argument("--checkpoint-every", type=int, default=500, help="write a step-N checkpoint every N steps")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own choice)")
    p.add_argument("--state-dropout", type=float, default=0.0,
                   help="share of samples trained without the lateral-acceleration history (past-motion dropout)")
    p.add_argument("--brake-weight", type=float, default=0.0,
                   help="draw samples whose expert slows by > 1.5 m/s (1 + this) times as often (0: uniform)")
    p.add_argument("--t-shift", type=float, default=None,
                   help="shift of the training t distribution t = a u / (1 + (a - 1) u) (default: the sampler's)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="continue from this checkpoint's weights, both branches (default: the seeded init)")
    p.add_argument("--vae-minutes", type=float, default=0.0,
                   help="first train the demo VAE as an autoencoder this long into OUT/vae.pt (0: the seeded encoder)")
    p.add_argument("--vae-steps", type=int, default=None,
                   help="stop the VAE training after this many steps (default: by --vae-minutes only)")
    p.add_argument("--vae-episodes", type=int, default=60,
                   help="training episodes rendered for the VAE (default: %(default)s)")
    p.add_argument("--vae", default=None, metavar="FILE",
                   help="a trained demo VAE (OUT/vae.pt of a run) to train on (default: the seeded encoder)")
    p.add_argument("--dagger", default=None, metavar="CKPT", help="a DAgger round: add this planner's closed-loop "
                   "rollouts, labelled by the expert, to the data (default: no DAgger round)")
    p.add_argument("--dagger-episodes", type=int, default=100, help="rollout episodes of the DAgger round")
    p.add_argument("--dagger-skip", type=int, default=0, metavar="N",
                   help="start after the first N DAgger seeds (the roads earlier rounds drove)")
    p.add_argument("--leader-episodes", type=int, default=0,
                   help="add this many following scenes of the expert (a slower vehicle ahead in its lane) to the data")
    p.add_argument("--image-path", choices=IMAGE_PATHS, default="service",
                   help="how the data's mosaics are made: service (the rig's 1920x1080 JPEGs through the service's "
                   "decode, resize and crop, what a client's request gives the model) or direct (rendered at the "
                   "view size, about 4.5x cheaper; default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = command("fit-video-branch", "a deploy checkpoint's video branch (VAE decoder, video head) fitted with its "
                "action model frozen: a two-branch checkpoint whose plans are bitwise the source's", _fit_video_branch)
    p.add_argument("ckpt", metavar="CKPT", help="a trained checkpoint (its action branch is kept as it is)")
    p.add_argument("out", metavar="OUT", help="the two-branch checkpoint to write (must not exist)")
    p.add_argument("--decoder-minutes", type=float, default=15.0, help="VAE decoder training (default: %(default)s)")
    p.add_argument("--decoder-episodes", type=int, default=30, help="episodes rendered for the decoder's clips "
                   "(default: %(default)s)")
    p.add_argument("--head-minutes", type=float, default=10.0, help="video head training (default: %(default)s)")
    p.add_argument("--head-episodes", type=int, default=40, help="training episodes whose samples carry future "
                   "latents (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=2, help="processes rendering the data (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="the seeded video branch it starts from, and the data order")
    p.add_argument("--work", default=None, metavar="DIR", help="rendered data, kept for a rerun (default: OUT.work)")

    p = command("eval-demo", "open- and closed-loop evaluation of a checkpoint in the demo world", _eval_demo)
    p.add_argument("ckpt", metavar="CKPT", help="checkpoint dir")
    p.add_argument("--scenes", type=int, default=300, help="held-out open-loop scenes")
    p.add_argument("--episodes", type=at_least_one, default=50, help="closed-loop episodes (at least 1)")
    p.add_argument("--episode-skip", type=int, default=0, metavar="N",
                   help="start the closed loop N seeds into the split's range, e.g. past the episodes an earlier "
                        "default was chosen on (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=20.0, help="closed-loop episode length")
    p.add_argument("--joint-scenes", type=int, default=8, help="scenes for the joint-vs-cached comparison")
    p.add_argument("--steps", type=int, nargs="*", default=[1, 2, 4, 10], help="Euler steps of the ablation")
    p.add_argument("--batch", type=int, default=8, help="open-loop scenes planned as one batch")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own choice)")
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes for the model's closed-loop episodes (1 thread each)")
    p.add_argument("--time-limit-s", type=float, default=None, help="start no closed-loop model episode after this "
                   "many seconds; the report counts them (default: no limit)")
    p.add_argument("--probe-data", nargs="*", default=None,
                   help="latent dataset folders for the encoder probe (default: no probe)")
    p.add_argument("--split", choices=("validation", "test"), default="validation",
                   help="the seeds: validation for every model choice, test once per shipped default (the report "
                   "names it; default: %(default)s)")
    p.add_argument("--image-path", choices=IMAGE_PATHS, default="service",
                   help="service: the rig's 1920x1080 JPEGs through the service's decode, resize and crop; direct: "
                   "rendered at the view size, as checkpoints before the service path were trained (default: "
                   "%(default)s)")
    p.add_argument("--state-only-steps", type=int, default=3000,
                   help="training steps of the learned state-only baseline (0: left out; default: %(default)s)")
    p.add_argument("--out", default=None, metavar="NAME", help="also write the report to NAME.json and NAME.md, e.g. "
                   "benchmarks/results/demo-eval-cpu-amx-demo-bfloat16 (default: print the summary line only)")

    p = command("drive", "drive the demo world through a running service; write a GIF, a PNG and a JSON per "
                "episode (a refused or late tick: the ego follows its last plan and the episode goes on)", _drive)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service's base URL (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=1, help="episodes to drive, one world seed each "
                   "(default: %(default)s)")
    p.add_argument("--seconds", type=float, default=20.0, help="episode length after the history ticks "
                   "(default: %(default)s)")
    p.add_argument("--seed", type=int, default=3_000_000, help="first episode's world seed (default: %(default)s, "
                   "a seed no split of train-demo or eval-demo draws)")
    p.add_argument("--vehicle", default="demo-car", help="vehicle id of the streaming session (default: %(default)s)")
    p.add_argument("--token", default=None, help="bearer token, if the service wants one (default: none)")
    p.add_argument("--timeout-ms", type=float, default=5000.0, help="each plan's deadline; a tick refused or "
                   "answered late is ridden through on the last plan (default: %(default)s, a loaded CPU needs slack)")
    p.add_argument("--http-timeout-s", type=float, default=30.0, help="the client's timeout for calls without a "
                   "deadline (model info, ending the session) (default: %(default)s)")
    p.add_argument("--out", default="drive-out", metavar="DIR", help="folder for episode-N.gif, .png and .json "
                   "(default: %(default)s)")
    p.add_argument("--mcap", default=None, metavar="OUT.mcap", help="also record each episode as MCAP for Foxglove "
                   "(several episodes: OUT-N.mcap; default: none)")
