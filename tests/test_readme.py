"""The commands of the README and the docs pages run as written in a checkout where `make test` made `.venv`: their
shell and Python blocks are extracted and run against a server this test starts (`.venv/bin/planner-service serve`, the embedded
default checkpoint), on a free port and with /tmp replaced by a temporary folder. The long-running commands (bench,
benchmarks, import-wan, serve on a GPU) are run with `--help`: their programs, scripts and modules must exist as
written; `make`, `docker` and GPU scripts are only checked to be there."""

import json
import os
import re
import runpy
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from planner_service.cli import main as cli_main

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv" / "bin"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# (page, language, text) of every shell and Python block
BLOCKS = [(page.relative_to(ROOT), lang, block) for page in PAGES
          for lang, block in re.findall(r"```(bash|python)\n(.*?)```", page.read_text(), re.S)]
URL = "127.0.0.1:8000"

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (VENV / "planner-service").exists(), reason="needs .venv (make test makes it)")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = _free_port()
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([str(VENV / "planner-service"), "serve", "--port", str(port), "--health-port", "0",
                                 "--log-level", "warning"],
                                cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    while True:
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    yield f"127.0.0.1:{port}"
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()


def _as_run_here(text: str, server: str, tmp: Path) -> str:
    return text.replace(URL, server).replace("/tmp/", f"{tmp}/")


def _commands(block: str):
    """(line, words) of each command of a shell block: continuations joined, env assignments dropped."""
    for line in block.replace("\\\n", " ").splitlines():
        if not line.strip() or line.lstrip().startswith("#") or line.startswith(("parts", "for ")):
            continue
        words = shlex.split(line, comments=True)
        while words and re.match(r"^[A-Z_]+=", words[0]):  # PLANNER_API_TOKEN=... planner-service ...
            words = words[1:]
        yield line, words


def test_every_command_is_written_as_it_runs_in_a_fresh_clone():
    for page, lang, block in BLOCKS:
        for line, words in _commands(block) if lang == "bash" else ():
            assert words[0] in ("make", "docker", "bash", "curl") or words[0].startswith(".venv/bin/"), (page, line)


def _help_command(words: list[str]) -> tuple[str, str, list[str]] | None:
    """(how it runs: "cli", "module" or "script"; what: the subcommand, module or script; argv) with --help, keeping
    the subcommand, script or module that names what runs."""
    program = words[0]
    if program == ".venv/bin/planner-service":
        return "cli", words[1], [words[1], "--help"]
    if program == ".venv/bin/python":
        return ("module", words[2], [words[2], "--help"]) if words[1] == "-m" else \
            ("script", words[1], [words[1], "--help"])
    return None


@pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")
def test_long_running_commands_exist_as_written(monkeypatch, capsys):
    """Each command's --help, in this process the way its entry point runs it (the console script's `main`, `-m`'s
    runpy.run_module, a script's run_path): the same parsers in seconds rather than one interpreter each."""
    monkeypatch.chdir(ROOT)
    checked = set()
    for page, lang, block in BLOCKS:
        if lang != "bash" or "curl" in block:
            continue
        for line, words in _commands(block):
            if words[0] == "bash":
                assert (ROOT / words[1]).is_file(), (page, line)
                continue
            cmd = _help_command(words)
            if cmd is None or (cmd[0], cmd[1]) in checked:
                continue
            checked.add((cmd[0], cmd[1]))
            kind, what, argv = cmd
            assert (ROOT / words[0]).exists(), (page, line)  # the console script or interpreter, as written
            monkeypatch.setattr(sys, "argv", argv)
            with pytest.raises(SystemExit) as exit_:
                if kind == "cli":
                    sys.exit(cli_main(argv))
                elif kind == "module":
                    runpy.run_module(what, run_name="__main__", alter_sys=True)
                else:
                    runpy.run_path(str(ROOT / what), run_name="__main__")
            assert exit_.value.code in (0, None), (page, line)
            assert "usage" in capsys.readouterr().out.lower(), (page, line)
    assert len(checked) >= 10


def test_the_curl_example_plans_what_the_offline_plan_printed(server, tmp_path):
    curl_blocks = [(page, b) for page, lang, b in BLOCKS if lang == "bash" and "curl" in b]
    assert [page for page, _ in curl_blocks] == [Path("README.md"), Path("docs/quickstart.md")]  # one example, twice
    (block,) = {b for _, b in curl_blocks}
    run = subprocess.run(["bash", "-euo", "pipefail", "-c", _as_run_here(block, server, tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    served = json.loads(run.stdout)
    assert "error" not in served, served
    offline = json.loads((tmp_path / "offline.json").read_text())
    assert served["request_id"] == "demo-1" and served["seed"] == offline["seed"] == 7
    xy = lambda r: np.array([[p["x"], p["y"], p["heading"]] for p in r["trajectory"]])  # noqa: E731
    np.testing.assert_allclose(xy(served), xy(offline), rtol=0, atol=1e-5)


SNIPPETS = [(page, b) for page, lang, b in BLOCKS if lang == "python" and URL in b]


@pytest.mark.parametrize("page, snippet", SNIPPETS, ids=[f"{page}-{i}" for i, (page, _) in enumerate(SNIPPETS)])
def test_the_python_snippets_run_and_run_again(server, tmp_path, page, snippet):
    code = _as_run_here(snippet, server, tmp_path)
    for attempt in range(2):  # a second run within the session's TTL must not be refused as out of order
        run = subprocess.run([str(VENV / "python"), "-c", code], cwd=tmp_path, capture_output=True, text=True,
                             timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert run.returncode == 0, (attempt, run.stderr[-3000:])
