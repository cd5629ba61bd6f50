"""Plan latency A/B: `planner-service bench` of a git revision against the working tree, runs alternating.

What it measures: the harness's action path (`Planner.plan`, the service's code) per stage, run --runs times for
each side in alternation (base, new, new, base, ...) on the same machine, the same checkpoint or preset and the
same flags, so a shared machine's load falls on both sides alike. The base side is `git archive <rev>` of
planner_service/ and benchmarks/ in a temporary folder, run with the same interpreter. Reported per side and
stage: the median over runs of each run's stage median; the speedup is the median over alternation pairs of
base / new. Each harness run excludes its own warm-up. The last line printed is one JSON object.

    python -m benchmarks.experiments.plan_ab --base 97682d8 --runs 3 -- --checkpoint weights/demo --warmup 3 --samples 20
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.common import add_output_flags, md_table, write_results

ROOT = Path(__file__).resolve().parents[2]
STAGES = ("vis_enc", "core_gen", "other", "total")


def checkout(rev: str) -> Path:
    folder = Path(tempfile.mkdtemp(prefix="plan-ab-"))
    archive = subprocess.run(["git", "archive", rev, "planner_service", "benchmarks"], cwd=ROOT, check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    for shared in ("weights",):  # relative paths in the flags (weights/demo) work on both sides
        if (ROOT / shared).exists():
            (folder / shared).symlink_to(ROOT / shared)
    return folder


def bench(root: Path, flags: list[str]) -> dict:
    """One harness run from `root` (cwd and PYTHONPATH, so its planner_service is the one imported: `-m` puts
    the cwd first on the import path); the stage stats of the action path."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    code = ("import sys, planner_service; print('planner_service from', planner_service.__file__, file=sys.stderr); "
            "from planner_service.bench.cli import main; main(sys.argv[1:])")
    proc = subprocess.run([sys.executable, "-c", code, "--paths", "action", *flags], cwd=root, env=env, check=True,
                          capture_output=True, text=True)
    imported = next(line for line in proc.stderr.splitlines() if line.startswith("planner_service from"))
    if not imported.split(" from ", 1)[1].startswith(str(root)):
        raise SystemExit(f"expected planner_service under {root}, got {imported}")
    out = proc.stdout
    result = json.loads(out.strip().splitlines()[-1])
    return {"stages": result["paths"]["action"]["stages"], "floor": result["paths"]["action"]["floor"],
            "ceilings": result["ceilings"], "source": result.get("source")}


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    flags = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--base", required=True, help="git revision of the base side")
    p.add_argument("--runs", type=int, default=3, help="harness runs per side")
    p.add_argument("--name", default="plan-ab", help="results file stem")
    add_output_flags(p)
    args = p.parse_args(own)
    base_root = checkout(args.base)
    runs: dict[str, list[dict]] = {"base": [], "new": []}
    for i in range(args.runs):
        for side in (("base", "new") if i % 2 == 0 else ("new", "base")):
            runs[side].append(bench(base_root if side == "base" else ROOT, flags))
            print(side, {s: round(runs[side][-1]["stages"][s]["median"], 1) for s in STAGES}, file=sys.stderr)
    med = {side: {s: statistics.median(r["stages"][s]["median"] for r in rs) for s in STAGES}
           for side, rs in runs.items()}
    speedup = {s: statistics.median(b["stages"][s]["median"] / n["stages"][s]["median"]
                                    for b, n in zip(runs["base"], runs["new"])) for s in STAGES}
    floor_frac = {side: {s: statistics.median(r["floor"][s]["fraction_of_limit"] for r in rs)
                         for s in ("vis_enc", "core_gen", "total")} for side, rs in runs.items()}
    payload = {"base": args.base, "flags": flags, "runs": args.runs, "median_ms": med, "speedup_base_over_new": speedup,
               "floor_over_measured": floor_frac, "raw": runs}
    rows = [[s, f"{med['base'][s]:.1f}", f"{med['new'][s]:.1f}", f"{speedup[s]:.2f}x"] for s in STAGES]
    md = [f"# Plan A/B: `planner-service bench {' '.join(flags)}`", "",
          f"Base = {args.base}, new = working tree ({runs['new'][0]['source']}); {args.runs} harness runs per side, "
          "alternating; per side the median over runs of each run's stage median (ms). Speedup = median over "
          "alternation pairs of base / new. The machine is shared (2 cores): same-run ratios are the figures.", "",
          md_table(["stage", "base ms", "new ms", "speedup"], rows), "",
          "Floor / measured (the harness's same-run floor, median over runs): "
          + ", ".join(f"{side} " + " ".join(f"{s} {v:.1%}" for s, v in f.items()) for side, f in floor_frac.items()),
          "", f"Command: `python -m benchmarks.experiments.plan_ab {' '.join(argv)}`"]
    write_results(args.name, payload, "\n".join(md), args)
    print("\n".join(md))
    print(json.dumps(payload))
    return payload


if __name__ == "__main__":
    main()
