"""Install torch into the running interpreter's environment: the CPU build where no NVIDIA GPU is present.

    python tools/install_torch.py torch==2.13.0      # what `make install` runs, before the package itself

A plain `pip install torch` on Linux resolves to the CUDA build and its multi-GB nvidia-* wheels. Where
`nvidia-smi` is not on PATH, torch is taken from the PyTorch project's CPU wheel index first; pip still also
reads any find-links and extra-index-url of its configuration, and the CPU build (`+cpu`) outranks a plain
wheel of the same version. Where that try fails (the index cannot be reached: no internet, a proxy), pip runs
once more with its configured index alone. The first try is kept quick (no retries, a short socket timeout),
and it cannot leave a half state: pip resolves and downloads everything before it installs anything.
Where a GPU is present, torch comes from the configured index (on PyPI, the CUDA build).

Runs before torch exists, so the standard library only.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence

CPU_INDEX = "https://download.pytorch.org/whl/cpu"
QUICK_TRY = ("--retries", "0", "--timeout", "10")  # an unreachable index fails in seconds, not minutes of retries

Pip = Callable[[Sequence[str]], int]  # pip's arguments (after `python -m pip`) -> exit status


def has_nvidia_gpu(which: Callable[[str], str | None] = shutil.which) -> bool:
    """An NVIDIA driver is installed: the test the CUDA build needs (its runtime libraries come with the wheel)."""
    return which("nvidia-smi") is not None


def pip_tries(requirement: str, gpu: bool) -> list[list[str]]:
    """pip's argument lists, in the order to try them until one succeeds."""
    configured = ["install", "-q", requirement]
    if gpu:
        return [configured]
    return [["install", "-q", *QUICK_TRY, "--index-url", CPU_INDEX, requirement], configured]


def run_pip(args: Sequence[str]) -> int:
    return subprocess.call([sys.executable, "-m", "pip", *args])


def install(requirement: str, gpu: bool, pip: Pip = run_pip) -> int:
    """Run pip_tries until one succeeds; the exit status of the last try run."""
    status = 1
    for i, args in enumerate(pip_tries(requirement, gpu)):
        if i:
            print(f"install_torch: the PyTorch CPU index failed (exit {status}); "
                  f"installing {requirement} from pip's configured index", file=sys.stderr, flush=True)
        status = pip(args)
        if status == 0:
            return 0
    return status


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("requirement", help="torch's requirement specifier, e.g. torch==2.13.0")
    args = parser.parse_args(argv)
    return install(args.requirement, has_nvidia_gpu())


if __name__ == "__main__":
    sys.exit(main())
