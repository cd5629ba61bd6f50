"""`planner-service` command line: serve | plan | strip | import-wan | make-demo | inspect | bench | check-equivalence.

Each subcommand parses its flags here and calls into the module that owns the work; heavy imports happen
inside the handlers so `planner-service --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys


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
    from planner_service.wan_import import import_wan

    try:
        info = import_wan(args.dit, args.vae, args.out, prompt_context=args.prompt_context, preset_name=args.preset,
                          seed=args.seed, dtype=args.dtype, shard_bytes=_mb(args.shard_mb))
    except CheckpointError as e:
        return _checkpoint_error(e)
    print(f"wrote {info.path}: {info.parameters:,d} parameters, {info.bytes:,d} bytes, {info.weights_dtype}, "
          f"branches {list(info.branches)}, trained {str(info.trained).lower()}, sha256 {info.sha256}")
    return 0


def _make_demo(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError, make_demo_checkpoint

    try:
        info = make_demo_checkpoint(args.out, preset=args.preset, seed=args.seed, shard_bytes=_mb(args.shard_mb),
                                    dtype=args.dtype)
    except CheckpointError as e:
        return _checkpoint_error(e)
    print(f"wrote {info.path}: {info.parameters:,d} parameters, {info.bytes:,d} bytes, {info.weights_dtype}, "
          f"branches {list(info.branches)}, trained false, sha256 {info.sha256}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from planner_service.checkpoint import CheckpointError, verify_checkpoint

    try:
        info = verify_checkpoint(args.ckpt, verify_hashes=True, check_finite=args.check_finite)
    except CheckpointError as e:
        return _checkpoint_error(e)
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


def _bench(args: argparse.Namespace) -> int:
    from planner_service.bench import main as bench_main

    bench_main(args.bench_args)
    return 0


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
    p.add_argument("--dtype", choices=["bf16", "fp16", "fp32"], default=None, help="cast (default: keep)")
    p.add_argument("--shard-mb", type=int, default=None, help="shard size (default: as the input)")
    p.set_defaults(handler=_strip)

    p = sub.add_parser("import-wan", help="make an SV-WAM checkpoint from official Wan2.2 weights")
    p.add_argument("--dit", required=True, help="DiT folder: config.json + safetensors (official or diffusers)")
    p.add_argument("--vae", required=True, help="Wan2.2_VAE.pth, a .safetensors file, or a diffusers vae/ folder")
    p.add_argument("--prompt-context", default=None, help="text-encoder output [L, text_dim] (default: zeros)")
    p.add_argument("--preset", default="wan2.2-ti2v-5b", help="planner config (cameras, sizes, schedule)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh sv.* tensors")
    p.add_argument("--dtype", choices=["bf16", "fp16", "fp32"], default=None, help="cast (default: keep)")
    p.add_argument("--shard-mb", type=int, default=4096)
    p.add_argument("out", metavar="OUT")
    p.set_defaults(handler=_import_wan)

    p = sub.add_parser("make-demo", help="write a seeded random (untrained) checkpoint with both branches")
    p.add_argument("--preset", default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=["bf16", "fp16", "fp32"], default=None)
    p.add_argument("--shard-mb", type=int, default=None)
    p.add_argument("out", metavar="OUT")
    p.set_defaults(handler=_make_demo)

    p = sub.add_parser("inspect", help="verify a checkpoint and print what it holds")
    p.add_argument("ckpt", metavar="CKPT")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.add_argument("--check-finite", action="store_true", help="also read every tensor and refuse NaN/Inf")
    p.set_defaults(handler=_inspect)

    # The bench flags are the harness's own parser (`planner-service bench --help`); they pass through untouched,
    # which keeps torch out of this parser.
    p = sub.add_parser("bench", add_help=False, prefix_chars="+",
                       help="latency of the three inference paths beside the paper's tables (--help for flags)")
    p.add_argument("bench_args", nargs="*")
    p.set_defaults(handler=_bench)

    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
