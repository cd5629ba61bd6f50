"""Memory over many plans: after warm-up a plan allocates no new cache tensor, so resident memory stays flat.

What it measures: a `Planner` (a checkpoint, default the embedded demo, or a preset with seeded random weights)
with the engine and max batch size the service would run, warmed up, then `--plans` plans (default 200) of
batch `--batch`, on the planner's own code path. Every `--every` plans it records the process RSS
(/proc/self/statm), on CUDA the allocator's allocated / reserved bytes and its count of allocations, and
whether the engine's K/V cache is still the same storage (its data_ptr). It reports the RSS trend (the
least-squares slope over all samples after warm-up, KiB a plan), the peak RSS of the first and the second half
of the run (a leak raises the second; the allocator's arenas growing and trimming around the VAE's per-plan
temporaries only oscillate between the same bounds), and the growth from the first sample to the last. The last line printed is one JSON object; results are written with --save (or --out DIR).

    python -m benchmarks.plan_memory                              # the demo on CPU, 200 plans
    python -m benchmarks.plan_memory --plans 20 --every 5         # a short smoke run
    python -m benchmarks.plan_memory --preset wan2.2-ti2v-5b --device cuda --engine cuda-graph --save
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time

import torch

from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results

from planner_service.config import DTYPE_ALIASES, DTYPE_NAMES, ENGINES, preset
from planner_service.planner import Planner

log = logging.getLogger("bench.plan_memory")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def sample(planner: Planner, i: int) -> dict:
    out = {"plan": i, "rss_mib": rss_mib(), "cache_ptr": planner.engine.cache.k.data_ptr()}
    if planner.device.type == "cuda":
        s = torch.cuda.memory_stats(planner.device)
        out.update(allocated_mib=s["allocated_bytes.all.current"] / 2**20,
                   reserved_mib=s["reserved_bytes.all.current"] / 2**20, allocations=s["allocation.all.allocated"])
    return out


def build(args) -> Planner:
    if args.preset:
        from planner_service.model.seeded import seeded_model

        cfg = preset(args.preset)
        model = seeded_model(cfg, branches=("action",), dtype=args.dtype or cfg.dtype, device=args.device)
        return Planner(model, cfg, engine=args.engine, max_batch_size=args.batch)
    from planner_service.checkpoint import default_checkpoint_dir

    return Planner.from_checkpoint(args.checkpoint or default_checkpoint_dir(), args.device, args.dtype,
                                   engine=args.engine, max_batch_size=args.batch)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", default=None, help="checkpoint dir (default: the embedded demo)")
    src.add_argument("--preset", default=None, help="seeded random weights of this preset instead")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, choices=[*DTYPE_NAMES, *DTYPE_ALIASES])
    p.add_argument("--engine", default="eager", choices=ENGINES)
    p.add_argument("--batch", type=int, default=1, help="requests per plan (and the engine's max batch size)")
    p.add_argument("--plans", type=int, default=200)
    p.add_argument("--every", type=int, default=1, help="sample memory every this many plans")
    p.add_argument("--warmup", type=int, default=3)
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    planner = build(args)
    t0 = time.perf_counter()
    planner.warm_up(args.warmup, (args.batch,))
    warm_s = time.perf_counter() - t0
    x = planner.cfg.dummy_inputs(batch=args.batch, seed=1)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    samples = [sample(planner, 0)]
    totals = []
    for i in range(1, args.plans + 1):
        totals.append(planner.plan(mosaics, ego, list(range(i, i + args.batch)))[0].timing_ms["total"])
        if i % args.every == 0 or i == args.plans:
            samples.append(sample(planner, i))
            log.info(json.dumps(samples[-1]))
    first, last = samples[0], samples[-1]
    xs, ys = [s["plan"] for s in samples], [s["rss_mib"] for s in samples]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / max(sum((x - mx) ** 2 for x in xs), 1e-9)
    half = len(samples) // 2
    payload = {
        "device": device_name(planner.device), "model": planner.card()["name"], "dtype": planner.dtype_name,
        "engine": planner.engine.mode, "batch": args.batch, "plans": args.plans, "warmup_s": warm_s,
        "engine_cache_mib": planner.engine.cache_bytes() / 2**20,
        "cache_same_storage": all(s["cache_ptr"] == first["cache_ptr"] for s in samples),
        "rss_growth_mib": last["rss_mib"] - first["rss_mib"],
        "rss_growth_per_plan_kib": (last["rss_mib"] - first["rss_mib"]) * 1024 / max(args.plans, 1),
        "rss_slope_kib_per_plan": slope * 1024, "rss_min_mib": min(ys), "rss_max_mib": max(ys),
        "rss_peak_first_half_mib": max(ys[:half] or ys), "rss_peak_second_half_mib": max(ys[half:]),
        "median_total_ms": sorted(totals)[len(totals) // 2], "samples": samples,
    }
    if "allocated_mib" in first:
        payload["allocated_growth_mib"] = last["allocated_mib"] - first["allocated_mib"]
        payload["reserved_growth_mib"] = last["reserved_mib"] - first["reserved_mib"]
        payload["allocations_per_plan"] = (last["allocations"] - first["allocations"]) / max(args.plans, 1)
    cols = ["plan", "rss_mib", "allocated_mib", "reserved_mib", "allocations"]
    rows = [[s["plan"], *(f"{s[c]:.1f}" if isinstance(s.get(c), float) else s.get(c, "-") for c in cols[1:])]
            for s in samples]
    stride = max(1, len(rows) // 20)  # about 20 rows in the table, the last sample always among them
    shown = rows[::stride] + ([rows[-1]] if (len(rows) - 1) % stride else [])
    md = "\n".join([
        f"# Memory over {args.plans} plans: `{payload['model']}` ({payload['dtype']}, engine {payload['engine']}, "
        f"batch {args.batch}) on {payload['device']}", "",
        f"Engine K/V cache {payload['engine_cache_mib']:.1f} MiB, allocated once; same storage after every plan: "
        f"{payload['cache_same_storage']}. RSS after warm-up, sampled every {args.every} plan(s): trend "
        f"{payload['rss_slope_kib_per_plan']:+.1f} KiB a plan (least squares), between {min(ys):.1f} and "
        f"{max(ys):.1f} MiB; peak {payload['rss_peak_first_half_mib']:.1f} MiB in the first half of the run, "
        f"{payload['rss_peak_second_half_mib']:.1f} MiB in the second; last minus first "
        f"{payload['rss_growth_mib']:+.1f} MiB. Median plan {payload['median_total_ms']:.1f} ms.",
        "", md_table(cols, shown)])
    write_results(result_name("plan-memory", planner.device, planner.cfg.name, planner.dtype_name,
                              planner.engine.mode), payload, md,
                  args)
    print(md)
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
