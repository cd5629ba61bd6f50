"""What `explain` costs, and what it shows: plan latency with explain off and on, interleaved, and the mean attention
shares of the action tokens on straight scenes against lane-change scenes.

Cost: one `Planner` (the service's code and engine) on the checkpoint, warmed up; then --rounds rounds of one plan
with explain off and one with it on, in alternating order (off, on / on, off, ...), on the same inputs and seed, so
a shared machine's load falls on both alike. Reported: the median per stage of each side and the median over rounds
of on / off (the goal: total at most 1.10). Explain changes only core generation, so the same is measured there
alone, --core-rounds times (`Engine.generate` against `generate_explained`, alternating): the median over pairs of
the time explain adds, and that as a share of the fastest plan with explain off (the least loaded one, so the
largest share): on a loaded machine the plans' own spread hides a few milliseconds, the pairs of the shorter unit
less so. Threads: torch's default, as the service
runs (set OMP_NUM_THREADS to change both). Warm-up is excluded.

Shares: --scenes scenes of the demo world's test split (`demo.open_loop.scenes`: a seeded tick per seed, a
lane-change scene where the command is left or right), each planned once with explain; per class the mean over
scenes and Euler steps of the state's, the actions' and each camera's share (summed over its reference frames).
The paper's case for six views is that the side and rear cameras carry lane changes: their share should rise there.

    python -m benchmarks.experiments.explain_ab --checkpoint weights/demo --rounds 30 --scenes 16 --save \
        --name explain-ab-cpu-avx2-demo
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time

import numpy as np
import torch

from benchmarks.common import add_output_flags, md_table, write_results
from planner_service import explain
from planner_service.checkpoint import default_checkpoint_dir
from planner_service.planner import Planner

log = logging.getLogger("benchmarks.explain_ab")
STAGES = ("vis_enc", "core_gen", "other", "total")


def cost(planner: Planner, rounds: int, warmup: int = 3) -> dict:
    x = planner.cfg.dummy_inputs(batch=1, seed=0)
    mosaics, ego = x["mosaics"].numpy(), x["ego_states"].numpy()
    times = {"off": [], "on": []}
    for i in range(warmup + rounds):
        for side in (("off", "on") if i % 2 == 0 else ("on", "off")):
            plan = planner.plan(mosaics, ego, [7], explain=[side == "on"])[0]
            if i >= warmup:
                times[side].append(plan.timing_ms)
    med = {side: {s: statistics.median(t[s] for t in ts) for s in STAGES} for side, ts in times.items()}
    ratio = {s: statistics.median(on[s] / off[s] for on, off in zip(times["on"], times["off"])) for s in STAGES}
    fastest = {side: min(t["total"] for t in ts) for side, ts in times.items()}  # the least loaded plan of each
    return {"rounds": rounds, "warmup": warmup, "median_ms": med, "on_over_off": ratio, "fastest_total_ms": fastest}


def core_cost(planner: Planner, rounds: int, warmup: int = 3) -> dict:
    """Interleaved core generation alone: ms of `generate` and `generate_explained` per round, alternating."""
    x = planner.cfg.dummy_inputs(batch=1, seed=0)
    lh, lw = planner.cfg.latent_hw
    z_ref = torch.randn(1, planner.cfg.vae.z_dim, planner.cfg.ref_latent_frames, lh, lw)
    run = {"off": lambda: planner.engine.generate(x["state"], z_ref, x["a_t"]),
           "on": lambda: planner.engine.generate_explained(x["state"], z_ref, x["a_t"])}
    ms = {"off": [], "on": []}
    for i in range(warmup + rounds):
        for side in (("off", "on") if i % 2 == 0 else ("on", "off")):
            t0 = time.perf_counter()
            run[side]()
            if i >= warmup:
                ms[side].append((time.perf_counter() - t0) * 1e3)
    added = [on - off for on, off in zip(ms["on"], ms["off"])]
    return {"rounds": rounds, "median_ms": {k: statistics.median(v) for k, v in ms.items()},
            "median_added_ms": statistics.median(added)}


def shares(planner: Planner, count: int) -> dict:
    from planner_service.demo.open_loop import scenes

    classes: dict[str, list[dict]] = {"straight": [], "lane_change": []}
    for item in scenes(count, planner.cfg, split="test"):
        s = item["sample"]
        plan = planner.plan(s["mosaics"][None], s["ego_states"][None], [item["seed"]], explain=[True])[0]
        steps = plan.attention["steps"]
        row = {"state": np.mean([st["state"] for st in steps]), "actions": np.mean([st["actions"] for st in steps]),
               **explain.camera_totals(plan.attention)}
        classes["lane_change" if item["lane_change"] else "straight"].append(row)
    return {name: {"scenes": len(rows), **({k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {})}
            for name, rows in classes.items()}


def markdown(r: dict, command: str) -> str:
    c = r["cost"]
    lines = ["# Explain: its cost and the attention shares", "",
             f"Checkpoint `{r['checkpoint']}` ({r['card']['name']}, {r['card']['dtype']} on {r['card']['device']}, "
             f"step kernels {r['card']['step_kernels']}), {c['rounds']} interleaved rounds after {c['warmup']} warm-up "
             "rounds; median ms per stage, on / off the median over rounds.", "",
             md_table(["stage", "explain off", "explain on", "on / off"],
                      [[s, f"{c['median_ms']['off'][s]:.1f}", f"{c['median_ms']['on'][s]:.1f}",
                        f"{c['on_over_off'][s]:.3f}"] for s in STAGES]), ""]
    k = r["core"]
    lines += [f"Core generation alone, {k['rounds']} interleaved rounds: {k['median_ms']['off']:.1f} ms off, "
              f"{k['median_ms']['on']:.1f} ms on; explain adds {k['median_added_ms']:.2f} ms per plan (median over "
              f"pairs), {r['added_share_of_plan']:.2%} of the fastest plan with explain off "
              f"({c['fastest_total_ms']['off']:.1f} ms; with explain on {c['fastest_total_ms']['on']:.1f} ms).", ""]
    if r.get("shares"):
        cams = r["cameras"]
        lines += ["Mean attention shares of the action tokens (over scenes and Euler steps; a camera's summed over its "
                  "reference latent frames), demo world test split:", "",
                  md_table(["scenes", "n", "state", *cams, "actions"],
                           [[name, v["scenes"], *(f"{v[k]:.3f}" for k in ("state", *cams, "actions"))]
                            for name, v in r["shares"].items() if v["scenes"]]), ""]
    lines.append(f"Command: `{command}`")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint (default: the embedded default weights/demo)")
    p.add_argument("--rounds", type=int, default=30, help="interleaved rounds (one plan per side each)")
    p.add_argument("--core-rounds", type=int, default=100, help="interleaved rounds of core generation alone")
    p.add_argument("--scenes", type=int, default=16, help="test-split scenes for the shares table (0: none)")
    p.add_argument("--name", default="explain-ab")
    add_output_flags(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    ckpt = args.checkpoint or str(default_checkpoint_dir())
    planner = Planner.from_checkpoint(ckpt)
    planner.warm_up(2)
    r = {"checkpoint": ckpt, "card": planner.card(), "cameras": list(planner.cfg.cameras),
         "cost": cost(planner, args.rounds), "core": core_cost(planner, args.core_rounds)}
    r["added_share_of_plan"] = r["core"]["median_added_ms"] / r["cost"]["fastest_total_ms"]["off"]
    if args.scenes:
        r["shares"] = shares(planner, args.scenes)
    command = "python -m benchmarks.experiments.explain_ab " + " ".join(sys.argv[1:] if argv is None else argv)
    text = markdown(r, command)
    write_results(args.name, r, text, args)
    print(text)
    print(json.dumps({"on_over_off": r["cost"]["on_over_off"], "added_share_of_plan": r["added_share_of_plan"],
                      "shares": r.get("shares")}))
    return r


if __name__ == "__main__":
    main()
