"""`planner-service` command line: serve | plan | strip | import-wan | make-demo | inspect | verify | bench |
check-equivalence | train-demo | eval-demo | drive.

Each subcommand parses its flags here and calls into the module that owns the work; heavy imports happen
inside the handlers so `planner-service --help` stays fast. Command, dtype and engine names are the
vocabulary's (`planner_service.config`); dtype flags take either spelling (bf16 or bfloat16).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from planner_service.allocator import retain_freed_memory
from planner_service.config import COMMANDS, DTYPE_ALIASES, DTYPE_NAMES, ENGINES

DTYPE_CHOICES = [*DTYPE_NAMES, *DTYPE_ALIASES]
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE: what a shell reports for a writer whose reader went away


def _check_equivalence(args: argparse.Namespace) -> int:
    from planner_service.model.sv_wam import check_equivalence

    report = check_equivalence(args.preset, seed=args.seed)
    print(json.dumps(report))
    return 0 if report["ok"] else 1


def _checkpoint_error(e: Exception) -> int:
    print(f"error: {e}", file=sys.stderr)
    return 1


def _mb(value: int | None) -> int | None:
    return None if value is None else value << 20


def _strip(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError, strip_checkpoint

    try:
        report = strip_checkpoint(args.src, args.dst, dtype=args.dtype, shard_bytes=_mb(args.shard_mb))
    except CheckpointError as e:
        return _checkpoint_error(e)
    print("\n".join(report.lines()))
    print(f"wrote {args.dst} (branches ['action'], {report.info.weights_dtype}, sha256 {report.info.sha256})")
    return 0


def _import_wan(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError
    from planner_service.checkpoint.wan import import_wan

    try:
        info = import_wan(args.dit, args.vae, args.out, prompt_context=args.prompt_context, preset_name=args.preset,
                          seed=args.seed, dtype=args.dtype, shard_bytes=_mb(args.shard_mb))
    except CheckpointError as e:
        return _checkpoint_error(e)
    return _wrote(info)


def _wrote(info) -> int:
    print(f"wrote {info.path}: {info.parameters:,d} parameters, {info.bytes:,d} bytes, {info.weights_dtype}, "
          f"branches {list(info.branches)}, trained {str(info.trained).lower()}, sha256 {info.sha256}")
    return 0


def _make_demo(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError, make_demo_checkpoint

    try:
        info = make_demo_checkpoint(args.out, preset=args.preset, seed=args.seed, shard_bytes=_mb(args.shard_mb),
                                    dtype=args.dtype, prompt_tokens=args.prompt_tokens)
    except CheckpointError as e:
        return _checkpoint_error(e)
    return _wrote(info)


def _open_checkpoint(path: str, check_finite: bool):
    """verify_checkpoint, or None after printing why not (and, for a Wan2.2 release folder, what to run)."""
    from planner_service.checkpoint import CheckpointError, verify_checkpoint
    from planner_service.checkpoint.wan import import_hint

    try:
        return verify_checkpoint(path, verify_hashes=True, check_finite=check_finite)
    except CheckpointError as e:
        hint = import_hint(path)
        print(f"error: {hint or e}", file=sys.stderr)
        return None


def _verify(args: argparse.Namespace) -> int:
    info = _open_checkpoint(args.ckpt, check_finite=not args.quick)
    if info is None:
        return 1
    checks = ["manifest: every file's size and SHA-256", "config.json", "every tensor's key, shape and dtype"]
    checks += [] if args.quick else ["every tensor finite (no NaN/Inf)"]
    if args.json:
        print(json.dumps({"ok": True, "path": str(info.path), "sha256": info.sha256, "checks": checks}))
    else:
        print("\n".join(f"ok  {c}" for c in checks))
        print(f"verified {info.path}: {info.name} (version {info.version}), {info.tensors} tensors, "
              f"sha256 {info.sha256}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    info = _open_checkpoint(args.ckpt, check_finite=args.check_finite)
    if info is None:
        return 1
    if args.json:
        print(json.dumps(info.to_dict()))
        return 0
    cfg = info.config
    print(f"checkpoint  {info.path}")
    print(f"name        {info.name} (version {info.version})")
    print(f"trained     {str(info.trained).lower()}")
    print(f"branches    {', '.join(info.branches)}")
    print(f"preset      {cfg.name}: DiT dim {cfg.dit.dim} x {cfg.dit.num_layers} layers, VAE dim {cfg.vae.dim}, "
          f"views {cfg.view_width}x{cfg.view_height} x {len(cfg.cameras)}, {cfg.num_steps} steps")
    print(f"parameters  {info.parameters:,d} in {info.tensors} tensors")
    print(f"bytes       {info.bytes:,d}")
    print(f"dtype       {info.weights_dtype} (tensors per dtype: {info.dtypes})")
    print(f"sha256      {info.sha256} (of manifest.json)")
    for name, entry in info.files.items():
        print(f"  {name:<40} {entry['size']:>14,d}  {entry['sha256']}")
    print(f"config      {json.dumps(cfg.to_dict())}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from planner_service.server.app import serve
    from planner_service.server.settings import Settings

    flags = {k: getattr(args, k) for k in ("checkpoint", "host", "port", "health_port", "device", "dtype",
                                           "max_batch_size", "max_queue_size", "max_queue_delay_ms",
                                           "default_timeout_ms", "log_level", "engine")}
    if flags["dtype"] is not None:
        flags["dtype"] = _dtype(flags["dtype"])
    try:
        settings = Settings(**{k: v for k, v in flags.items() if v is not None})  # flags over PLANNER_* env
    except ValidationError as exc:  # one line per setting, never its value (it may be the token)
        for e in exc.errors():
            name = ".".join(str(p) for p in e["loc"])
            print(f"error: setting {name} (PLANNER_{name.upper()}): {e['msg']}", file=sys.stderr)
        return 1
    scale = {"replicas": args.replicas, "autoscale": args.autoscale, "address": args.address,
             "cpus_per_replica": args.cpus_per_replica}
    if not args.ray:
        given = [f"--{k.replace('_', '-')}" for k, v in scale.items() if v is not None]
        if given:
            print(f"error: {', '.join(given)}: only with --ray", file=sys.stderr)
            return 2
        return serve(settings)
    from planner_service.ray.deploy import parse_autoscale, run

    try:
        autoscale = None if args.autoscale is None else parse_autoscale(args.autoscale)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return run(settings, replicas=args.replicas, autoscale=autoscale, address=args.address,
               cpus_per_replica=args.cpus_per_replica or 1.0)


def _dtype(name: str | None) -> str | None:
    from planner_service.config import dtype_name

    return None if name is None else dtype_name(name)


def _plan(args: argparse.Namespace) -> int:
    from pathlib import Path

    from planner_service.checkpoint import CheckpointError, default_checkpoint_dir
    from planner_service.offline import plan_offline, read_images
    from planner_service.planner import Planner
    from planner_service.preprocess import InputError
    from planner_service.schemas import PlanRequest

    try:
        planner = Planner.from_checkpoint(args.checkpoint or default_checkpoint_dir(), args.device,
                                          _dtype(args.dtype), engine=args.engine)
        request = PlanRequest.model_validate_json(Path(args.request).read_text()) if args.request else None
        images = None if args.synthetic else read_images(args.images)
        planner.warm_up(args.warmup)  # so the printed timings are the steady state, not the first call's
        response = plan_offline(planner, images, request, seed=args.seed, save_to=args.save_frames)
    except (CheckpointError, InputError, ValueError, OSError) as e:  # pydantic's ValidationError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(response.model_dump_json(indent=2))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from planner_service.bench.cli import main as bench_main

    bench_main(args.bench_args)
    return 0


def _train_demo(args: argparse.Namespace) -> int:
    import logging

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
               dagger=args.dagger, dagger_episodes=args.dagger_episodes, dagger_skip=args.dagger_skip,
               leader_episodes=args.leader_episodes)
    print(f"wrote {last}")
    return 0


def _eval_demo(args: argparse.Namespace) -> int:
    from planner_service.demo.evaluate import main as eval_main

    return eval_main(args)


def _drive(args: argparse.Namespace) -> int:
    from planner_service.demo.drive import main as drive_main

    return drive_main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner-service", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("check-equivalence", help="prove the cached action path equals the masked joint forward")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=_check_equivalence)

    p = sub.add_parser("strip", help="write the deploy form of a checkpoint: without the video branch")
    p.add_argument("src", metavar="IN")
    p.add_argument("dst", metavar="OUT")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help="cast (default: keep)")
    p.add_argument("--shard-mb", type=int, default=None, help="shard size (default: as the input)")
    p.set_defaults(handler=_strip)

    p = sub.add_parser("import-wan", help="make an SV-WAM checkpoint from official Wan2.2 weights")
    p.add_argument("--dit", required=True, help="DiT folder: config.json + safetensors (official or diffusers)")
    p.add_argument("--vae", required=True, help="Wan2.2_VAE.pth, a .safetensors file, or a diffusers vae/ folder")
    p.add_argument("--prompt-context", default=None, help="text-encoder output [L, text_dim] (default: zeros)")
    p.add_argument("--preset", default="wan2.2-ti2v-5b", help="planner config (cameras, sizes, schedule)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh sv.* tensors")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help="cast (default: keep)")
    p.add_argument("--shard-mb", type=int, default=4096)
    p.add_argument("out", metavar="OUT")
    p.set_defaults(handler=_import_wan)

    p = sub.add_parser("make-demo", help="write a seeded random (untrained) checkpoint with both branches")
    p.add_argument("--preset", default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None)
    p.add_argument("--shard-mb", type=int, default=None)
    p.add_argument("--prompt-tokens", type=int, default=None, metavar="N",
                   help="the prompt's first N rows drawn, the rest zero (Wan's padding; default: every row drawn)")
    p.add_argument("out", metavar="OUT")
    p.set_defaults(handler=_make_demo)

    p = sub.add_parser("inspect", help="verify a checkpoint and print what it holds")
    p.add_argument("ckpt", metavar="CKPT")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--check-finite", action="store_true", help="also read every tensor and refuse NaN/Inf")
    p.set_defaults(handler=_inspect)

    p = sub.add_parser("verify", help="verify a checkpoint: hashes, config, tensor headers, values; exit 1 if not")
    p.add_argument("ckpt", metavar="CKPT")
    p.add_argument("--quick", action="store_true", help="skip reading every tensor for NaN/Inf")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(handler=_verify)

    p = sub.add_parser("serve", help="run the HTTP planning service (settings also from PLANNER_* env vars)")
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo, made on first use)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; 0.0.0.0 in a container)")
    p.add_argument("--port", type=int, default=None, help="default 8000")
    p.add_argument("--health-port", default=None, help="the probes' and /metrics' own listener (default 8002; "
                   "0 = a free port, off = none; not with --ray)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1, ... (default cpu)")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help="default: the config's")
    p.add_argument("--engine", choices=ENGINES, default=None, help="core generation engine (default eager)")
    p.add_argument("--max-batch-size", type=int, default=None)
    p.add_argument("--max-queue-size", type=int, default=None)
    p.add_argument("--max-queue-delay-ms", type=float, default=None)
    p.add_argument("--default-timeout-ms", type=float, default=None, help="deadline when a request names none")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default=None)
    p.add_argument("--ray", action="store_true", help="serve through Ray Serve: replicas behind its HTTP proxy "
                   "on --host/--port (README: Scale-out on Ray Serve)")
    count = p.add_mutually_exclusive_group()
    count.add_argument("--replicas", type=int, default=None, help="with --ray: fixed replica count (default 1)")
    count.add_argument("--autoscale", default=None, metavar="MIN:MAX",
                       help="with --ray: autoscale between MIN and MAX replicas on ongoing requests")
    p.add_argument("--address", default=None, help="with --ray: a running Ray cluster (default: start a local one)")
    p.add_argument("--cpus-per-replica", type=float, default=None,
                   help="with --ray: CPUs each replica reserves (default 1; a CUDA device also reserves 1 GPU)")
    p.set_defaults(handler=_serve)

    p = sub.add_parser("plan", help="plan once offline and print the response JSON")
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of the 24 images named {camera}_{t}.jpg|png (t = 0 oldest)")
    src.add_argument("--synthetic", action="store_true", help="drawn 1920x1080 road-scene JPEGs")
    p.add_argument("--request", default=None, help="JSON request file (ego_states ...); default: 8 m/s straight")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None)
    p.add_argument("--engine", choices=ENGINES, default="eager", help="core generation engine")
    p.add_argument("--save-frames", default=None, metavar="DIR", help="also write the images and request.json here")
    p.add_argument("--warmup", type=int, default=1, help="plans run first, excluded from the printed timings")
    p.set_defaults(handler=_plan)

    p = sub.add_parser("train-demo", help="train a planner in the demo world (flow matching, joint masked form)")
    p.add_argument("out", metavar="OUT", help="run folder: data/, step-N checkpoints, history.jsonl")
    p.add_argument("--preset", default="demo")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--time-budget-s", type=float, default=None, help="also stop (and decay the lr) by wall clock")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--draws", type=int, default=4, help="noisy action draws per sample sharing one prefix pass")
    p.add_argument("--video-weight", type=float, default=0.25, help="lambda_vid of the future-video loss")
    p.add_argument("--video-every", type=int, default=4, help="a video-loss step every N steps (0: never)")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0, help="model init (0 = the embedded default's encoder) and data")
    p.add_argument("--data", nargs="*", default=None, help="prepared latent dataset folders (default: make OUT/data)")
    p.add_argument("--episodes", type=int, default=200, help="training episodes to render when making the data")
    p.add_argument("--samples-per-episode", type=int, default=12)
    p.add_argument("--video-share", type=float, default=0.125, help="share of samples with future latents")
    p.add_argument("--perturbed-share", type=float, default=0.0,
                   help="share of episodes recorded with the disturbed expert (off-centre states, clean labels)")
    p.add_argument("--jobs", type=int, default=1, help="processes rendering and encoding the data (1 thread each)")
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--state-dropout", type=float, default=0.0,
                   help="share of samples trained without the lateral-acceleration history (past-motion dropout)")
    p.add_argument("--brake-weight", type=float, default=0.0,
                   help="draw samples whose expert slows by > 1.5 m/s (1 + this) times as often (0: uniform)")
    p.add_argument("--t-shift", type=float, default=None,
                   help="shift of the training t distribution t = a u / (1 + (a - 1) u) (default: the sampler's)")
    p.add_argument("--init", default=None, metavar="CKPT", help="continue from this checkpoint's weights (both branches)")
    p.add_argument("--vae-minutes", type=float, default=0.0,
                   help="first train the demo VAE as an autoencoder this long into OUT/vae.pt (0: the seeded encoder)")
    p.add_argument("--vae-steps", type=int, default=None, help="stop the VAE training after this many steps")
    p.add_argument("--vae", default=None, metavar="FILE", help="a trained demo VAE (OUT/vae.pt of a run) to train on")
    p.add_argument("--dagger", default=None, metavar="CKPT",
                   help="a DAgger round: add this planner's closed-loop rollouts, labelled by the expert, to the data")
    p.add_argument("--dagger-episodes", type=int, default=100, help="rollout episodes of the DAgger round")
    p.add_argument("--dagger-skip", type=int, default=0, metavar="N",
                   help="start after the first N DAgger seeds (the roads earlier rounds drove)")
    p.add_argument("--leader-episodes", type=int, default=0,
                   help="add this many following scenes of the expert (a slower vehicle ahead in its lane) to the data")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=_train_demo)

    p = sub.add_parser("eval-demo", help="open- and closed-loop evaluation of a checkpoint in the demo world")
    p.add_argument("ckpt", metavar="CKPT")
    p.add_argument("--scenes", type=int, default=300, help="held-out open-loop scenes")
    p.add_argument("--episodes", type=int, default=50, help="closed-loop episodes")
    p.add_argument("--seconds", type=float, default=20.0, help="closed-loop episode length")
    p.add_argument("--joint-scenes", type=int, default=8, help="scenes for the joint-vs-cached comparison")
    p.add_argument("--steps", type=int, nargs="*", default=[1, 2, 4, 10], help="Euler steps of the ablation")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--jobs", type=int, default=1, help="worker processes for the model's closed-loop episodes (1 thread each)")
    p.add_argument("--time-limit-s", type=float, default=None,
                   help="start no closed-loop model episode after this many seconds (the report counts them)")
    p.add_argument("--probe-data", nargs="*", default=None, help="latent dataset folders for the encoder probe")
    p.add_argument("--out", default=None, help="write NAME.json and NAME.md here (e.g. benchmarks/results/demo-eval-cpu-amx-demo-bfloat16)")
    p.set_defaults(handler=_eval_demo)

    p = sub.add_parser("drive", help="drive the demo world through a running service; write a GIF and a PNG strip")
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=3_000_000, help="first episode's world seed")
    p.add_argument("--vehicle", default="demo-car")
    p.add_argument("--token", default=None, help="bearer token, if the service wants one")
    p.add_argument("--timeout-ms", type=float, default=5000.0, help="each plan's deadline (a loaded CPU needs slack)")
    p.add_argument("--out", default="drive-out", metavar="DIR")
    p.set_defaults(handler=_drive)

    # The bench flags are the harness's own parser (`planner-service bench --help`); they pass through untouched,
    # which keeps torch out of this parser.
    p = sub.add_parser("bench", add_help=False, prefix_chars="+",
                       help="latency of the three inference paths beside the paper's tables (--help for flags)")
    p.add_argument("bench_args", nargs="*")
    p.set_defaults(handler=_bench)

    if set(sub.choices) != set(COMMANDS):
        raise RuntimeError(f"the CLI's commands {sorted(sub.choices)} differ from config.COMMANDS")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    retain_freed_memory()  # before any command starts threads (planner_service.allocator)
    try:
        status = args.handler(args)
        sys.stdout.flush()  # inside the try: a reader that closed the pipe (`| head`) is not a traceback
    except BrokenPipeError:
        # Python flushes stdout again at exit; point it at /dev/null so that flush cannot fail too.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    return status


if __name__ == "__main__":
    sys.exit(main())
