"""Plans on the main thread against plans on a worker thread, in one process: what the service's thread costs.

The service runs every plan on its worker thread (`planner_service.server.worker`), the benchmarks on the main
thread. What it measures: one `Planner` (default the embedded demo checkpoint), warmed up, then --rounds
rounds that each time --plans plans on the main thread and --plans on a fresh worker thread, order alternating;
per side the median over rounds of each round's median stage times (ms), the speedup as the median over rounds
of thread / main, and the minor page faults per plan on the planning thread (`RUSAGE_THREAD`). A thread whose
allocator arena gives its freed heaps back to the OS faults in its activations anew every plan
(`planner_service.allocator`). The last line printed is one JSON object; results are written with --save.

    python -m benchmarks.experiments.worker_thread --rounds 3 --plans 8 --save --name worker-thread-cpu-demo
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import threading

from benchmarks.common import add_output_flags, device_name, md_table, write_results

from planner_service.checkpoint import default_checkpoint_dir
from planner_service.planner import Planner

STAGES = ("vis_enc", "core_gen", "total")


def timed_plans(planner: Planner, inputs, n: int) -> dict:
    """n plans on the calling thread -> median stage ms and minor faults per plan (the first plan left out)."""
    mosaics, ego = inputs
    planner.plan(mosaics, ego, [0])  # a fresh thread's first plan
    before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
    timings = [planner.plan(mosaics, ego, [0])[0].timing_ms for _ in range(n)]
    faults = (resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before) / n
    return {**{k: statistics.median(t[k] for t in timings) for k in STAGES}, "minor_faults_per_plan": faults}


def on_thread(fn, *args) -> dict:
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(fn(*args)), name="planner-worker-bench")
    t.start()
    t.join()
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="default: the embedded demo checkpoint")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--plans", type=int, default=8)
    p.add_argument("--name", default="worker-thread-cpu-demo")
    add_output_flags(p)
    args = p.parse_args(argv)
    planner = Planner.from_checkpoint(args.checkpoint or default_checkpoint_dir())
    x = planner.cfg.dummy_inputs(batch=1, seed=0)
    inputs = x["mosaics"].numpy(), x["ego_states"].numpy()
    planner.warm_up(2)
    rounds = []
    for r in range(args.rounds):
        sides = ("main", "thread") if r % 2 == 0 else ("thread", "main")
        rounds.append({s: timed_plans(planner, inputs, args.plans) if s == "main"
                       else on_thread(timed_plans, planner, inputs, args.plans) for s in sides})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    keys = (*STAGES, "minor_faults_per_plan")
    summary = {s: {k: statistics.median(rd[s][k] for rd in rounds) for k in keys} for s in ("main", "thread")}
    slowdown = {k: statistics.median(rd["thread"][k] / rd["main"][k] for rd in rounds) for k in STAGES}
    card = planner.card()
    result = {"device": device_name("cpu"), "checkpoint": f"{card['name']} ({card['sha256'][:12]})",
              "dtype": card["dtype"], "rounds": rounds, "summary": summary, "thread_over_main": slowdown,
              "malloc_retain": os.environ.get("PLANNER_MALLOC_RETAIN", "1")}
    rows = [[s, *(f"{summary[s][k]:.1f}" for k in STAGES), f"{summary[s]['minor_faults_per_plan']:.0f}"]
            for s in ("main", "thread")]
    rows.append(["thread / main", *(f"{slowdown[k]:.3f}x" for k in STAGES), ""])
    md = "\n".join([
        f"# Plans on the main thread and on a worker thread, {result['device']}",
        "",
        f"{result['checkpoint']}, computed in {result['dtype']}; {args.rounds} rounds of {args.plans} plans per side,"
        " order alternating, one process. Median ms over rounds of each round's median; faults per plan on the"
        " planning thread.",
        "",
        md_table(["thread", *STAGES, "minor faults / plan"], rows),
        "",
        f"Command: `python -m benchmarks.experiments.worker_thread --rounds {args.rounds} --plans {args.plans} --save "
        f"--name {args.name}`",
    ])
    print(md)
    write_results(args.name, result, md, args)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
