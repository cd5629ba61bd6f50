"""One-off A/Bs and ablations, kept so their results can be re-run: `python -m benchmarks.experiments.<name>`.

They are not part of the user-facing suite; their results are under `benchmarks/results/experiments/`.
"""
