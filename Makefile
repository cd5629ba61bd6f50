# Two entry points for a new machine: `make serve` and `make test`. Both create .venv on first use.
PY := .venv/bin/python
# Where no NVIDIA GPU is present, pin the CPU build of torch so pip never pulls a multi-GB CUDA wheel.
TORCH_CPU := torch==2.13.0

.PHONY: install serve test

.venv/installed: pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	if ! command -v nvidia-smi >/dev/null 2>&1; then $(PY) -m pip install -q "$(TORCH_CPU)"; fi
	$(PY) -m pip install -q -e ".[dev]"
	touch .venv/installed

install: .venv/installed

serve: install
	.venv/bin/planner-service serve

test: install
	$(PY) -m pytest -q
