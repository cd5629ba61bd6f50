"""Latency harness: the paper's three inference paths and the served imagine path timed stage by stage, beside the
paper and the hardware floor.

What it measures, from preprocessed inputs (uint8 mosaics + raw ego states on the host) to each path's outputs,
batch `--batch`, `--warmup` runs excluded, `--samples` runs kept, on the planner's stage clock (CUDA events
between stages on a GPU, one synchronize at the end of a run; `time.perf_counter` on a CPU):
1. action-only, deployed ("Ours"): `Planner.plan` itself with the engine the service runs (`--engine`), its
   own stage timings; so the figures are the service's model stages;
2. joint action-video with the action-centered mask, future video denoised alongside and decoded;
3. w/o mask ("Ours (w/o mask)"): full attention over the joint sequence, decoding excluded, as in the paper;
4. imagine, what POST /v1/imagine serves: `Planner.plan(..., imagine=...)` on the action path's planner over a
   two-branch model, its own stage timings (core_gen: the deployed steps and the joint masked pass; vae_dec: the
   decode of the imagined views), beside the joint path.
Stages use the paper's vocabulary (docs/design.md#stage-vocabulary): vis_enc, core_gen, other, vae_dec (paths 2 and 4
only), total. Each stage is held against its floor: FLOPs (reference/wan22.md section 4) over a matmul peak and the
bytes it must read over a copy bandwidth, both measured in the same run.

Modules: `clock` (device names, statistics, ceilings; the stage clock is `planner_service.clock`), `work` (the
FLOP/byte model and floors), `paths` (the model builder and the four paths), `report` (paper figures, tables,
plot), `cli` (flags, the run, result files written only with `--save` or `--out`).

    planner-service bench --preset small --warmup 1 --samples 5
    python -m benchmarks.latency --preset wan2.2-ti2v-5b --paths action --warmup 1 --samples 3 --save
"""

from planner_service.bench.cli import main, parser, run  # noqa: F401
