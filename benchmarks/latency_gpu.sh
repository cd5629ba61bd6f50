#!/usr/bin/env bash
# The latency tables on one GPU, as one prepared run: wan2.2-ti2v-5b with seeded random weights, bf16, batch 1,
# 5 warm-up + 30 samples per path (the paper's protocol), all three paths, then the action path again with each
# engine (CUDA graph, torch.compile, both) on the same model. Tables are rewritten after every path, so a run cut
# short keeps what it measured. Expected wall time on an H100: ~1 min build, ~1-4 min compile, ~1 min timing.
#
#   OUT=/some/dir bash benchmarks/latency_gpu.sh        # default OUT=benchmarks/results
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-benchmarks/results}"
PY="${PY:-python}"
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit --format=csv > "$OUT/gpu-info.csv" || true
"$PY" benchmarks/latency.py --preset wan2.2-ti2v-5b --device cuda --dtype bfloat16 --warmup 5 --samples 30 \
  --engines graph,compile,compile+graph --out "$OUT" --plot 2>&1 | tee "$OUT/latency-gpu.log"
