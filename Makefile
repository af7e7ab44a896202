# The README's commands. Every target sets up the environment first (idempotent).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

LOCK   := requirements/lock.txt
TORCH  := requirements/torch.txt

.PHONY: setup lock demo demo-picture test test-fast test-e2e check-real-size test-durations lint format bench clean

setup: $(STAMP)

# The locked environment: every release exact, every file checked against its hash
# ($(LOCK), written by `make lock`), so two machines a month apart install the same bytes.
# pyproject.toml keeps its ranges: they are what a user installs vidihand against.
#
# Torch is the one package outside the lock, pinned by version only ($(TORCH)). Its build
# depends on the machine: here pip's find-links (/opt/wheels) holds the CPU build 2.13.0+cpu, a
# local wheel whose hash is not PyPI's, while elsewhere pip finds PyPI's build of 2.13.0 (CUDA on
# Linux, with nvidia-* dependencies that the CPU build does not have). A hash of either file would
# refuse the other machine's, so the lock leaves torch out and it is installed after the lock:
# the dependencies they share are the lock's by then, so pip adds torch (and, for a CUDA build,
# its nvidia-* libraries) and changes nothing else.
#
# 1. the lock, hash-checked; --no-deps: the lock is the whole set, nothing is resolved again
#    (it also brings the locked pip, setuptools and wheel);
# 2. torch at the pinned version, whichever build pip's configuration finds;
# 3. the project itself, editable, without dependencies and built with the locked setuptools;
# 4. pip check: fails when pyproject.toml asks for something the lock lacks (run `make lock`).
# The stamp depends on the lock, so a changed lock reinstalls. The lock is resolved on Linux,
# Python 3.11 (its header); another Python may need `make lock` run there.
$(STAMP): pyproject.toml $(LOCK) $(TORCH)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes --no-deps -r $(LOCK)
	$(PY) -m pip install --quiet -r $(TORCH)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check || { echo "make setup: $(LOCK) does not satisfy pyproject.toml; run make lock" >&2; exit 1; }
	touch $(STAMP)

# Refresh $(LOCK) after a change to pyproject.toml's dependencies or to requirements/*.in.
# pip-compile keeps the pins already in the lock where they still fit; to move them, e.g.
# `make lock LOCK_ARGS=--upgrade` (every package) or `LOCK_ARGS="--upgrade-package ray"`.
# Why pip-tools and not uv: uv has its own resolver and installer, which do not read pip's
# configuration, so they do not see this machine's find-links CPU torch wheel; a plain `torch`
# requirement resolved by uv pulls a multi-GB CUDA build from PyPI. pip-compile resolves with
# pip's own finder and configuration (find-links, extra indexes, the constraint file), exactly
# what `make setup` then installs with. pip-tools is installed into the venv when missing (it is
# in the dev extra, not in the lock: the lock is what the project and its tests run on).
lock:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import piptools" 2>/dev/null || $(PY) -m pip install --quiet "pip-tools>=7.4"
	CUSTOM_COMPILE_COMMAND="make lock" $(PY) -m piptools compile --quiet --generate-hashes \
	  --extra test --strip-extras --unsafe-package torch --no-emit-index-url --no-emit-find-links \
	  $(LOCK_ARGS) --output-file $(LOCK) pyproject.toml requirements/lock.in

# The embedded default: synthetic data, tiny models, every stage (docs/running.md "The embedded default").
demo: setup
	$(PY) -m pipeline run experiment=demo

# The README's picture: a qualitative panel of the demo's evaluation, ground truth beside ours (docs/overlay_frame.py).
demo-picture: demo
	$(PY) docs/overlay_frame.py

# Two pytest workers (pytest-xdist), one test file each at a time: a file's module fixtures are
# built once, and while one worker's CLI run waits on Ray (actor and Ray Train start-up, polls)
# the other computes. Measured 1.35x on the four heaviest CLI files on this 2-core machine.
# --no-loadscope-reorder: files go out in collection order, longest first (tests/conftest.py's
# LONGEST_FIRST), not xdist's default of most tests first (which left the one-test end-to-end
# file, the longest, for last).
PYTEST_WORKERS ?= 2
XDIST := -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder
test: setup node_modules/.package-lock.json
	$(PY) -m pytest -q $(XDIST) -m "not e2e"

# The Node tools of the tests (package.json: the Khronos glTF validator), exactly as package-lock.json
# pins them; without npm the glTF validator test is skipped and says so.
node_modules/.package-lock.json: package.json package-lock.json
	if command -v npm >/dev/null; then npm ci --no-audit --no-fund; else echo "npm not found: tests/test_motion_gltf.py will skip the glTF validator"; fi

# The long end-to-end scenarios (tests/e2e/, every one marked e2e: a whole experiment on every
# dataset, concurrent sweeps, the documented commands replayed, the object-store runs). Not in the
# inner loop; CI runs them after make test. Only tests/e2e/ is collected (tests/conftest.py refuses
# an e2e test outside it, or one inside it without the marker).
test-e2e: setup node_modules/.package-lock.json
	$(PY) -m pytest -q $(XDIST) -m e2e tests/e2e

# The real Wan2.1-VACE-1.3B architecture (random weights) through the CLI on the CPU: extract at
# L15_s34 and a VACE layer, a bundle, infer (tests/real_size/check.py). The 4.6 GB model folder is
# written once under .cache/real_size/ (ignored by git) and reused. Add REAL_SIZE_ARGS=--finetune
# for one real-size fine-tune step (float32 on the CPU: about 17 GiB), or --finetune=auto (the
# step when the memory is there, else said and skipped). CI runs
# REAL_SIZE_ARGS="--finetune=auto --step 2": the taps at step 2, 3 transformer calls in extract
# instead of 35 to step 34, the same code path; the full check is the by-hand command.
REAL_SIZE_ARGS ?=
check-real-size: setup
	$(PY) tests/real_size/check.py $(REAL_SIZE_ARGS)

# The edit-test loop: unit tests only (no CLI subprocess, no Ray, no training loop), on the same
# two xdist workers: 488 tests in 2 min 57 s (3 min 51 s in one process, over its 3-minute budget).
test-fast: setup node_modules/.package-lock.json
	$(PY) -m pytest -q $(XDIST) -m "not slow and not e2e"

# The whole suite, then its 15 slowest tests (setup and call timed apart): where the time goes.
test-durations: setup
	$(PY) -m pytest -q $(XDIST) -m "not e2e" --durations=15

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
