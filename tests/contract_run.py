"""`schemathesis run` against a live service, as tests/test_openapi.py runs it on the tiny checkpoint and
tests/test_openapi_default.py on the embedded default: every check, the project's hooks and config."""

import os
import re
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def run_schemathesis(url: str, token: str, cwd: Path, max_examples: int, *extra: str) -> tuple[int, int, int]:
    """Runs it; asserts no failure, every selected operation tested and every case answered.
    (cases, operations tested, operations in the schema)."""
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "schemathesis_hooks",
           "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(TESTS / "schemathesis.toml"), "run",
           url + "/openapi.json", "-H", f"Authorization: Bearer {token}", "--max-examples", str(max_examples),
           "--no-color", "--seed", "1", *extra]
    run = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    tail = run.stdout[-4000:]
    assert run.returncode == 0 and "No issues found" in run.stdout, tail
    operations = re.search(r"Selected: (\d+)/(\d+)\s+Tested: (\d+)", run.stdout)
    assert operations and operations.group(1) == operations.group(3), tail
    cases = re.search(r"(\d+) generated, (\d+) passed(, \d+ errored)?", run.stdout)
    assert cases and cases.group(1) == cases.group(2) and not cases.group(3), tail
    return int(cases.group(1)), int(operations.group(3)), int(operations.group(2))
