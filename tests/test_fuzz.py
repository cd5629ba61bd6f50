"""The fuzz harness (fuzz/): it records every kind of finding, it finds the decoder crash that the header checks
keep out, and a short coverage-guided campaign over every intake target (about a minute) ends with none."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fuzz import forge, replay

ROOT = Path(__file__).resolve().parent.parent


def _replay(tmp_path: Path, target: str, inputs: dict[str, bytes], timeout_s: float = 5.0) -> dict[str, dict]:
    jobs = []
    for name, data in inputs.items():
        (tmp_path / name).write_bytes(data)
        jobs.append({"target": target, "file": str(tmp_path / name), "group": "test"})
    return {Path(r["file"]).name: r for r in replay.replay(jobs, timeout_s, rss_limit_mb=1024)}


def test_replay_tells_every_kind_of_finding_apart(tmp_path):
    reports = _replay(tmp_path, "selftest", {
        "plain": b"hello", "refuse": b"FUZZ-REFUSE", "abort": b"FUZZ-ABORT", "raise": b"FUZZ-RAISE",
        "hang": b"FUZZ-HANG", "oom": b"FUZZ-OOM"}, timeout_s=2.0)
    assert reports["plain"]["outcome"] == "answered"
    assert reports["refuse"]["outcome"] == "refused:undecodable"
    assert reports["abort"]["outcome"] == "signal:SIGABRT"
    assert reports["raise"]["outcome"] == "exception:RuntimeError"
    assert reports["hang"]["outcome"] == "timeout"
    assert reports["oom"]["outcome"] == "oom"
    assert reports["hang"]["wall_s"] < 30  # killed near its 2 s timeout


def test_the_lossless_jpeg_crashes_the_bare_decoder_and_is_refused_by_the_service(tmp_path):
    """The harness sees the real crash: the reduced-scale decode of a lossless RGB JPEG, with no header checks
    in front, dies of a signal in its child; through the service's path the same bytes are refused by name."""
    data = forge.lossless_rgb(1920, 1080)
    bare = _replay(tmp_path, "raw-jpeg", {"lossless.jpg": data})["lossless.jpg"]
    assert bare["outcome"].startswith("signal:"), bare  # SIGSEGV in libjpeg-turbo's reduced-scale decode
    served = _replay(tmp_path, "image", {"lossless.jpg": data})["lossless.jpg"]
    assert served["outcome"] == "refused:unsupported_format", served


@pytest.mark.slow
def test_a_short_campaign_over_every_target_finds_nothing(tmp_path):
    out = tmp_path / "campaign"
    cmd = [sys.executable, "-m", "fuzz.run", "--target", "all", "--seconds", "12", "--parallel", "2",
           "--sample", "10", "--no-heavy", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)  # a hang guard only
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fork_mode"] is True
    for name, target in summary["targets"].items():
        assert target["executions"] > 0, name
        assert target["replayed"]["seed"]["inputs"] > 0, name
    assert summary["findings"] == 0, (out / "summary.md").read_text()
