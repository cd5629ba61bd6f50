"""benchmarks/results/ is readable from one page: every result file is linked from benchmarks/results/index.md or
from a docs/ page, every link there and between result pages resolves to a file, and every benchmark module runs as
`python -m benchmarks.X` from the repository root (its `--help`, in process, the way `-m` runs it)."""

import re
import runpy
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
INDEX = RESULTS / "index.md"
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")  # [text](target)

# The user-facing suite (README, docs) and the one-off A/Bs kept beside it.
SUITE = ["latency", "core", "vae", "preprocess", "service_plan", "plan_memory", "load_memory", "load", "soak",
         "faults", "hostile", "scale", "peer"]
EXPERIMENTS = sorted(p.stem for p in (ROOT / "benchmarks" / "experiments").glob("*.py") if p.stem != "__init__")


def links(page: Path) -> list[Path]:
    """The local files a markdown page links to, resolved (web links and in-page anchors left out)."""
    out = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        out.append((page.parent / unquote(target.split("#", 1)[0])).resolve())
    return out


def result_files() -> set[Path]:
    return {p.resolve() for p in RESULTS.rglob("*") if p.is_file() and p != INDEX}


def test_every_result_file_is_linked_from_the_index_or_the_docs():
    linked = set(links(INDEX))
    for page in (ROOT / "docs").rglob("*.md"):
        linked.update(links(page))
    unlinked = sorted(str(p.relative_to(RESULTS)) for p in result_files() - linked)
    assert not unlinked, f"not linked from benchmarks/results/index.md or docs/: {unlinked}"


def test_the_index_links_only_existing_files():
    missing = sorted(str(p) for p in links(INDEX) if not p.is_file())
    assert not missing, f"index.md links missing files: {missing}"


def test_links_between_result_pages_and_from_the_docs_into_results_resolve():
    pages = [p for p in RESULTS.rglob("*.md")] + list((ROOT / "docs").rglob("*.md"))
    broken = [f"{page.relative_to(ROOT)} -> {p}" for page in pages for p in links(page)
              if RESULTS in p.parents and not p.is_file()]
    assert not broken, broken


def test_experiment_results_are_apart_from_the_canonical_ones():
    """One-off runs live under results/experiments/, not beside the canonical files."""
    top = [p.name for p in RESULTS.iterdir() if p.is_file()]
    assert not [n for n in top if "experiment" in n or re.search(r"-(run\d|recheck|before-)", n)], top


@pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")  # plan_ab: admission_ab imports it
@pytest.mark.parametrize("module", [f"benchmarks.{m}" for m in SUITE]
                         + [f"benchmarks.experiments.{m}" for m in EXPERIMENTS])
def test_benchmark_runs_as_a_module_from_the_repository_root(module, monkeypatch, capsys):
    """`python -m <module> --help` exits 0 and prints its usage, with no sys.path edits in the module."""
    source = ROOT.joinpath(*module.split(".")).with_suffix(".py").read_text()
    assert "sys.path" not in source
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(sys, "argv", [module, "--help"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    assert exit_.value.code in (0, None)
    assert "usage:" in capsys.readouterr().out
