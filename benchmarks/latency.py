"""Latency of the paper's three inference paths (action-only, joint action-video, w/o mask) and imagine (what
POST /v1/imagine serves), stage by stage,
beside the paper's tables and the hardware floor measured in the same run.

The harness is `planner_service.bench` (so the installed `planner-service bench` runs it from anywhere); see its
docstring for what is measured and how. The action-only path is `Planner.plan` with the service's engine
(`--engine eager|compile|cuda-graph`). Results go to benchmarks/results/<device>-<preset>.{json,md} with
`--save` (or to `--out DIR`); the last line printed is one JSON object.

    python -m benchmarks.latency --preset small --warmup 1 --samples 5
    python -m benchmarks.latency --preset wan2.2-ti2v-5b --paths action --warmup 1 --samples 3 --save
"""

import sys

from planner_service.bench import main

if __name__ == "__main__":
    main(sys.argv[1:])
