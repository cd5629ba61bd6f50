"""MkDocs hook: the docs' links to repository files outside docs/ are written from the repository root
(`/benchmarks/results/index.md`, `/deploy/kubernetes.yaml`), as GitHub resolves them. MkDocs leaves absolute links
as they are, so this hook checks each one names a file of the repository (a warning, which fails
`mkdocs build --strict`, otherwise) and copies the file into the built site at the same path, so the link also
works on a site served from its root (`mkdocs serve`)."""

import logging
import re
import shutil
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.repository_links")
# [text](/path) or [text](/path#anchor): markdown links from the repository root; images and code spans alike.
ROOT_LINK = re.compile(r"\]\((/[^)\s#]+)(?:#[^)\s]*)?\)")
_linked: set[str] = set()


def on_pre_build(config):
    _linked.clear()


def on_page_markdown(markdown, page, config, files):
    root = Path(config.config_file_path).parent
    for path in ROOT_LINK.findall(markdown):
        if (root / path.lstrip("/")).is_file():
            _linked.add(path.lstrip("/"))
        else:
            log.warning("Doc file '%s' links '%s', which is not a file of the repository.", page.file.src_uri, path)
    return markdown


def on_post_build(config):
    root = Path(config.config_file_path).parent
    for path in sorted(_linked):
        target = Path(config.site_dir) / path
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(root / path, target)
