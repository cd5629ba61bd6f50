"""Peak resident memory of loading a checkpoint, against the bytes of the weights it loads.

What it measures: a sharded `small` checkpoint (seeded random weights) is loaded into bfloat16 for serving,
each case in a fresh subprocess that reports its own peak RSS (VmHWM from /proc/self/status; ru_maxrss is reported beside it):
- bare: python + `import torch`, nothing loaded (the process floor; the checkpoint module and the model
  code add a few MiB more, reported as bare_with_module and counted against the loader);
- full-fp32 -> bf16: the training form (both branches, float32 on disk) loaded action-only into bf16, so the
  video branch is stripped in memory and every kept tensor is converted (read one tensor at a time);
- deploy-bf16 -> bf16: the stripped bf16 deploy checkpoint, loaded zero-copy from the memory-mapped shards;
- deploy-bf16 -> float32: the same checkpoint for a float32 model, as a CPU without native bf16 serves it, with its
  block weights held in bf16 (`hold_bf16`, the planner's load: `kernels.hold_bf16`) and widened (everything float32).
Every case verifies SHA-256 against the manifest and then touches every page of every loaded tensor, so
memory-mapped weights are counted as resident. `model.prepare()` (text K/V, RoPE tables) is reported apart.
Goal: peak <= bare + 1.25 x loaded weights' bytes, i.e. overhead ratio (peak - bare) / weights <= 1.25.
Load wall time is reported too (one cold-ish run each; files were just written, so the page cache is warm).

Run: .venv/bin/python -m benchmarks.load_memory
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.common import add_output_flags, md_table, result_name, write_results

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, resource, sys, time
import torch

def peak_mib():
    # VmHWM: this process image's peak RSS. (ru_maxrss would also do here, the parent stays small, but Linux
    # carries it over from the forking parent across exec.)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024  # KiB

path, mode = sys.argv[1], sys.argv[2]
out = {"bare_mib": peak_mib()}  # python + torch
from planner_service.checkpoint import load_checkpoint, make_demo_checkpoint, strip_checkpoint
out["bare_with_module_mib"] = peak_mib()
if mode == "make":
    preset, shard_mb = sys.argv[3], int(sys.argv[4])
    make_demo_checkpoint(f"{path}/full", preset=preset, seed=0, shard_bytes=shard_mb << 20)
    strip_checkpoint(f"{path}/full", f"{path}/deploy", dtype="bf16")
if mode == "load":
    dtype, hold = sys.argv[3], sys.argv[4] == "hold"
    t0 = time.perf_counter()
    model, info = load_checkpoint(path, dtype=dtype, branches=("action",), verify=True, prepare=False, hold_bf16=hold)
    out["load_s"] = time.perf_counter() - t0
    sd = model.state_dict()
    for t in sd.values():  # touch every page so memory-mapped weights count as resident
        flat = t.reshape(-1).view(torch.uint8)
        int(flat[::4096].sum())
    out["weights_bytes"] = sum(t.nbytes for t in sd.values())
    out["dtypes"] = sorted({str(t.dtype) for t in sd.values()})
    out["peak_load_mib"] = peak_mib()
    model.prepare()
    out["peak_prepare_mib"] = peak_mib()
    out["ru_maxrss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def run_child(path: Path, mode: str, *extra: str) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, str(path), mode, *extra], cwd=ROOT, capture_output=True,
                         text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--shard-mb", type=int, default=128)
    parser.add_argument("--name", default=None, help="results file stem (default load-memory-<machine>-<preset>)")
    add_output_flags(parser)
    args = parser.parse_args()

    import torch

    work = Path(tempfile.mkdtemp(prefix="load-memory-"))
    try:
        # Written by a child too, so this process stays small (its peak would leak into the children's ru_maxrss).
        run_child(work, "make", args.preset, str(args.shard_mb))
        full_bytes = sum(p.stat().st_size for p in (work / "full").glob("*.safetensors"))
        files = lambda p: len(list(p.glob("model-*.safetensors")))  # noqa: E731
        bare = run_child(work / "full", "bare")
        cases = {"full-fp32 -> bf16": run_child(work / "full", "load", "bfloat16", "-"),
                 "deploy-bf16 -> bf16": run_child(work / "deploy", "load", "bfloat16", "-"),
                 "deploy-bf16 -> float32, block weights held in bf16": run_child(work / "deploy", "load", "float32",
                                                                                 "hold"),
                 "deploy-bf16 -> float32, widened": run_child(work / "deploy", "load", "float32", "-")}
        shards = {name: files(work / ("full" if name.startswith("full") else "deploy")) for name in cases}
    finally:
        shutil.rmtree(work, ignore_errors=True)

    mib = 2**20
    rows, results = [], {}
    for name, c in cases.items():
        weights_mib = c["weights_bytes"] / mib
        ratio = (c["peak_load_mib"] - bare["bare_mib"]) / weights_mib
        results[name] = {
            **c, "shards": shards[name], "weights_mib": weights_mib, "overhead_ratio": ratio,
            "goal_ratio": 1.25, "meets_goal": ratio <= 1.25,
        }
        rows.append([name, shards[name], "+".join(d.removeprefix("torch.") for d in c["dtypes"]), f"{weights_mib:.0f}", f"{bare['bare_mib']:.0f}", f"{c['peak_load_mib']:.0f}",
                     f"{ratio:.3f}", f"{c['peak_prepare_mib']:.0f}", f"{c['load_s']:.2f}"])
    payload = {
        "preset": args.preset, "checkpoint_bytes_on_disk_full": full_bytes, "shard_mb": args.shard_mb,
        "bare_mib": bare["bare_mib"], "bare_with_module_mib": bare["bare_with_module_mib"], "cases": results, "threads": torch.get_num_threads(),
        "method": "subprocess per case, peak RSS = /proc/self/status VmHWM; every loaded page touched",
    }
    name = args.name or result_name("load-memory", "cpu", args.preset)
    md = "\n".join([
        f"# Peak RSS of loading a sharded `{args.preset}` checkpoint for serving (CPU)",
        "",
        "Each case runs in a fresh process; `bare` is python + `import torch`. Ratio = "
        "(peak - bare) / loaded weights' bytes; goal <= 1.25. Hashes verified; every loaded page touched.",
        "",
        md_table(["case", "shards", "dtypes", "weights MiB", "bare MiB", "peak MiB", "ratio", "peak after prepare MiB",
                  "load s"], rows),
        "", f"Command: `python -m benchmarks.load_memory --preset {args.preset} --save --name {name}`",
    ])
    write_results(name, payload, md, args)
    return payload


if __name__ == "__main__":
    print(json.dumps(main()))
