"""One bf16 GEMM on CPU with its weight dense (`F.linear`) and packed once in oneDNN's layout (`pack_linear`).

What it measures: the DiT's Linear shapes at the small and 5B widths, at an action step's 12 rows and the prefix's
1180 rows, best of --repeats runs of --iters calls each, both forms in the same run; the weight bytes read per
second at 12 rows. The packed form is what the eager engine serves on CPU (`kernels.install`'s `pack`). The last line
printed is one JSON object; results are written with --save (or --out DIR).

    python -m benchmarks.experiments.gemm_pack --save
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results

from planner_service.kernels.linear import KernelLinear, pack_linear

SHAPES = ((1024, 1024), (4096, 1024), (1024, 4096), (3072, 3072), (9216, 3072), (14336, 3072), (3072, 14336))


def best_ms(fn, iters: int, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(iters):
            fn()
        best = min(best, (time.perf_counter() - t) / iters * 1e3)
    return best


@torch.inference_mode()
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", default="12,1180")
    p.add_argument("--repeats", type=int, default=3)
    add_output_flags(p)
    args = p.parse_args(argv)
    rows = [int(r) for r in args.rows.split(",")]
    out = []
    for n_out, n_in in SHAPES:
        dense = KernelLinear(n_in, n_out).to(torch.bfloat16)
        packed = KernelLinear(n_in, n_out).to(torch.bfloat16)
        packed.load_state_dict(dense.state_dict())
        pack_linear(packed)
        for m in rows:
            x = torch.randn(1, m, n_in, dtype=torch.bfloat16)
            iters = max(2, int(2e8 / (m * n_in * n_out + 1e7)))
            ms_dense = best_ms(lambda: dense(x), iters, args.repeats)
            ms_packed = best_ms(lambda: packed(x), iters, args.repeats)
            out.append({"out": n_out, "in": n_in, "rows": m, "dense_ms": ms_dense, "packed_ms": ms_packed,
                        "speedup": ms_dense / ms_packed, "weight_mb": n_out * n_in * 2 / 1e6})
    result = {"device": device_name("cpu"), "threads": torch.get_num_threads(), "results": out}
    table = md_table(["weight (out x in)", "rows", "dense ms", "packed ms", "speedup", "GB/s dense / packed"],
                     [[f"{r['out']}x{r['in']}", r["rows"], f"{r['dense_ms']:.3f}", f"{r['packed_ms']:.3f}",
                       f"{r['speedup']:.2f}x", f"{r['weight_mb'] / r['dense_ms']:.1f} / {r['weight_mb'] / r['packed_ms']:.1f}"]
                      for r in out])
    md = "\n".join([f"# bf16 GEMM, dense vs packed weight, {device_name('cpu')}", "",
                    f"Best of {args.repeats} runs per form, same run; GB/s = weight bytes / time (the same weight "
                    "every call, so part of it may stay in cache).", "", table, "",
                    "Command: `python -m benchmarks.experiments.gemm_pack --save`"])
    write_results(result_name("gemm-pack", "cpu", "bfloat16"), result, md, args)
    print(md)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
