site_name: planner_service
site_description: HTTP inference service for SV-WAM, a six-camera world-action driving planner on Wan2.2
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Overview: index.md
  - Quickstart: quickstart.md
  - API: api.md
  - Operations: operations.md
  - Scaling out: scaling.md
  - Performance: performance.md
  - The demo world: demo.md
  - MCAP logs: mcap.md
  - Design: design.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
# Pages link repository files outside docs/ (results, manifests) by their path from the repository root,
# `/benchmarks/results/index.md`: GitHub resolves such a link in the repository, MkDocs leaves it as it is
# (absolute_links: ignore) and the hook below fails the build when the file is not there. A relative link is a
# link to a page and must resolve among the pages and their headings, or the strict build fails.
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: ignore
    unrecognized_links: warn
exclude_docs: |
  /hooks/
hooks:
  - docs/hooks/repository_links.py
