# The README's commands. Every target sets up the environment first (idempotent).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup demo demo-picture test test-fast lint format bench clean

setup: $(STAMP)

# Torch first, as the CPU build 2.13.0 when the venv has none (a plain `torch` requirement
# would pull a multi-GB CUDA build); then the project and its test extra, editable.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The embedded default: synthetic data, tiny models, every stage (docs/running.md "The embedded default").
demo: setup
	$(PY) -m pipeline run

# The README's picture: a frame of overlay.mp4 from `stage=infer` with the demo's bundle (docs/overlay_frame.py).
demo-picture: demo
	$(PY) docs/overlay_frame.py

test: setup
	$(PY) -m pytest -q

# The edit-test loop: unit tests only (no CLI subprocess, no Ray, no training loop).
test-fast: setup
	$(PY) -m pytest -q -m "not slow"

# ruff (settings in pyproject.toml): lint and format check, as CI would see them.
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

bench: setup
	@for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf runs demo_data outputs multirun .pytest_cache
