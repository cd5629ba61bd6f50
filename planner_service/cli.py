"""`planner-service`, the command line: one subcommand per entry of `config.COMMANDS`.

Each subcommand parses its flags here and calls into the module that owns the work; heavy imports happen
inside the handlers so `planner-service --help` stays fast. Command, preset, dtype and engine names are the
vocabulary's (`planner_service.config`) and every name flag lists its choices, so a wrong name is a usage error
(exit 2); dtype flags take either spelling (bf16 or bfloat16). Every option's help ends with its default; the
serve flags default to their PLANNER_* settings (`server/settings.py`, whose defaults the help repeats and
tests/test_cli.py holds it to).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

from planner_service.allocator import retain_freed_memory
from planner_service.config import COMMANDS, DTYPE_ALIASES, DTYPE_NAMES, ENGINES, PRESETS
from planner_service.demo.cli import add_demo_commands
from planner_service.imagine_cli import add_imagine_command
from planner_service.mcap.commands import add_mcap_commands

DESCRIPTION = ("The SV-WAM planning service: serve it or plan offline, make, import, strip and check checkpoints, "
               "time the inference paths, and train, evaluate and drive the demo planner.")
DTYPE_CHOICES = [*DTYPE_NAMES, *DTYPE_ALIASES]
PRESET_NAMES = list(PRESETS)
LOG_LEVELS = ["debug", "info", "warning", "error"]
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
    from planner_service.ray import binding

    binding.prepare(settings.host, args.address)  # before Ray is imported: it reads the switch then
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


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" to an option's help, except where the help says its default in words (a None that
    means "the config's" or a PLANNER_* setting) or the option is an on/off switch (off by default)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if "default" in (action.help or "") or action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def device_arg(name: str) -> str:
    """A torch device the planner runs on: cpu, cuda or cuda:N (argparse type; a usage error otherwise)."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise argparse.ArgumentTypeError(f"invalid device {name!r} (choose from cpu, cuda, cuda:N)")
    return name


def comma_list(known) -> Callable[[str], list[str]]:
    """argparse type: a comma list of names from `known` (a usage error naming the unknown ones)."""

    def parse(text: str) -> list[str]:
        names = [n for n in text.split(",") if n]
        unknown = [n for n in names if n not in known]
        if unknown:
            raise argparse.ArgumentTypeError(f"unknown {unknown} (choose from {', '.join(known)})")
        return names

    return parse


def _add_dtype(p: argparse.ArgumentParser, default_text: str) -> None:
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help=f"weight dtype (default: {default_text})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="planner-service", description=DESCRIPTION, formatter_class=HelpFormatter,
                                     epilog="`planner-service COMMAND --help` for a command's flags.")
    sub = parser.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")

    def command(name: str, help: str, handler, **kwargs) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".",
                           formatter_class=HelpFormatter, **kwargs)
        p.set_defaults(handler=handler)
        return p

    p = command("serve", "run the HTTP planning service (each flag overrides its PLANNER_* setting)", _serve)
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint dir (default: PLANNER_CHECKPOINT, else the embedded default weights/demo)")
    p.add_argument("--host", default=None, help="bind address (default: PLANNER_HOST, else 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="API port (default: PLANNER_PORT, else 8000)")
    p.add_argument("--health-port", default=None, help="the probes' and /metrics' own listener: a port, 0 = a free "
                   "port, off = none; not with --ray (default: PLANNER_HEALTH_PORT, else 8002)")
    p.add_argument("--device", type=device_arg, default=None, help="cpu, cuda or cuda:N (default: PLANNER_DEVICE, "
                   "else cpu)")
    _add_dtype(p, "PLANNER_DTYPE, else the checkpoint's; float32 where the device has no native kernels for it")
    p.add_argument("--engine", choices=ENGINES, default=None,
                   help="core generation engine (default: PLANNER_ENGINE, else eager)")
    p.add_argument("--max-batch-size", type=int, default=None,
                   help="plans the worker may run as one batch (default: PLANNER_MAX_BATCH_SIZE, else 1)")
    p.add_argument("--max-queue-size", type=int, default=None,
                   help="queued plans beyond this get 503 (default: PLANNER_MAX_QUEUE_SIZE, else 8)")
    p.add_argument("--max-queue-delay-ms", type=float, default=None,
                   help="how long the worker waits to fill a batch (default: PLANNER_MAX_QUEUE_DELAY_MS, else 0.0)")
    p.add_argument("--default-timeout-ms", type=float, default=None, help="deadline when a request names none "
                   "(default: PLANNER_DEFAULT_TIMEOUT_MS, else 450.0)")
    p.add_argument("--log-level", choices=LOG_LEVELS, default=None,
                   help="log verbosity (default: PLANNER_LOG_LEVEL, else info)")
    p.add_argument("--ray", action="store_true", help="serve through Ray Serve: replicas behind its HTTP proxy "
                   "on --host/--port (README: Scale-out on Ray Serve)")
    count = p.add_mutually_exclusive_group()
    count.add_argument("--replicas", type=int, default=None, help="with --ray: fixed replica count (default: 1)")
    count.add_argument("--autoscale", default=None, metavar="MIN:MAX", help="with --ray: autoscale between MIN and "
                       "MAX replicas on ongoing requests (default: fixed, --replicas)")
    p.add_argument("--address", default=None, help="with --ray: a running Ray cluster (default: start a local one)")
    p.add_argument("--cpus-per-replica", type=float, default=None,
                   help="with --ray: CPUs each replica reserves (default: 1; a CUDA device also reserves 1 GPU)")

    p = command("plan", "plan once offline and print the response JSON", _plan)
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded default weights/demo)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of the 24 images named {camera}_{t}.jpg|png (t = 0 oldest)")
    src.add_argument("--synthetic", action="store_true", help="drawn 1920x1080 road-scene JPEGs")
    p.add_argument("--request", default=None, help="JSON request file (ego_states ...) (default: 8 m/s straight)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the noise and of --synthetic's images (default: the request's seed, else 0)")
    p.add_argument("--device", type=device_arg, default="cpu", help="cpu, cuda or cuda:N")
    _add_dtype(p, "the checkpoint's; float32 where the device has no native kernels for it")
    p.add_argument("--engine", choices=ENGINES, default="eager", help="core generation engine")
    p.add_argument("--save-frames", default=None, metavar="DIR",
                   help="also write the images and request.json here (default: write nothing)")
    p.add_argument("--warmup", type=int, default=1, help="plans run first, excluded from the printed timings")

    p = command("strip", "write the deploy form of a checkpoint: without the video branch", _strip)
    p.add_argument("src", metavar="IN", help="checkpoint dir to read")
    p.add_argument("dst", metavar="OUT", help="checkpoint dir to write (must not exist)")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help="cast to this dtype (default: keep)")
    p.add_argument("--shard-mb", type=int, default=None, help="shard size in MiB (default: as the input)")

    p = command("import-wan", "make an SV-WAM checkpoint from official Wan2.2 weights", _import_wan)
    p.add_argument("--dit", required=True, help="DiT folder: config.json + safetensors (official or diffusers)")
    p.add_argument("--vae", required=True, help="Wan2.2_VAE.pth, a .safetensors file, or a diffusers vae/ folder")
    p.add_argument("--prompt-context", default=None, help="text-encoder output [L, text_dim] (default: zeros)")
    p.add_argument("--preset", choices=PRESET_NAMES, default="wan2.2-ti2v-5b",
                   help="planner config (cameras, sizes, schedule) the release's DiT/VAE fields complete")
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh sv.* tensors")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None, help="cast to this dtype (default: keep)")
    p.add_argument("--shard-mb", type=int, default=4096, help="shard size in MiB")
    p.add_argument("out", metavar="OUT", help="checkpoint dir to write (must not exist)")

    p = command("make-demo", "write a seeded random (untrained) checkpoint with both branches", _make_demo)
    p.add_argument("--preset", choices=PRESET_NAMES, default="demo", help="planner config")
    p.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default=None,
                   help="cast the weights, and serve them, in this dtype (default: float32 as drawn)")
    p.add_argument("--shard-mb", type=int, default=None, help="shard size in MiB (default: one file)")
    p.add_argument("--prompt-tokens", type=int, default=None, metavar="N",
                   help="the prompt's first N rows drawn, the rest zero (Wan's padding; default: every row drawn)")
    p.add_argument("out", metavar="OUT", help="checkpoint dir to write (must not exist)")

    p = command("inspect", "verify a checkpoint and print what it holds", _inspect)
    p.add_argument("ckpt", metavar="CKPT", help="checkpoint dir")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--check-finite", action="store_true", help="also read every tensor and refuse NaN/Inf")

    p = command("verify", "verify a checkpoint: hashes, config, tensor headers, values; exit 1 if not", _verify)
    p.add_argument("ckpt", metavar="CKPT", help="checkpoint dir")
    p.add_argument("--quick", action="store_true", help="skip reading every tensor for NaN/Inf")
    p.add_argument("--json", action="store_true", help="one JSON object")

    # The bench flags are the harness's own parser (`planner-service bench --help`); they pass through untouched,
    # which keeps torch out of this parser.
    p = command("bench", "latency of the paper's three inference paths and imagine beside the paper's tables "
                "(--help for flags)",
                _bench, add_help=False, prefix_chars="+")
    p.add_argument("bench_args", nargs="*", metavar="FLAGS", help="the flags of `planner-service bench --help`")

    p = command("check-equivalence", "prove the cached action path equals the masked joint forward",
                _check_equivalence)
    p.add_argument("--preset", choices=PRESET_NAMES, default="tiny", help="planner config, seeded random weights")
    p.add_argument("--seed", type=int, default=0, help="seed of the weights and inputs")

    add_demo_commands(command)
    add_mcap_commands(command)
    add_imagine_command(command)

    if list(sub.choices) != list(COMMANDS):
        raise RuntimeError(f"the CLI's commands {list(sub.choices)} differ from config.COMMANDS")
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
