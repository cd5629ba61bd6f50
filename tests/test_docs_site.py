"""The docs site builds clean and the README stays a short front page.

`mkdocs build --strict` must pass without a single warning: every link between pages resolves to a page and a
heading, and every link to a repository file outside docs/ (written from the repository root, `/deploy/...`)
names a file that exists (docs/hooks/repository_links.py). A broken link of either kind fails the build. The
README is at most 150 lines, and each of its links names a file of the repository and, for a markdown file, one
of its headings."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from test_design_doc import slug

ROOT = Path(__file__).resolve().parent.parent
MKDOCS = ROOT / ".venv" / "bin" / "mkdocs"
README = ROOT / "README.md"
LINK = re.compile(r"\]\(([^)\s]+)\)")

needs_mkdocs = pytest.mark.skipif(not MKDOCS.exists(), reason="needs .venv with the dev extra (make test makes it)")


def _build(config: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(MKDOCS), "build", "--strict", "--config-file", str(config), "--site-dir", str(site)],
                          cwd=config.parent, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})


def _warnings(run: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (run.stdout + run.stderr).splitlines() if line.startswith("WARNING")]


@needs_mkdocs
def test_the_docs_site_builds_strict_without_a_warning(tmp_path):
    run = _build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert run.returncode == 0 and not _warnings(run), (run.stdout + run.stderr)[-4000:]
    assert (tmp_path / "site" / "performance" / "index.html").is_file()
    # the repository files the pages link are published beside them
    assert (tmp_path / "site" / "deploy" / "kubernetes.yaml").is_file()


@needs_mkdocs
def test_a_broken_link_to_a_page_a_heading_or_a_repository_file_fails_the_build(tmp_path):
    shutil.copy(ROOT / "mkdocs.yml", tmp_path / "mkdocs.yml")
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    for outside in ("benchmarks", "deploy", "weights"):  # the repository the hook resolves links in
        (tmp_path / outside).symlink_to(ROOT / outside)
    broken = {"no-such-page.md": "[a page](no-such-page.md)", "no-such-heading": "[a heading](api.md#no-such-heading)",
              "no-such-file.md": "[a file](/benchmarks/results/no-such-file.md)"}
    index = tmp_path / "docs" / "index.md"
    index.write_text(index.read_text() + "\n" + " ".join(broken.values()) + "\n")
    run = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert run.returncode != 0
    warnings = "\n".join(_warnings(run))
    assert all(target in warnings for target in broken), warnings


def test_the_readme_is_at_most_150_lines_and_its_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    links = [link for link in LINK.findall(text) if not link.startswith(("http://", "https://"))]
    for link in links:
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.exists(), link
        if anchor and target.suffix == ".md":
            prose = re.sub(r"```.*?```", "", target.read_text(), flags=re.S)  # a code block's comments are no headings
            headings = {slug(h) for h in re.findall(r"^#{1,6} (.+)$", prose, re.M)}
            assert anchor in headings, link
    # a newcomer's three links: to a plan, to the design of the cache, to the headline latency table
    assert {"docs/quickstart.md#one-plan-with-curl", "docs/design.md#tokens-and-the-action-centered-mask",
            "docs/performance.md#headline-latency"} <= set(links)
