"""The latency report: the paper's figures (docs/design.md#stage-vocabulary), the measured paths in the layout of the
paper's H20 and H800 tables (the served imagine path, which the paper does not time, a row beside the joint one),
the floor table, the engines table and an optional stacked-bar plot.

What it does not know: how figures were measured; it formats a result dict (see `cli.run`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from planner_service.config import STAGES as PLANNER_STAGES

STAGES = (*PLANNER_STAGES, "vae_dec")  # the planner's stages, and the future-video decode (joint, imagine)
PATHS = {  # name -> (label in the H20 table, label in the H800 table)
    "action": ("Ours", "Action-only (deployed)"),
    "joint": (None, "Joint action-video"),
    "imagine": (None, "Imagine, as served (plan + joint + decode)"),
    "nomask": ("Ours (w/o mask)", None),
}
# docs/design.md#stage-vocabulary: the paper's figures, ms; None where the paper gives none.
PAPER = {
    "h20": {"device": "NVIDIA H20", "rows": {
        "nomask": {"vis_enc": 438.4, "core_gen": 392.5, "other": 17.1, "total": 848.0, "total_std": 1.8},
        "action": {"vis_enc": 174.7, "core_gen": 151.4, "other": 15.5, "total": 341.6, "total_std": 2.1}},
        "future_decode_ms": 1394.3},
    "h800": {"device": "NVIDIA H800", "rows": {
        "action": {"vis_enc": 53.0, "core_gen": 123.0, "vae_dec": None, "total": 176.0, "speedup": 4.4},
        "joint": {"vis_enc": 135.0, "core_gen": 201.0, "vae_dec": 428.0, "total": 776.0, "speedup": 1.0}}},
}
DECODE_CHOICE = ("[z_ref, z_fut] decoded as one causal sequence (ref + fut latents -> 1 + 4(n-1) frames), "
                 "last future_frames kept")


def md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _ms(x: float | None) -> str:
    return "-" if x is None else (f"{x:.1f}" if x < 1000 else f"{x:.0f}")


def _mean(stage: dict | None) -> float | None:
    return None if stage is None else stage["mean"]


def _total(stage: dict) -> str:
    return f"{stage['mean']:.1f} ± {stage['std']:.1f}"


def table_h20(paths: dict[str, dict]) -> str:
    """The paper's H20 table layout, measured rows beside the paper's."""
    paper = PAPER["h20"]["rows"]
    rows = []
    base = paths.get("action", {}).get("stages")
    for key in ("nomask", "action"):
        label, p = PATHS[key][0], paper[key]
        s = paths.get(key, {}).get("stages")
        ratio = f"{s['total']['mean'] / base['total']['mean']:.2f}x" if s and base else "-"
        if s:
            rows.append([label, _ms(_mean(s["vis_enc"])), _ms(_mean(s["core_gen"])), _ms(_mean(s["other"])),
                         _total(s["total"]), ratio])
        else:
            rows.append([label, "not run", "", "", "", ""])
        rows.append([f"{label}, paper (H20)", _ms(p["vis_enc"]), _ms(p["core_gen"]), _ms(p["other"]),
                     f"{p['total']:.1f} ± {p['total_std']:.1f}", f"{p['total'] / paper['action']['total']:.2f}x"])
    return md_table(["Method", "Vis. Enc.", "Core Gen.", "Other", "Total (ms) mean ± std", "Total vs Ours"], rows)


def table_h800(paths: dict[str, dict]) -> str:
    """The paper's H800 table layout (action-only vs joint action-video, speedup = joint total / row total), and the
    imagine row where it ran (the paper has none)."""
    paper = PAPER["h800"]["rows"]
    joint = paths.get("joint", {}).get("stages")
    rows = []
    for key in ("action", "joint", "imagine"):
        label, p = PATHS[key][1], paper.get(key)
        s = paths.get(key, {}).get("stages")
        if s:
            speed = f"{joint['total']['mean'] / s['total']['mean']:.2f}x" if joint else "-"
            rows.append([label, _ms(_mean(s["vis_enc"])), _ms(_mean(s["core_gen"])), _ms(_mean(s["vae_dec"])),
                         _ms(_mean(s["other"])), _total(s["total"]), speed])
        elif p:
            rows.append([label, "not run", "", "", "", "", ""])
        if p:
            rows.append([f"{label}, paper (H800)", f"~{p['vis_enc']:.0f}", f"~{p['core_gen']:.0f}",
                         "-" if p["vae_dec"] is None else f"~{p['vae_dec']:.0f}", "-", f"~{p['total']:.0f}",
                         f"~{p['speedup']:.1f}x"])
    return md_table(["Inference path", "Input Enc.", "Core Gen.", "VAE Dec.", "Other", "Total (ms)", "Speedup"], rows)


def _part(floor: dict, key: str) -> str:
    return f"{floor[key]:.2f}" if key in floor else ""  # the total row has no compute/read split


def table_floor(paths: dict[str, dict]) -> str:
    rows = []
    for key, res in paths.items():
        for stage in (*STAGES, "total"):
            f, s = res["floor"].get(stage), res["stages"].get(stage)
            if f is None or s is None:
                continue
            frac = f["fraction_of_limit"]
            rows.append([key, stage, _ms(s["mean"]), f"{f['gflop']:.1f}", f"{f['weight_mb']:.0f}",
                         _part(f, "compute_floor_ms"), _part(f, "bandwidth_floor_ms"),
                         f"{f['floor_ms']:.2f}", "-" if frac is None else f"{frac:.1%}",
                         f"{f['achieved_tflops']:.2f}" if f.get("achieved_tflops") else "-"])
    return md_table(["path", "stage", "measured ms", "GFLOP", "MB read", "compute floor ms", "read floor ms",
                     "floor ms", "floor / measured", "achieved TFLOP/s"], rows)


def _ceilings(c: dict, dtype: str) -> str:
    if "matmul_peak_tflops_after" not in c:  # a run cut short before the second measurement
        return f"matmul peak {c['matmul_peak_tflops']:.2f} TFLOP/s ({dtype}), copy bandwidth {c['bandwidth_gbs']:.1f} GB/s"
    return (f"matmul peak {c['matmul_peak_tflops']:.3f} / {c['matmul_peak_tflops_after']:.3f} TFLOP/s ({dtype}), "
            f"copy bandwidth {c['bandwidth_gbs']:.1f} / {c['bandwidth_gbs_after']:.1f} GB/s, before / after the "
            "timings; the floors take the higher of each (a slow stretch of a shared host only lowers a measurement)")


def markdown(result: dict) -> str:
    r = result
    c = r["ceilings"]
    lines = [
        f"# Latency, preset `{r['preset']}` on {r['device']}", "",
        f"{r['dtype']}, batch {r['batch']}, {r['steps']} Euler steps, {r['warmup']} warm-up and {r['samples']} "
        f"timed runs per path, engine {r['engine']}, VAE layout {r['vae_layout']}"
        f"{' with compiled norms' if r['vae_compile_norms'] else ''}; {r['weights']}. "
        "Stage means in ms; total mean ± std. The action-only rows are `Planner.plan`'s own stage timings "
        "(the service's code path); the joint paths use the model's joint forward on the same clock; the imagine "
        "row is `Planner.plan` asked to imagine (POST /v1/imagine's work: its Core Gen. holds the deployed steps and "
        "the joint masked pass, its VAE Dec. the decode of the imagined views). "
        "Paper rows from docs/design.md#stage-vocabulary.", "",
        "## Trajectory latency (the paper's H20 table layout; future-video decoding excluded)", "",
        table_h20(r["paths"]), "",
        "## Action-only vs joint action-video (the paper's H800 table layout), and the served imagine path", "",
        table_h800(r["paths"]), "",
        f"Future-video decode: {r['decode']}.", "",
        f"## Against the hardware, same run: {_ceilings(c, r['dtype'])}", "",
        "Floor of a stage = sum over its parts (VAE, prefix, each step) of max(FLOPs / peak, bytes / bandwidth); "
        "bytes are weights read (and the K/V cache), activations not counted; VAE FLOPs counted on meta.", "",
        table_floor(r["paths"]), "",
        f"Set-up (excluded from the timings): {', '.join(f'{k} {v:.1f} s' for k, v in r['setup_s'].items())}. "
        f"Code: commit {str(r['source']['commit'])[:10]}, uncommitted {r['source']['uncommitted'] or 'none'}.",
    ]
    engines = {k: v for k, v in r["paths"].items() if k.startswith("action")}
    if len(engines) > 1 or r["engine_check"]:
        lines += ["", "## Action-path engines (same model, same run)", "", table_engines(r)]
    return "\n".join(lines)


def table_engines(r: dict) -> str:
    """One row per engine the action path ran with: set-up (compile/capture) time, Core Gen., Total, and the
    start-up self-check's trajectory difference against the eager reference sampler."""
    rows = []
    for key, res in r["paths"].items():
        if not key.startswith("action"):
            continue
        engine = key[len("action["):-1] if "[" in key else r["engine"]
        s = res["stages"]
        check = r["engine_check"].get(engine, {}).get("engine_vs_eager")
        rows.append([engine, f"{r['setup_s'][f'engine {engine}']:.1f}", _total(s["core_gen"]), _total(s["total"]),
                     "-" if check is None else f"{check['max_rel_diff']:.2e}"])
    return md_table(["engine", "set-up s", "Core Gen. ms", "Total ms", "rel diff vs eager"], rows)


def plot(result: dict, path: Path) -> Path:
    """Stacked stage bars: the measured paths beside the paper's rows."""
    try:
        import matplotlib
    except ImportError as e:
        raise SystemExit("--plot needs matplotlib: pip install 'planner-service[plot]'") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bars = [(f"{key}\n(this run)", {s: _mean(v) or 0.0 for s, v in res["stages"].items() if s != "total"})
            for key, res in result["paths"].items()]
    for dev in ("h20", "h800"):
        for key, p in PAPER[dev]["rows"].items():
            bars.append((f"{key}\n(paper {dev.upper()})", {s: p.get(s) or 0.0 for s in STAGES}))
    fig, ax = plt.subplots(figsize=(1.4 * len(bars) + 2, 4.5))
    bottom = [0.0] * len(bars)
    for stage in STAGES:
        vals = [b[1].get(stage, 0.0) for b in bars]
        ax.bar([b[0] for b in bars], vals, bottom=bottom, label=stage)
        bottom = [x + y for x, y in zip(bottom, vals)]
    ax.set_ylabel("ms")
    ax.set_title(f"{result['preset']} on {result['device']}", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
