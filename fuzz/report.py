"""The campaign summary: libFuzzer's numbers per target, the replays' outcomes and costs, and the findings
(crashes, timeouts, OOMs, inputs over the memory or CPU budget), as JSON and as markdown."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import time
from collections import Counter

KINDS = ("crashes", "timeouts", "ooms", "excessive_memory", "excessive_cpu")
_ARTIFACT_KIND = {"crash": "crashes", "timeout": "timeouts", "oom": "ooms", "leak": "crashes", "slow": "excessive_cpu"}


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return platform.processor() or "unknown"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
                "unknown")


def finding_kind(report: dict, mem_budget_mb: float, cpu_budget_s: float) -> str | None:
    """Which finding a replayed input is, if any."""
    outcome = report["outcome"]
    if outcome in ("oom", "exception:MemoryError"):
        return "ooms"
    if outcome == "timeout":
        return "timeouts"
    if not outcome.startswith(("answered", "refused:")):
        return "crashes"
    if report["rss_growth_mb"] > mem_budget_mb:
        return "excessive_memory"
    if report["cpu_s"] > cpu_budget_s:
        return "excessive_cpu"
    return None


def _group_stats(reports: list[dict]) -> dict:
    top_cpu = max(reports, key=lambda r: r["cpu_s"])
    top_mem = max(reports, key=lambda r: r["rss_growth_mb"])
    return {"inputs": len(reports), "outcomes": dict(Counter(r["outcome"] for r in reports).most_common()),
            "max_cpu_s": top_cpu["cpu_s"], "max_cpu_file": top_cpu["file"],
            "peak_rss_mb": max(r["peak_rss_mb"] for r in reports),
            "max_rss_growth_mb": top_mem["rss_growth_mb"], "max_rss_growth_file": top_mem["file"]}


def summarize(args, runs: dict, reports: list[dict], mem_budgets: dict) -> dict:
    found = {k: [] for k in KINDS}
    for r in reports:
        budget = args.mem_budget_mb or mem_budgets.get(r["target"], 256)
        name = os.path.basename(r["file"])
        kind = finding_kind(r, budget, args.cpu_budget_s)
        if r["group"] == "artifact":  # libFuzzer's own verdict stands, whatever the replay says now
            kind = _ARTIFACT_KIND.get(name.split("-")[0], "crashes")
        if kind:
            found[kind].append({"target": r["target"], "file": r["file"], "source": r["group"],
                                "outcome": r["outcome"], "detail": r.get("detail", ""),
                                "where": r.get("where", []), "cpu_s": r["cpu_s"],
                                "rss_growth_mb": r["rss_growth_mb"]})
    targets = {}
    for name in sorted({r["target"] for r in reports} | set(runs)):
        mine = [r for r in reports if r["target"] == name]
        groups = {g: _group_stats([r for r in mine if r["group"] == g]) for g in sorted({r["group"] for r in mine})}
        targets[name] = {**runs.get(name, {}), "replayed": groups}
    execs = sum(r.get("executions", 0) for r in runs.values())
    fuzz_s = sum(r.get("fuzz_s", 0) for r in runs.values())
    top = max(reports, key=lambda r: r["cpu_s"]) if reports else None
    return {
        "target": args.target, "seconds": args.seconds if runs else 0,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"cpu_model": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "atheris": importlib.metadata.version("atheris")},
        "budgets": {"timeout_s": args.timeout, "rss_limit_mb": args.rss_limit_mb, "cpu_budget_s": args.cpu_budget_s,
                    "mem_budget_mb": args.mem_budget_mb or mem_budgets},
        "fork_mode": all(r.get("fork_mode_ok") for r in runs.values()) if runs else None,
        "executions": execs, "execs_per_s": round(execs / fuzz_s, 1) if fuzz_s else 0.0,
        "peak_rss_mb": max((r["peak_rss_mb"] for r in reports), default=0.0),
        "max_rss_growth_mb": max((r["rss_growth_mb"] for r in reports), default=0.0),
        "max_cpu_s_per_input": top["cpu_s"] if top else 0.0, "max_cpu_input": top["file"] if top else None,
        "findings": sum(len(v) for v in found.values()), **found, "targets": targets,
    }


def _signature(f: dict) -> str:
    return f"{f['target']} {f['outcome']} {f['where'][-1] if f['where'] else ''}".strip()


def markdown(s: dict) -> str:
    m = s["machine"]
    lines = [f"# Fuzz summary: {s['target']}", "",
             f"- CPU: {m['cpu_model']} ({m['cpus']} CPUs); Python {m['python']}, atheris {m['atheris']}",
             f"- fuzzing: {s['seconds']} s requested, {s['executions']:,d} executions ({s['execs_per_s']}/s), "
             f"libFuzzer fork mode: {s['fork_mode']}",
             f"- per input: peak RSS {s['peak_rss_mb']} MB (+{s['max_rss_growth_mb']} MB the most one input added), "
             f"max CPU {s['max_cpu_s_per_input']} s ({os.path.basename(s['max_cpu_input'] or '-')})",
             f"- budgets: {s['budgets']}",
             f"- **findings: {s['findings']}** (" + ", ".join(f"{k} {len(s[k])}" for k in KINDS) + ")", ""]
    if s["targets"]:
        lines += ["| target | seconds | executions | exec/s | cov | corpus | artifacts | replayed | max CPU s | "
                  "peak RSS MB | max RSS added MB |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, t in s["targets"].items():
            g = t["replayed"].values()
            lines.append(f"| {name} | {t.get('seconds', '-')} | {t.get('executions', '-')} | "
                         f"{t.get('execs_per_s', '-')} | {t.get('coverage', '-')} | {t.get('corpus', '-')} | "
                         f"{t.get('artifacts', '-')} | {sum(x['inputs'] for x in g)} | "
                         f"{max((x['max_cpu_s'] for x in g), default='-')} | "
                         f"{max((x['peak_rss_mb'] for x in g), default='-')} | "
                         f"{max((x['max_rss_growth_mb'] for x in g), default='-')} |")
        lines.append("")
    for kind in KINDS:
        if not s[kind]:
            continue
        lines += [f"## {kind} ({len(s[kind])})", ""]
        groups: dict[str, list[dict]] = {}
        for f in s[kind]:
            groups.setdefault(_signature(f), []).append(f)
        for sig, items in groups.items():
            f = items[0]
            lines.append(f"- `{sig}` x{len(items)}: e.g. `{f['file']}` ({f['source']}; cpu {f['cpu_s']} s, "
                         f"+{f['rss_growth_mb']} MB){': ' + f['detail'][:160] if f['detail'] else ''}")
        lines.append("")
    return "\n".join(lines) + "\n"
