"""tools/install_torch.py: which index torch comes from, and the fallback, with pip faked (no network)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools import install_torch
from tools.install_torch import CPU_INDEX, has_nvidia_gpu, install

ROOT = Path(__file__).resolve().parents[1]
REQUIREMENT = "torch==2.13.0"
CPU_TRY = ["install", "-q", "--retries", "0", "--timeout", "10", "--index-url", CPU_INDEX, REQUIREMENT]
CONFIGURED = ["install", "-q", REQUIREMENT]


class FakePip:
    """Records each pip argument list and answers with the next exit status."""

    def __init__(self, *statuses: int):
        self.statuses = list(statuses)
        self.calls: list[list[str]] = []

    def __call__(self, args) -> int:
        self.calls.append(list(args))
        return self.statuses.pop(0)


def test_the_gpu_test_is_nvidia_smi_on_path():
    assert has_nvidia_gpu(lambda name: f"/usr/bin/{name}" if name == "nvidia-smi" else None)
    assert not has_nvidia_gpu(lambda name: None)


def test_with_a_gpu_torch_comes_from_the_configured_index_in_one_try():
    pip = FakePip(0)
    assert install(REQUIREMENT, gpu=True, pip=pip) == 0
    assert pip.calls == [CONFIGURED]


def test_without_a_gpu_the_cpu_index_is_tried_first_and_alone_when_it_works():
    pip = FakePip(0)
    assert install(REQUIREMENT, gpu=False, pip=pip) == 0
    assert pip.calls == [CPU_TRY]


def test_an_unreachable_cpu_index_falls_back_to_the_configured_index(capsys):
    pip = FakePip(1, 0)
    assert install(REQUIREMENT, gpu=False, pip=pip) == 0
    assert pip.calls == [CPU_TRY, CONFIGURED]
    assert "configured index" in capsys.readouterr().err


def test_when_both_tries_fail_the_last_exit_status_is_returned():
    pip = FakePip(1, 2)
    assert install(REQUIREMENT, gpu=False, pip=pip) == 2
    assert pip.calls == [CPU_TRY, CONFIGURED]


def test_a_failing_gpu_install_is_not_retried_from_the_cpu_index():
    pip = FakePip(1)
    assert install(REQUIREMENT, gpu=True, pip=pip) == 1
    assert pip.calls == [CONFIGURED]


def test_pip_runs_as_a_module_of_the_running_interpreter(monkeypatch):
    argvs = []
    monkeypatch.setattr(subprocess, "call", lambda argv: argvs.append(argv) or 0)
    assert install_torch.run_pip(CONFIGURED) == 0
    assert argvs == [[sys.executable, "-m", "pip", *CONFIGURED]]


@pytest.mark.parametrize("gpu", [True, False])
def test_main_reads_the_requirement_and_the_gpu(monkeypatch, gpu):
    seen = []
    monkeypatch.setattr(install_torch, "has_nvidia_gpu", lambda: gpu)
    monkeypatch.setattr(install_torch, "install", lambda requirement, gpu: seen.append((requirement, gpu)) or 0)
    assert install_torch.main([REQUIREMENT]) == 0
    assert seen == [(REQUIREMENT, gpu)]


def test_the_script_imports_only_the_standard_library():
    code = ("import sys; before = set(sys.modules); import tools.install_torch; "
            "print(sorted({m.split('.')[0] for m in set(sys.modules) - before} - set(sys.stdlib_module_names)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['tools']"


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_install_installs_torch_by_the_script_before_the_package():
    steps = subprocess.run(["make", "-n", "-B", "install"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.splitlines()
    torch_step = steps.index(f'.venv/bin/python tools/install_torch.py "{REQUIREMENT}"')
    package_step = next(i for i, s in enumerate(steps) if "pip install" in s and "-e" in s)
    assert torch_step < package_step
    assert not [s for s in steps if "pip install" in s and "torch" in s]  # torch by the script alone
