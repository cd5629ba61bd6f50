"""Replays inputs one per child process and measures what each costs: the outcome (answered, refused with a
code, an exception that is not a refusal, a signal, a timeout, out of memory), CPU seconds, peak RSS and the RSS
the input itself added.

A replay server (`python -m fuzz.replay`, started by `replay()`) imports the targets once, in a fresh
interpreter that has run no decoder, and forks a child per input, so an input costs milliseconds instead of
an import of torch, a crash ends only its own child, and each child's numbers are its input's alone: the child
resets its RSS high-water mark (/proc/self/clear_refs) before the input, and the server reads the child's CPU
time and peak RSS from wait4. The server kills a child past `timeout_s` or over `rss_limit_mb`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _rss_kb(pid: int | str = "self") -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _child(target, data: bytes, out: int) -> None:
    """In the forked child: reset the high-water mark, report the starting RSS, run the input, report."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    os.write(out, (json.dumps({"rss0_kb": _rss_kb()}) + "\n").encode())
    t0 = time.perf_counter()
    try:
        result = {"outcome": target.outcome(data)}
    except MemoryError:
        result = {"outcome": "exception:MemoryError"}
    except BaseException as exc:  # noqa: BLE001 - every other exception is a finding, reported by name
        frames = traceback.extract_tb(exc.__traceback__)[-3:]
        result = {"outcome": f"exception:{type(exc).__name__}", "detail": str(exc)[:300],
                  "where": [f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in frames]}
    result["wall_s"] = time.perf_counter() - t0
    os.write(out, (json.dumps(result) + "\n").encode())
    os._exit(0)


def run_one(target, data: bytes, timeout_s: float, rss_limit_mb: int) -> dict:
    """Fork, run `data` through `target` in the child, and describe how it went."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _child(target, data, w)
    os.close(w)
    start, killed, peak_poll = time.monotonic(), None, 0
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            break
        rss = _rss_kb(pid)
        peak_poll = max(peak_poll, rss)
        if killed is None and rss > rss_limit_mb * 1024:
            killed = "oom"
        elif killed is None and time.monotonic() - start > timeout_s:
            killed = "timeout"
        if killed:
            os.kill(pid, signal.SIGKILL)
            _, status, usage = os.wait4(pid, 0)
            break
        time.sleep(0.002)
    with os.fdopen(r, "rb") as f:
        lines = [json.loads(x) for x in f.read().splitlines() if x.strip()]
    report = {"cpu_s": round(usage.ru_utime + usage.ru_stime, 4), "wall_s": round(time.monotonic() - start, 4),
              "peak_rss_mb": round(max(usage.ru_maxrss, peak_poll) / 1024, 1)}
    rss0 = lines[0]["rss0_kb"] if lines else 0
    report["rss_growth_mb"] = round(max(0, max(usage.ru_maxrss, peak_poll) - rss0) / 1024, 1)
    if killed:
        report["outcome"] = killed
    elif os.WIFSIGNALED(status):
        report["outcome"] = f"signal:{signal.Signals(os.WTERMSIG(status)).name}"
    elif len(lines) < 2:
        report["outcome"] = f"exit:{os.WEXITSTATUS(status)}"
    else:
        report.update({k: v for k, v in lines[1].items() if k != "wall_s"})
    return report


def serve(timeout_s: float, rss_limit_mb: int) -> None:
    """Read {"target", "file"} lines on stdin, answer one JSON report line each on stdout."""
    from fuzz import targets

    warmed = set()
    for line in sys.stdin:
        job = json.loads(line)
        target = targets.get(job["target"])
        if target.warm and target.name not in warmed:
            target.warm()
            warmed.add(target.name)
        report = {"target": job["target"], "file": job["file"], "group": job.get("group", "")}
        report.update(run_one(target, Path(job["file"]).read_bytes(), timeout_s, rss_limit_mb))
        sys.stdout.write(json.dumps(report) + "\n")
        sys.stdout.flush()


def replay(jobs: list[dict], timeout_s: float = 10.0, rss_limit_mb: int = 2048) -> list[dict]:
    """Reports for jobs {"target", "file", "group"}, in order, from one replay server."""
    if not jobs:
        return []
    cmd = [sys.executable, "-m", "fuzz.replay", "--timeout", str(timeout_s), "--rss-limit-mb", str(rss_limit_mb)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run(cmd, input="".join(json.dumps(j) + "\n" for j in jobs), capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=60 + len(jobs) * (timeout_s + 5))
    reports = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    if len(reports) != len(jobs):
        raise RuntimeError(f"replay server answered {len(reports)} of {len(jobs)} inputs (exit {proc.returncode}): "
                           f"{proc.stderr[-2000:]}")
    return reports


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timeout", type=float, default=10.0)
    ap.add_argument("--rss-limit-mb", type=int, default=2048)
    args = ap.parse_args()
    serve(args.timeout, args.rss_limit_mb)
