# Two entry points for a new machine: `make serve` and `make test`. Both create .venv on first use.
PY := .venv/bin/python
# torch is installed first, by tools/install_torch.py: where no NVIDIA GPU is present, the CPU build from the
# PyTorch CPU wheel index (pip's configured index if that one cannot be reached), so pip never pulls the
# multi-GB CUDA wheels; with a GPU, from pip's configured index.
TORCH := torch==2.13.0

.PHONY: install serve test

.venv/installed: pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) tools/install_torch.py "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev]"
	touch .venv/installed

install: .venv/installed

serve: install
	.venv/bin/planner-service serve

# One pytest worker per core, each with one torch/OpenMP thread: a worker's own thread pool per core
# oversubscribes them (measured on 2 cores: 530 s with torch's default threads, 418 s with one). A test file runs
# whole on one worker, so its module fixtures (servers, the Ray cluster) start once. The browser test of /docs
# wants a headless Chromium (tools/install_browser.sh: Debian's).
test: install
	sh tools/install_browser.sh
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n auto --dist loadfile
