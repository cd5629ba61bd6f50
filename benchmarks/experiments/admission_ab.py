"""Admission under overload, A/B: work refused at arrival against work wasted after admission, sides in turn.

What it measures: the soak's overload (benchmarks/soak.py: two vehicles at 2 Hz, one posting /v1/plan with 24
full-HD JPEGs, one streaming 6, 450 ms deadlines) against a fresh server per run, the sides in turn for --rounds
rounds: --base REV (`git archive`, as plan_ab.py does) and the working tree at each --quantiles value
(`admission_quantile`) and --error-quantiles value (`admission_error_quantile`). Per run: requests, refused at arrival, admitted, expired after admission by stage and
their share of the admitted (goal <= 2%), answered on time (share of all requests), and the stream's served
model time p50/p90: the machine's speed in that run, which swings on a shared host (hence the alternation).

    .venv/bin/python -m benchmarks.experiments.admission_ab --base HEAD --quantiles 0.9 0.98 --rounds 2 --duration 120 --save
Results: benchmarks/results/admission-ab-cpu.{json,md} with --save (or --out DIR). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
from pathlib import Path

from benchmarks.common import add_output_flags, device_name, md_table, result_name, write_results
from benchmarks.experiments.plan_ab import ROOT, checkout
from benchmarks.load import start_server
from benchmarks.soak import soak


def run_side(root: Path, quantile: float | None, args, error_quantile: float | None = None) -> dict:
    env = {"PLANNER_HEALTH_PORT": "0", "PLANNER_ACCESS_LOG": "false", "PYTHONPATH": str(root)}
    if quantile is not None:
        env["PLANNER_ADMISSION_QUANTILE"] = str(quantile)
    if error_quantile is not None:
        env["PLANNER_ADMISSION_ERROR_QUANTILE"] = str(error_quantile)
    proc, url = start_server(args, env=env, cwd=str(root))
    try:
        result = asyncio.run(soak(args, url, proc.pid))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    adm, served = result["admission"], result["served_timing_ms"].get("stream", {}).get("model", {})
    return {**adm, "stream_model_ms": served, "late_200": result["late_200"], "other_5xx": result["other_5xx"],
            "codes_by_endpoint": result["codes_by_endpoint"], "other_cpu_cores": result["other_cpu_cores"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="git revision of the base side")
    ap.add_argument("--quantiles", type=float, nargs="+", default=[0.9], help="admission_quantile of the new side")
    ap.add_argument("--error-quantiles", type=float, nargs="+", default=[None],
                    help="admission_error_quantile of the new side (default: the tree's default)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=120.0, help="seconds per run")
    ap.add_argument("--timeout-ms", type=float, default=450.0)
    ap.add_argument("--queue", type=int, default=8)
    add_output_flags(ap)
    args = ap.parse_args()
    soak_args = argparse.Namespace(vehicles=2, endpoints=["plan", "stream"], rate=2.0, duration=args.duration,
                                   warmup_s=min(60.0, args.duration / 2), rss_every=30.0, timeout_ms=args.timeout_ms,
                                   late_slack_ms=5.0, queue=args.queue, checkpoint=None, dtype=None)
    base_root = checkout(args.base)
    sides = [(f"base {args.base}", base_root, None, None)] + [
        (f"new q={q:g}" + ("" if e is None else f" e={e:g}"), ROOT, q, e)
        for q in args.quantiles for e in args.error_quantiles]
    runs = []
    for r in range(args.rounds):
        for name, root, q, e in (sides if r % 2 == 0 else sides[::-1]):
            row = {"side": name, "round": r, **run_side(root, q, soak_args, e)}
            runs.append(row)
            print(json.dumps(row), flush=True)
    payload = {"benchmark": "admission_ab", "machine": device_name("cpu"), "base": args.base,
               "duration_s": args.duration, "timeout_ms": args.timeout_ms, "runs": runs}
    rows = [[r["side"], r["round"], r["requests"], r["refused_at_arrival"], r["admitted"],
             f"{r['expired_after_admission']} {r['expired_after_admission_by_stage']}",
             f"{r['expired_after_admission_share']:.1%}", f"{r['answered_200']} ({r['answered_share']:.1%})",
             " / ".join(f"{r['stream_model_ms'].get(k, float('nan')):.0f}" for k in ("p50", "p90"))] for r in runs]
    md = (f"# Admission under overload: base {args.base} against this tree\n\n"
          f"Machine: {payload['machine']}. Load: 2 vehicles at 2 Hz (one /v1/plan of 24 full-HD JPEGs, one "
          f"streaming 6), {args.timeout_ms:g} ms deadlines, {args.duration:g} s per run, a fresh server per run, "
          "the sides in turn. Goal: at most 2% of the admitted expire after admission.\n\n"
          + md_table(["side", "round", "requests", "refused at arrival", "admitted", "expired after admission",
                      "of admitted", "answered on time", "stream model p50 / p90 ms"], rows) + "\n")
    write_results(result_name("admission-ab", "cpu", "demo"), payload, md, args)
    print(md)
    print(json.dumps(payload))


if __name__ == "__main__":
    main()
