"""The fuzz campaign runner: atheris (libFuzzer) in fork mode over one target or all of them, then a replay of
every seed, the heavy inputs, every finding and a sample of what the fuzzer generated, one input per child
process (fuzz/replay.py), and a JSON + markdown summary (DIR/summary.json, DIR/summary.md).

    python -m fuzz.run --target image --seconds 3600 --out DIR
    python -m fuzz.run --target all --seconds 3600 --out DIR       # the seconds split between the targets
    python -m fuzz.run --target image --replay FILE [FILE ...] [--out DIR]

Fork mode (`-fork=1 -ignore_crashes=1 -ignore_timeouts=1 -ignore_ooms=1`) runs the inputs in child jobs, so a
crash, a timeout (`-timeout` per input) or an RSS over `-rss_limit_mb` is written under DIR/<target>/artifacts
and the campaign goes on. libFuzzer starts those jobs by running argv[0], so each target gets an executable
script (DIR/<target>/fuzz_<target>.py) whose first line names this interpreter. The fuzzer's coverage is the
service's Python (planner_service, python_multipart); the decoders' C code is not instrumented, which is why the
`mutate` target edits headers structurally instead of relying on coverage to find their fields.

Findings, from libFuzzer's artifacts and from the replays: crashes (a signal, or an exception that is not the
service's refusal), timeouts, OOMs, and inputs over the per-input budgets (`--mem-budget-mb` of RSS the input
adds, `--cpu-budget-s` of CPU). The exit status is 0 unless `--strict` is given and there is a finding.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

from fuzz import replay
from fuzz.report import markdown, summarize

ROOT = Path(__file__).resolve().parent.parent
STATS = re.compile(r"^#(\d+): cov: (\d+) ft: (\d+) corp: (\d+) exec/s (\d+) oom/timeout/crash: (\d+)/(\d+)/(\d+) "
                   r"time: (\d+)s job: (\d+)", re.M)
ARTIFACT_KINDS = ("crash", "timeout", "oom", "leak", "slow-unit")
SCRIPT = """#!{python}
# libFuzzer's fork mode runs this file for each job; it fuzzes target {name!r}. The target is imported before
# atheris.Fuzz() so the import is not counted in a job's time (job n fuzzes for min(n, 300) seconds).
import sys
sys.path.insert(0, {root!r})
import atheris
with atheris.instrument_imports(include=["planner_service", "python_multipart"]):
    from fuzz import targets
target = targets.get({name!r})
if target.warm:
    target.warm()
atheris.Setup(sys.argv, target)
atheris.Fuzz()
"""


def _write_all(folder: Path, items, prefix: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, data in items:
        path = folder / f"{prefix}{name}"
        path.write_bytes(data)
        paths.append(path)
    return paths


def prepare(target, work: Path, heavy: bool, bomb_bytes: int) -> dict:
    """The seed corpus, the heavy inputs and the libFuzzer script of one target under `work`."""
    corpus, seeds = work / "corpus", _write_all(work / "corpus", target.seeds(), "seed-")
    heavy_files = _write_all(work / "heavy", target.heavy(bomb_bytes), "") if heavy and target.heavy else []
    (work / "artifacts").mkdir(exist_ok=True)
    script = work / f"fuzz_{target.name}.py"
    script.write_text(SCRIPT.format(python=sys.executable, name=target.name, root=str(ROOT)))
    script.chmod(script.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return {"corpus": corpus, "seeds": seeds, "heavy": heavy_files, "script": script}


class Fuzzing:
    """One libFuzzer fork-mode campaign in the background; its log is work/fuzz.log."""

    def __init__(self, target, work: Path, files: dict, seconds: int, args):
        self.work, self.seconds = work, seconds
        self.cmd = [sys.executable, str(files["script"]), "-fork=1", "-ignore_crashes=1", "-ignore_timeouts=1",
                    "-ignore_ooms=1", f"-rss_limit_mb={args.rss_limit_mb}", f"-timeout={args.timeout}",
                    f"-max_total_time={seconds}", f"-artifact_prefix={work / 'artifacts'}/", "-print_final_stats=1"]
        self.cmd += [f"-max_len={args.max_len}"] if args.max_len else []
        self.cmd += args.libfuzzer + [str(files["corpus"])]
        self.start = time.monotonic()
        with open(work / "fuzz.log", "wb") as out:
            self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT, cwd=work,
                                         start_new_session=True)

    def finish(self) -> dict:
        try:  # startup, the seed merge and the last job (it may overrun max_total_time) come on top
            rc = self.proc.wait(timeout=max(0.0, self.start + self.seconds + 300 - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            rc = self.proc.wait()
        wall = time.monotonic() - self.start
        text = (self.work / "fuzz.log").read_text(errors="replace")
        stats = STATS.findall(text)
        last = [int(x) for x in stats[-1]] if stats else [0] * 10
        execs, fuzz_s = last[0], last[8] or wall
        return {"command": " ".join(self.cmd), "exit": rc, "wall_s": round(wall, 1), "fuzz_s": fuzz_s,
                "executions": execs, "execs_per_s": round(execs / max(fuzz_s, 1), 1), "coverage": last[1],
                "features": last[2], "corpus": last[3], "jobs": last[9],
                "counted": {"ooms": last[5], "timeouts": last[6], "crashes": last[7]},
                "fork_mode_ok": bool(stats) and "-fork=1: fuzzing in separate process" in text}


def artifacts(work: Path) -> list[Path]:
    return sorted(p for p in (work / "artifacts").iterdir() if p.name.startswith(tuple(k + "-" for k in ARTIFACT_KINDS)))


def generated_sample(corpus: Path, n: int, seed: int = 0) -> list[Path]:
    found = sorted(p for p in corpus.iterdir() if not p.name.startswith("seed-"))
    return random.Random(seed).sample(found, min(n, len(found)))


def campaign(args) -> dict:
    from fuzz import targets

    names = targets.CAMPAIGN if args.target == "all" else [args.target]
    per_target = max(1, args.seconds // len(names))
    out = Path(args.out)
    prepared = {n: prepare(targets.get(n), out / n, not args.no_heavy, args.bomb_mb * 2**20) for n in names}
    runs, running, waiting = {}, {}, list(names)
    while waiting or running:  # at most args.parallel campaigns at once
        while waiting and len(running) < args.parallel:
            n = waiting.pop(0)
            _log(f"fuzzing {n} for {per_target} s")
            running[n] = Fuzzing(targets.get(n), out / n, prepared[n], per_target, args)
        n = next(iter(running))
        runs[n] = {"seconds": per_target, **running.pop(n).finish(), "artifacts": len(artifacts(out / n))}
    jobs = []
    for n in names:
        files = prepared[n]
        groups = {"artifact": artifacts(out / n)[:args.max_artifacts], "seed": files["seeds"],
                  "heavy": files["heavy"], "generated": generated_sample(files["corpus"], args.sample)}
        jobs += [{"target": n, "file": str(p), "group": g} for g, paths in groups.items() for p in paths]
    _log(f"replaying {len(jobs)} inputs, one per child")
    reports = replay.replay(jobs, args.timeout, args.rss_limit_mb)
    summary = summarize(args, runs, reports, {n: targets.get(n).mem_budget_mb for n in names})
    _write(out, summary)
    return summary


def _log(message: str) -> None:
    print(f"[fuzz {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def replay_files(args) -> dict:
    from fuzz import targets

    jobs = [{"target": args.target, "file": str(Path(f).resolve()), "group": "replay"} for f in args.replay]
    reports = replay.replay(jobs, args.timeout, args.rss_limit_mb)
    summary = summarize(args, {}, reports, {args.target: targets.get(args.target).mem_budget_mb})
    if args.out:
        _write(Path(args.out), summary, stem="replay")
    for r in reports:
        print(f"{r['outcome']:32s} cpu {r['cpu_s']:7.3f}s  rss +{r['rss_growth_mb']:7.1f} MB  {r['file']}")
    return summary


def _write(out: Path, summary: dict, stem: str = "summary") -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(summary, indent=2))
    (out / f"{stem}.md").write_text(markdown(summary))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m fuzz.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="all", help="a target name (fuzz/targets.py) or 'all'")
    ap.add_argument("--seconds", type=int, default=60, help="fuzzing time, split between the targets of 'all'")
    ap.add_argument("--parallel", type=int, default=1, help="targets of 'all' fuzzed at once (one core each)")
    ap.add_argument("--out", help="output folder (required for a campaign)")
    ap.add_argument("--replay", nargs="+", metavar="FILE", help="replay these inputs one per child and report")
    ap.add_argument("--timeout", type=int, default=10, help="seconds per input (libFuzzer -timeout and replays)")
    ap.add_argument("--rss-limit-mb", type=int, default=2048, help="libFuzzer -rss_limit_mb, and the replays' kill")
    ap.add_argument("--mem-budget-mb", type=float, help="RSS one input may add (default: the target's own)")
    ap.add_argument("--cpu-budget-s", type=float, default=1.0, help="CPU seconds one input may take")
    ap.add_argument("--max-len", type=int, default=0, help="libFuzzer -max_len (default: from the corpus)")
    ap.add_argument("--sample", type=int, default=200, help="generated inputs replayed per target")
    ap.add_argument("--max-artifacts", type=int, default=200, help="artifacts replayed per target")
    ap.add_argument("--bomb-mb", type=int, default=1024, help="what the heavy PNG inflate bomb inflates to")
    ap.add_argument("--no-heavy", action="store_true", help="skip the heavy (full-size resource-abuse) inputs")
    ap.add_argument("--strict", action="store_true", help="exit 1 when there is any finding")
    ap.add_argument("--libfuzzer", nargs=argparse.REMAINDER, default=[], help="more libFuzzer flags, last")
    args = ap.parse_args(argv)
    if not args.replay and not args.out:
        ap.error("--out is required for a campaign")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    summary = replay_files(args) if args.replay else campaign(args)
    if not args.replay:
        print(markdown(summary))
    return 1 if args.strict and summary["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
