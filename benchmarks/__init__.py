"""The project's benchmarks, run from the repository root as `python -m benchmarks.<name>` (`--help` for each).

The user-facing suite lives here (latency, core, vae, preprocess, service_plan, plan_memory, load_memory, load, soak,
faults, hostile, scale, peer); shared helpers are in `benchmarks.common`. One-off A/Bs and ablations are in
`benchmarks.experiments`. Results, written only with `--save`, go to `benchmarks/results/` (see its index.md).
"""
