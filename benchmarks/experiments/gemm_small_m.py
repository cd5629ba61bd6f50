"""An action step's float32 GEMMs on CPU, four kernels side by side: torch's `F.linear` (MKL), oneDNN's GEMM on the
plain weight (`kernels.linear.small_m_onednn`), the hand-written kernel (`kernels.cpu.linear`, what `KernelLinear`
serves with on AVX2), and the same kernel on the weight in bf16 (what the block kernel reads where a bf16 checkpoint
is served in float32: `kernels.hold_bf16`). The weights are bf16 values, as such a checkpoint's; the two hand-written forms
give the same bits (checked here too).

What it measures: the DiT's Linear shapes at the 5B, small and demo widths at a few rows (12: one vehicle's action
tokens; 24 and 48: batches of 2 and 4), each weight read from memory as in a step (the calls rotate over copies
that together exceed the caches), interleaved rounds, the median per kernel; GFLOP/s, GB/s of weight read, and each
kernel's time over the kernel's. The float32 matmul peak and the copy bandwidth are measured in the same run, so
each shape's floor, max(FLOPs / peak, weight bytes / bandwidth), sits beside it (for the bf16 weights, at 2 bytes a
weight).

    python -m benchmarks.experiments.gemm_small_m --save --name gemm-small-m-cpu-avx2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F

from benchmarks.common import (
    add_output_flags, device_name, matmul_peak_flops, md_table, memory_bandwidth, write_results)

from planner_service.kernels import build, cpu

SHAPES = {"5B": ((3072, 3072), (14336, 3072), (3072, 14336)),
          "small": ((1024, 1024), (4096, 1024), (1024, 4096)),
          "demo": ((256, 256), (1024, 256), (256, 1024))}  # (out, in) = (N, K)
ROTATE_BYTES = 256 << 20  # weight copies per shape: past the 32 MiB L3, as a step's weights are


BF16 = "kernel on bf16 weights"


def kernels(bf16: dict) -> dict:
    """name -> fn(x, w, b); bf16: id(w) -> w in bf16, filled per shape."""
    out = {"mkl": F.linear,
           "onednn": lambda x, w, b: torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")}
    if build.available():
        out["kernel"] = cpu.linear
        out[BF16] = lambda x, w, b: cpu.linear(x, bf16[id(w)], b)
    return out


def time_shape(fns: dict, bf16: dict, rows: int, n: int, k: int, rounds: int) -> dict:
    copies = max(2, ROTATE_BYTES // (n * k * 4) + 1)
    g = torch.Generator().manual_seed(n * k + rows)
    ws = [(torch.randn(n, k, generator=g) / k ** 0.5).bfloat16().float() for _ in range(copies)]
    bf16.clear()
    if BF16 in fns:
        bf16.update({id(w): w.bfloat16() for w in ws})
    bs = [torch.randn(n, generator=g) for _ in range(copies)]
    x = torch.randn(rows, k, generator=g)
    calls = max(copies, int(1e9 // (n * k * 4)))  # ~1 GB of weight per timing
    ref = F.linear(x.double(), ws[0].double(), bs[0].double())
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(rounds):
        for name in (list(fns) if r % 2 == 0 else list(fns)[::-1]):
            fn = fns[name]
            fn(x, ws[0], bs[0])
            t = time.perf_counter()
            for i in range(calls):
                fn(x, ws[i % copies], bs[i % copies])
            times[name].append((time.perf_counter() - t) / calls * 1e3)
    row = {"rows": rows, "out": n, "in": k, "weight_mb": n * k * 4 / 1e6, "gflop": 2 * rows * n * k / 1e9}
    for name, fn in fns.items():
        ms = statistics.median(times[name])
        row[name] = {"ms": ms, "gflops": row["gflop"] / ms * 1e3,
                     "gbs": row["weight_mb"] / ms / (2 if name == BF16 else 1),
                     "max_abs_err": (fn(x, ws[0], bs[0]).double() - ref).abs().max().item()}
    if BF16 in fns:
        row["bf16_bitwise"] = torch.equal(fns[BF16](x, ws[0], bs[0]), fns["kernel"](x, ws[0], bs[0]))
    return row


@torch.inference_mode()
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", default="12,24,48")
    p.add_argument("--widths", default="5B,small,demo")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--name", default="gemm-small-m-cpu", help="results file stem (say where it ran)")
    add_output_flags(p)
    args = p.parse_args(argv)
    bf16: dict = {}
    fns = kernels(bf16)
    peak = matmul_peak_flops("cpu", torch.float32)
    bw = memory_bandwidth("cpu")
    out = []
    for width in args.widths.split(","):
        for n, k in SHAPES[width]:
            for rows in (int(r) for r in args.rows.split(",")):
                row = time_shape(fns, bf16, rows, n, k, args.rounds)
                row["width"] = width
                row["floor_ms"] = max(row["gflop"] * 1e9 / peak, row["weight_mb"] * 1e6 / bw) * 1e3
                row["bf16_floor_ms"] = max(row["gflop"] * 1e9 / peak, row["weight_mb"] / 2 * 1e6 / bw) * 1e3
                out.append(row)
                print(json.dumps(row), flush=True)
    peak_after, bw_after = matmul_peak_flops("cpu", torch.float32), memory_bandwidth("cpu")
    result = {"device": device_name("cpu"), "threads": torch.get_num_threads(), "kernel": "kernel" in fns,
              "cpu_capability": torch.backends.cpu.get_cpu_capability(), "rounds": args.rounds,
              "matmul_peak_tflops": [peak / 1e12, peak_after / 1e12], "copy_gbs": [bw / 1e9, bw_after / 1e9],
              "results": out}
    names = list(fns)
    best = names[-1]
    floor = "bf16_floor_ms" if best == BF16 else "floor_ms"
    table = md_table(
        ["widths", "weight (out x in)", "rows", *(f"{n} ms" for n in names), *(f"{n} GFLOP/s" for n in names),
         f"{best} GB/s", *(f"{n} / {best}" for n in names[:-1]), f"{best} / floor"],
        [[r["width"], f"{r['out']}x{r['in']}", r["rows"], *(f"{r[n]['ms']:.3f}" for n in names),
          *(f"{r[n]['gflops']:.0f}" for n in names), f"{r[best]['gbs']:.1f}",
          *(f"{r[n]['ms'] / r[best]['ms']:.2f}x" for n in names[:-1]), f"{r[best]['ms'] / r[floor]:.2f}x"]
         for r in out])
    bitwise = [r["bf16_bitwise"] for r in out if "bf16_bitwise" in r]
    md = "\n".join([
        f"# An action step's float32 GEMMs, {len(names)} kernels, {device_name('cpu')}", "",
        f"torch's CPU capability: {result['cpu_capability']}. Median of {args.rounds} interleaved rounds per kernel; "
        "each weight read from memory as in a step (calls rotate over copies past the caches). Float32 matmul peak "
        f"{peak / 1e9:.0f} / {peak_after / 1e9:.0f} GFLOP/s and copy bandwidth {bw / 1e9:.1f} / {bw_after / 1e9:.1f} "
        "GB/s, measured before / after; the floor uses the values before.", "", table, "",
        "Largest error against the float64 product, per kernel: " + ", ".join(
            f"{n} {max(r[n]['max_abs_err'] for r in out):.1e}" for n in names) + "."
        + (f" The kernel on bf16 weights gives the kernel's bits at {sum(bitwise)} of {len(bitwise)} shapes; its floor"
           " counts 2 bytes a weight." if bitwise else ""), "",
        "Command: `python -m benchmarks.experiments.gemm_small_m" + (f" --rows {args.rows}" if args.rows != "12,24,48" else "")
        + (f" --widths {args.widths}" if args.widths != "5B,small,demo" else "")
        + f" --rounds {args.rounds} --save --name {args.name}`"])
    write_results(args.name, result, md, args)
    print(md)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
