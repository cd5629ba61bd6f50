"""Latency of the paper's three inference paths (action-only, joint action-video, w/o mask), stage by stage,
beside the paper's tables and the hardware floor measured in the same run.

The harness is `planner_service.bench` (so the installed `planner-service bench` runs it from anywhere); see its
docstring for what is measured and how. Results go to benchmarks/results/<device>-<preset>.{json,md}; the last
line printed is one JSON object.

    python benchmarks/latency.py --preset small --warmup 1 --samples 5
    python benchmarks/latency.py --preset wan2.2-ti2v-5b --paths action --warmup 1 --samples 3
"""

from pathlib import Path

from planner_service.bench import main

if __name__ == "__main__":
    main(["--out", str(Path(__file__).resolve().parent / "results"), *__import__("sys").argv[1:]])
