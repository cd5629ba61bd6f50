"""Core generation benchmark: the KV-cached action path against recomputation and the joint path.

What it measures, per dtype, in one run on one device (seeded random weights; latency does not depend on values):
- core generation (prefix + `num_steps` Euler steps) of the deployed cached path, the engine the service runs
  (`planner_service.engine.Engine`, `--engine`; its preallocated K/V cache), against
  (a) recomputing [S, V_ref, A_t] at every step (no cache) and (b) the masked joint [S, V_ref, A_t, V_fut_t]
  path (future video denoised alongside; needs the video branch, skipped with --no-joint);
- the prefix pass's achieved FLOP/s (`planner_service.bench.work.prefix_flops`: reference/wan22.md section 4's count
  for the work the prefix actually does) as a fraction of a matmul peak measured in the same run;
- one action step's time against its floor: the bytes it must read (block weights except the cached text K/V
  projections, plus the prefix K/V cache) over a copy bandwidth measured in the same run, and its FLOPs at that
  matmul peak; the roofline floor is the higher of the two;
- with --fusion-ab (eager engine), the engine's load-time fusions (on by default) one by one: none, the fused
  q/k/v GEMM (`kernels.install`'s fuse_qkv), the FFN GELU inside its GEMM as well (fuse_gelu), and the other block
  weights packed in oneDNN's layout as well (pack, bf16 on CPU): prefix and
  step timed in interleaved rounds, fusions toggled between them, on the same model;
- with --prompt-tokens N, the model's prompt is N tokens zero-padded to text_len, as Wan pads one (the other
  figures' prompt fills every row: the most keys a cross-attention can read): its padding attends as one key
  (`SVWAM.prepare`, `dit.distinct_rows`), and prefix and step are timed in interleaved rounds with the padding
  merged and with every row kept (`prepare(merge_prompt=False)`), on the same model;
- with --batches (e.g. 1,2,4), batching across vehicles: the engine (preallocated for the largest batch) runs the
  prefix and one step for B requests at once, every B in interleaved rounds on the same model; per B the time
  per call, per vehicle, and the throughput against B = 1 (B x time at 1 / time at B: 2.0 means a batch of two
  costs what one request does).
Warm-up (and compilation) is excluded; times are read on the planner's stage clock. The last line printed is
one JSON object; results are written with --save (or --out DIR).

    python -m benchmarks.core --preset small --dtypes bfloat16,float32
    python -m benchmarks.core --preset wan2.2-ti2v-5b --dtypes bfloat16 --no-joint --iters 2 --save
    python -m benchmarks.core --preset demo --dtypes float32 --no-joint --batches 1,2,4 --iters 9
    python -m benchmarks.core --preset small --dtypes float32 --no-joint --prompt-tokens 32 --iters 9
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import statistics

import torch

from benchmarks.common import (
    add_output_flags, device_name, device_slug, matmul_peak_flops, md_table, memory_bandwidth, stats, time_ms,
    write_results)

from planner_service.model.seeded import seeded_model
from planner_service.bench.work import prefix_flops, step_bytes, step_flops
from planner_service.config import ENGINES, PlannerConfig, dtype_name, preset, torch_dtype
from planner_service.engine import Engine
from planner_service import kernels
from planner_service.kernels.block import block_linears
from planner_service.model.sv_wam import euler

# --fusion-ab's forms, each one `kernels.install` with its options: "none" is the model with the step kernels it serves
# with (on an AVX2 CPU the hand-written GEMM and attention, `kernels.linear.small_m_kernel` and
# `kernels.attention.few_query_kernel`; else oneDNN's small-M GEMM, `kernels.linear.small_m_onednn`: not fusions,
# always on where they apply); the first form runs the few-row GEMMs through torch (MKL), the second the GEMMs through
# oneDNN and the attention through torch's, where the hand-written ones would run, the third the hand-written GEMM and
# attention op by op, without the one-call block (`kernels.block.block_kernel`), the fourth the model with its block
# weights in float32 instead of held in bf16 (`kernels.hold_bf16`, where the weights are bf16 values: the float32
# models here are, as a bf16 checkpoint served in float32).
FORMS = ("none, torch small-M GEMMs", "none, oneDNN GEMMs + torch attention", "none, kernels op by op",
         "none, float32 block weights", "none", "qkv", "gelu", "qkv+gelu", "qkv+gelu+pack")

log = logging.getLogger("bench.core")


@torch.inference_mode()
def interleaved(variants: dict, device: str, rounds: int) -> dict[str, list[float]]:
    """variants: name -> (set-up, fn). Each round sets up and times every variant once, order alternating, so a
    shared machine slows every variant alike; one untimed call after each set-up."""
    out: dict[str, list[float]] = {k: [] for k in variants}
    names = list(variants)
    for r in range(rounds):
        for k in names if r % 2 == 0 else names[::-1]:
            setup, fn = variants[k]
            setup()
            out[k] += time_ms(fn, device, 1, 1)
    return out


def ratio_of_rounds(a: list[float], b: list[float]) -> float:
    """Median over rounds of a / b."""
    return statistics.median(x / y for x, y in zip(a, b))


def bench_dtype(cfg: PlannerConfig, name: str, device: str, joint: bool, warmup: int, iters: int,
                engine_mode: str = "eager", fusion_ab: bool = False, batches: tuple[int, ...] = (),
                prompt_tokens: int | None = None) -> dict:
    name = dtype_name(name)
    # float32 weights hold bf16 values: a bf16 checkpoint served in float32, the form the planner runs on a CPU
    # without native bf16 (`planner.serving_dtype`), whose block weights are held in bf16 (`kernels.hold_bf16`).
    stored = torch.bfloat16 if name == "float32" else None
    model = seeded_model(cfg, branches=("action", "video") if joint else ("action",), dtype=name, device=device,
                         stored=stored)
    if prompt_tokens is not None:
        model.pad_prompt(prompt_tokens).prepare()
    x = cfg.dummy_inputs(batch=1, seed=0, device=device)
    state, z_ref, noise, z_fut = x["state"], x["z_ref"], x["a_t"], x["z_fut"]
    ts = cfg.schedule()
    engine = Engine(model, max_batch_size=1, mode=engine_mode)
    engine.warm_up()

    def prefix():
        engine.prefix(state, z_ref, engine.cache)

    def step():
        engine.velocity(engine.cache.view(1), noise, ts[0])

    def cached():
        engine.generate(state, z_ref, noise)

    def recompute():
        euler(lambda a, t: model.joint_velocity(state, z_ref, a, None, t)[0], noise, ts)

    def joint_path():
        euler(lambda az, t: model.joint_velocity(state, z_ref, az[0], az[1], t), (noise, z_fut), ts)

    out = {"dtype": name, "engine": engine_mode, "prompt_tokens": prompt_tokens or cfg.dit.text_len,
           "prompt_keys": model.prompt_keys}
    out["prefix_ms"] = stats(time_ms(prefix, device, warmup, iters))
    out["step_ms"] = stats(time_ms(step, device, warmup, max(iters, 5)))
    out["core_gen_cached_ms"] = stats(time_ms(cached, device, warmup, iters))
    out["core_gen_recompute_ms"] = stats(time_ms(recompute, device, warmup, iters))
    if joint:
        out["core_gen_joint_ms"] = stats(time_ms(joint_path, device, warmup, iters))
    peak = matmul_peak_flops(device, torch_dtype(name))
    bw = memory_bandwidth(device)
    fl = prefix_flops(cfg, model.prompt_keys)
    out["prefix_tflop"] = fl / 1e12
    out["matmul_peak_tflops"] = peak / 1e12
    out["prefix_achieved_tflops"] = fl / (out["prefix_ms"]["median"] / 1e3) / 1e12
    out["prefix_fraction_of_peak"] = out["prefix_achieved_tflops"] / out["matmul_peak_tflops"]
    nbytes = step_bytes(model)
    out["step_bytes"] = nbytes
    out["bandwidth_gbs"] = bw / 1e9
    out["step_floor_ms"] = nbytes / bw * 1e3
    out["step_over_floor"] = out["step_ms"]["median"] / out["step_floor_ms"]
    out["step_gflop"] = step_flops(cfg, model.prompt_keys) / 1e9
    # The step's other floor: its FLOPs at the matmul peak. Where it is the higher one (12 float32 rows on a 2-core
    # AVX2 CPU do 6 FLOP per weight byte, about what its peak over its copy bandwidth allows), no kernel reaches the
    # read floor; the roofline floor is the higher of the two.
    out["step_compute_floor_ms"] = step_flops(cfg, model.prompt_keys) / peak * 1e3
    out["step_roofline_floor_ms"] = max(out["step_floor_ms"], out["step_compute_floor_ms"])
    out["step_over_roofline_floor"] = out["step_ms"]["median"] / out["step_roofline_floor_ms"]
    if fusion_ab and engine_mode == "eager":
        fp32 = model.compute_dtype == torch.float32
        held = [m for b in model.dit.blocks for m in block_linears(b) if getattr(m, "held", False)]
        engine.release()  # the forms below install their own kernels into the model, one at a time

        def fuse(qkv: bool, gelu: bool, pack: bool = False, small_m: bool = True, kernel: bool = True,
                 block: bool = True, bf16: bool = True):
            def set_forms():
                kernels.uninstall(model)
                kernels.install(model, "eager", fuse_qkv=qkv, fuse_gelu=gelu, pack=pack, cpu_kernels=small_m and kernel,
                                small_m_onednn=small_m and torch.backends.mkldnn.is_available(), block_kernel=block,
                                hold_bf16=bf16 if fp32 else None)
            return set_forms
        forms = dict(zip(FORMS, (fuse(False, False, small_m=False), fuse(False, False, kernel=False),
                                 fuse(False, False, block=False), fuse(False, False, bf16=False), fuse(False, False),
                                 fuse(True, False), fuse(False, True), fuse(True, True), fuse(True, True, True))))
        if not held:  # nothing held in bf16 to widen
            forms.pop("none, float32 block weights")
        ab = interleaved({f"{part} {k}": (f, fn) for part, fn in (("prefix", prefix), ("step", step))
                          for k, f in forms.items()}, device, max(iters, 5))
        kernels.uninstall(model)
        engine = Engine(model, max_batch_size=1, mode=engine_mode)  # back to what the eager engine sets up
        out["fusion_ab"] = {k: stats(v) for k, v in ab.items()}
        out["fusion_ab"]["speedup_vs_none"] = {f"{part} {k}": ratio_of_rounds(ab[f"{part} none"], ab[f"{part} {k}"])
                                               for part in ("prefix", "step") for k in forms}
    if prompt_tokens is not None:
        forms = {"every row": lambda: model.prepare(merge_prompt=False), "merged": model.prepare}
        ab = interleaved({f"{part} {k}": (f, fn) for part, fn in (("prefix", prefix), ("step", step))
                          for k, f in forms.items()}, device, max(iters, 5))
        model.prepare()
        out["prompt_ab"] = {k: stats(v) for k, v in ab.items()}
        out["prompt_ab"]["speedup_vs_every_row"] = {part: ratio_of_rounds(ab[f"{part} every row"], ab[f"{part} merged"])
                                                   for part in ("prefix", "step")}
    if batches:
        engine.release()  # batch_scaling's eager engine sets the model up its own way
        out["batches"] = batch_scaling(model, cfg, device, batches, max(iters, 5))
    med = lambda k: out[k]["median"]  # noqa: E731
    out["speedup_cached_vs_recompute"] = med("core_gen_recompute_ms") / med("core_gen_cached_ms")
    if joint:
        out["speedup_cached_vs_joint"] = med("core_gen_joint_ms") / med("core_gen_cached_ms")
    return out


def batch_scaling(model, cfg: PlannerConfig, device: str, batches: tuple[int, ...], rounds: int) -> dict:
    """Prefix and one step for B requests at once, for every B in `batches`, interleaved rounds on one engine."""
    top = max(batches)
    engine = Engine(model, max_batch_size=top)
    x = cfg.dummy_inputs(batch=top, seed=1, device=device)
    t = cfg.schedule()[0]
    engine.warm_up()

    def calls(b: int):
        state, z_ref, noise = x["state"][:b], x["z_ref"][:b], x["a_t"][:b]
        return (lambda: engine.prefix(state, z_ref, engine.cache),
                lambda: engine.velocity(engine.cache.view(b), noise, t))

    variants, noop = {}, lambda: None
    for b in batches:
        prefix, step = calls(b)
        variants[f"prefix B={b}"], variants[f"step B={b}"] = (noop, prefix), (noop, step)  # the cache: filled
    times = interleaved(variants, device, rounds)
    out = {"rounds": rounds, "by_batch": {}}
    for b in batches:
        row = {k: stats(times[f"{k} B={b}"]) for k in ("prefix", "step")}
        for k in ("prefix", "step"):  # same-round ratios: B x time at B = 1 over time at B
            row[f"{k}_throughput_vs_1"] = statistics.median(
                b * one / many for one, many in zip(times[f"{k} B={batches[0]}"], times[f"{k} B={b}"])) \
                if batches[0] == 1 else None
        core = row["prefix"]["median"] + cfg.num_steps * row["step"]["median"]
        row["core_gen_ms"], row["core_gen_ms_per_vehicle"] = core, core / b
        out["by_batch"][str(b)] = row
    return out


def markdown(cfg: PlannerConfig, device: str, results: list[dict]) -> str:
    lines = [f"# Core generation, preset `{cfg.name}` on {device_name(device)}", "",
             f"DiT {cfg.dit.num_layers} layers of width {cfg.dit.dim}; prefix {cfg.prefix_tokens} tokens, {cfg.action_tokens} action tokens, {cfg.num_steps} Euler steps, "
             "batch 1. Median (std) ms; ratios measured in the same run.", ""]
    lines += [f"Prompt ({r['dtype']}): {r['prompt_tokens']} tokens zero-padded to {cfg.dit.text_len} rows, attended as "
              f"{r['prompt_keys']} keys (the padding merged into one).\n" for r in results
              if r["prompt_tokens"] < cfg.dit.text_len]
    rows = []
    for r in results:
        def ms(k):
            return f"{r[k]['median']:.1f} ({r[k]['std']:.1f})" if k in r else "-"
        rows.append([r["dtype"], ms("prefix_ms"), ms("step_ms"), ms("core_gen_cached_ms"),
                     ms("core_gen_recompute_ms"), ms("core_gen_joint_ms"),
                     f"{r['speedup_cached_vs_recompute']:.2f}x",
                     f"{r['speedup_cached_vs_joint']:.2f}x" if "speedup_cached_vs_joint" in r else "-"])
    lines.append(md_table(["dtype", "prefix", "1 step", "core gen cached", "recompute [S,V_ref,A]",
                           "joint [S,V_ref,A,V_fut]", "cached vs recompute", "cached vs joint"], rows))
    lines += ["", "Against the hardware, same run:", ""]
    rows = [[r["dtype"], f"{r['prefix_tflop']:.3f}", f"{r['prefix_achieved_tflops']:.3f}",
             f"{r['matmul_peak_tflops']:.3f}", f"{r['prefix_fraction_of_peak']:.2f}",
             f"{r['step_bytes'] / 1e6:.1f}", f"{r['bandwidth_gbs']:.1f}", f"{r['step_floor_ms']:.2f}",
             f"{r['step_over_floor']:.2f}x", f"{r['step_compute_floor_ms']:.2f}",
             f"{r['step_over_roofline_floor']:.2f}x"] for r in results]
    lines.append(md_table(["dtype", "prefix TFLOP", "achieved TFLOP/s", "matmul peak TFLOP/s", "fraction",
                           "step MB read", "copy GB/s", "step read floor ms", "step / read floor",
                           "step FLOPs at peak ms", "step / roofline floor"], rows))
    ab = [r for r in results if "fusion_ab" in r]
    if ab:
        lines += ["", "Load-time fusions (the eager engine's default on CPU bf16: qkv+gelu+pack) one by one, interleaved "
                  "rounds on the same model (median ms; speedup = median over rounds of none / this):", ""]
        rows = [[r["dtype"], k, f"{q[f'prefix {k}']['median']:.1f}", f"{q['speedup_vs_none'][f'prefix {k}']:.3f}x",
                 f"{q[f'step {k}']['median']:.2f}", f"{q['speedup_vs_none'][f'step {k}']:.3f}x", q[f"prefix {k}"]["n"]]
                for r in ab for q in [r["fusion_ab"]] for k in FORMS if f"prefix {k}" in q]
        lines.append(md_table(["dtype", "fusions", "prefix ms", "prefix speedup", "step ms", "step speedup",
                               "rounds"], rows))
    merged = [r for r in results if "prompt_ab" in r]
    if merged:
        lines += ["", "A prompt of N tokens zero-padded to text_len: its padding merged into one key against every row "
                  "kept, interleaved rounds on the same model (median ms; speedup = median over rounds of every row / "
                  "merged):", ""]
        rows = [[r["dtype"], r["prompt_tokens"], r["prompt_keys"], part, f"{q[f'{part} every row']['median']:.2f}",
                 f"{q[f'{part} merged']['median']:.2f}", f"{q['speedup_vs_every_row'][part]:.3f}x",
                 q[f"{part} merged"]["n"]] for r in merged for q in [r["prompt_ab"]] for part in ("prefix", "step")]
        lines.append(md_table(["dtype", "prompt tokens", "keys attended", "part", "every row ms", "merged ms",
                               "speedup", "rounds"], rows))
    scaled = [r for r in results if "batches" in r]
    if scaled:
        lines += ["", "Batching across vehicles: B requests in one prefix pass and one step per Euler step (interleaved "
                  "rounds on one engine; median ms; throughput vs B = 1 = median over rounds of B x time at 1 / time "
                  f"at B; core gen = prefix + {cfg.num_steps} steps):", ""]
        rows = []
        for r in scaled:
            for b, q in r["batches"]["by_batch"].items():
                x = lambda k: "-" if q[k] is None else f"{q[k]:.2f}x"  # noqa: E731
                rows.append([r["dtype"], b, f"{q['prefix']['median']:.1f}", x("prefix_throughput_vs_1"),
                             f"{q['step']['median']:.2f}", f"{q['step']['median'] / int(b):.2f}",
                             x("step_throughput_vs_1"), f"{q['core_gen_ms']:.1f}", f"{q['core_gen_ms_per_vehicle']:.1f}",
                             q["prefix"]["n"]])
        lines.append(md_table(["dtype", "B", "prefix ms", "prefix throughput", "step ms", "step ms per vehicle",
                               "step throughput", "core gen ms", "core gen ms per vehicle", "rounds"], rows))
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--dtypes", default="bfloat16,float32")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--no-joint", action="store_true", help="skip the joint path (no video branch is built)")
    p.add_argument("--engine", default="eager", choices=ENGINES, help="engine of the cached path")
    p.add_argument("--fusion-ab", action="store_true", help="also time the load-time fusions one by one (eager)")
    p.add_argument("--batches", default="", help="comma list of batch sizes to time the prefix and a step at "
                   "(batching across vehicles), e.g. 1,2,4")
    p.add_argument("--prompt-tokens", type=int, default=None, help="a prompt of this many tokens zero-padded to "
                   "text_len (default: every row filled), and its merged padding A/B")
    p.add_argument("--layers", type=int, default=None, help="override the preset's DiT layers (per-layer ratios "
                   "at full widths; figures then describe that many layers)")
    add_output_flags(p)
    p.add_argument("--name", default=None, help="result file name (default core-<device>-<preset>)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = preset(args.preset)
    if args.layers:
        cfg = cfg.replace(dit=dataclasses.replace(cfg.dit, num_layers=args.layers))
    if args.prompt_tokens is not None and not 1 <= args.prompt_tokens <= cfg.dit.text_len:
        p.error(f"--prompt-tokens: 1 to {cfg.dit.text_len} (the preset's text_len)")
    results = []
    for name in args.dtypes.split(","):
        log.info("preset %s dtype %s on %s", cfg.name, name, args.device)
        results.append(bench_dtype(cfg, name, args.device, not args.no_joint, args.warmup, args.iters, args.engine,
                                   args.fusion_ab, tuple(int(b) for b in args.batches.split(",") if b),
                                   args.prompt_tokens))
        log.info(json.dumps(results[-1]))
    payload = {"preset": cfg.name, "device": device_name(args.device), "results": results}
    layers = f"-{args.layers}layers" if args.layers else ""  # never overwrite the whole model's figures
    name = args.name or f"core-{device_slug(args.device)}-{cfg.name}{layers}"
    md = markdown(cfg, args.device, results)
    write_results(name, payload, md, args)
    print(md)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
