"""Every place the code, the README or a docs page cites the design (docs/design.md#<heading>, or design.md#<heading>
from a page beside it) names a heading that exists there."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CITATION = re.compile(r"docs/design\.md#([a-z0-9-]+)")
PAGE_LINK = re.compile(r"\]\(design\.md#([a-z0-9-]+)\)")  # a docs page's link to the design


def slug(heading: str) -> str:
    """GitHub's and MkDocs' anchor of a markdown heading."""
    return re.sub(r"[^a-z0-9 -]", "", heading.lower()).replace(" ", "-")


def test_every_design_citation_names_a_heading_of_docs_design_md():
    text = (ROOT / "docs" / "design.md").read_text()
    anchors = {slug(m) for m in re.findall(r"^#{2,3} (.+)$", text, re.M)}
    cited = {}
    for path in [*ROOT.glob("planner_service/**/*.py"), *ROOT.glob("tests/*.py"), ROOT / "README.md"]:
        for anchor in CITATION.findall(path.read_text()):
            cited.setdefault(anchor, path.relative_to(ROOT))
    for path in (ROOT / "docs").glob("*.md"):
        for anchor in PAGE_LINK.findall(path.read_text()):
            cited.setdefault(anchor, path.relative_to(ROOT))
    assert len(cited) >= 5  # the model, checkpoint, stages, real-time contract and training form cite it
    missing = {a: str(p) for a, p in cited.items() if a not in anchors}
    assert not missing, f"cited but not a heading of docs/design.md: {missing}"
