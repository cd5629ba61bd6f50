#!/usr/bin/env bash
# The one prepared GPU run: every check and timing that needs a GPU, in about 8 minutes on an H100.
#   1. the latency tables: wan2.2-ti2v-5b with seeded random weights, bf16, batch 1, 5 warm-up + 30 samples per
#      path (the paper's protocol), all three paths; the action path (Planner.plan, the service's code) with the
#      engine eager, then again with compile and cuda-graph on the same model, each self-checked against the
#      eager reference sampler first (their set-up time reported apart);
#   2. memory over 200 plans with the cuda-graph engine: CUDA allocator and RSS flat, the K/V cache one storage;
#   3. a real service plan: `planner-service serve` with PLANNER_ENGINE=cuda-graph on a 5B bf16 checkpoint,
#      30 posted /v1/plan requests, their model stages beside the bench action path on the same checkpoint;
#   4. the engine's load-time fusions (fused q/k/v GEMM, on by default; the GELU fusion is CPU-only) against
#      none, prefix and step interleaved (core.py --fusion-ab), batching across vehicles (the prefix and a step
#      at B = 1, 2, 4: core.py --batches), and the VAE encode against the revision before the channels-last
#      norm/attention changes (vae_ab.py: both sides on CUDA, same weights).
# Each step has its own time limit and a failed step does not stop the next; tables are written after every path.
#
#   OUT=/some/dir bash benchmarks/latency_gpu.sh        # default OUT=benchmarks/results
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-benchmarks/results}"
PY="${PY:-python}"
CKPT="${CKPT:-/tmp/planner-ckpt-5b}"
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit --format=csv > "$OUT/gpu-info.csv" || true
status=0
step() {  # step NAME SECONDS CMD...: run with a time limit, log to $OUT/NAME.log, remember a failure
  local name=$1 limit=$2; shift 2
  echo "== $name (limit ${limit}s)"
  timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  [ "$rc" -eq 0 ] || { echo "== $name failed ($rc)"; status=1; }
}
step latency-gpu 300 "$PY" benchmarks/latency.py --preset wan2.2-ti2v-5b --device cuda --dtype bfloat16 \
  --warmup 5 --samples 30 --engine eager --engines compile,cuda-graph --out "$OUT" --plot
step plan-memory-gpu 90 "$PY" benchmarks/plan_memory.py --preset wan2.2-ti2v-5b --device cuda --dtype bfloat16 \
  --engine cuda-graph --plans 200 --every 20 --out "$OUT"
[ -f "$CKPT/manifest.json" ] || step make-checkpoint 120 "$PY" -m planner_service.cli make-demo \
  --preset wan2.2-ti2v-5b --dtype bf16 "$CKPT"
step service-plan-gpu 180 "$PY" benchmarks/service_plan.py --checkpoint "$CKPT" --device cuda --dtype bfloat16 \
  --engine cuda-graph --warmup 5 --requests 30 --out "$OUT"
step core-fusion-gpu 150 "$PY" benchmarks/core.py --preset wan2.2-ti2v-5b --device cuda --dtypes bfloat16 \
  --no-joint --fusion-ab --batches 1,2,4 --iters 10 --out "$OUT" --name core-gpu-fusion
step vae-ab-gpu 120 "$PY" -m benchmarks.vae_ab --preset wan2.2-ti2v-5b --device cuda --base a8447c6~1 \
  --variants base,new --rounds 10 --warmup 3 --out "$OUT" --name vae-ab-gpu
exit $status
