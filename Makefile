# Two entry points, both self-contained on a fresh machine (Python 3.11+ with venv and pip):
#   make run       - install from uv.lock, then run the main job on the embedded default configuration
#   make test      - install from uv.lock (test extras too), check the lock, lint, and run the whole suite
#   make test-fast - the same, but only the unit and in-process tiers (no service processes)
#   make lint      - ruff (lint and format check) and mypy, configured in pyproject.toml
#   make lock      - move the pins in uv.lock to the newest versions pyproject.toml allows
# Every package, the lint and type tools included, is pinned in uv.lock: what you install is what CI was green
# with. uv itself is pinned below and installed from the registry into .uv/ (any uv already on PATH is not used).
PY ?= python3
UV_VERSION := 0.13.15
VENV := .venv
UV := .uv/bin/uv
# the machine's Python, never one downloaded by uv; the project's venv in .venv
export UV_PYTHON_DOWNLOADS := never
export UV_PROJECT_ENVIRONMENT := $(VENV)
RUN_STAMP := $(VENV)/.synced-run
TEST_STAMP := $(VENV)/.synced-test

.PHONY: run test test-fast lint lock check-lock setup clean

$(UV):
	$(PY) -m venv .uv
	.uv/bin/pip install --quiet 'uv==$(UV_VERSION)'

# make run needs the base dependencies only; --inexact keeps the test extras if make test installed them
$(RUN_STAMP): uv.lock pyproject.toml | $(UV)
	$(UV) sync --locked --inexact --python $(PY)
	touch $@

# the test extras: pytest, ruff, mypy, the sweep's Dask and the view's Rerun (mypy reads the view's modules)
$(TEST_STAMP): uv.lock pyproject.toml | $(UV)
	$(UV) sync --locked --all-extras --python $(PY)
	touch $@ $(RUN_STAMP)

setup: $(TEST_STAMP)

run: $(RUN_STAMP)
	MUJOCO_GL=egl $(VENV)/bin/handover up

# fails when uv.lock no longer matches pyproject.toml (run make lock, then commit both)
check-lock: | $(UV)
	$(UV) lock --check

lint: $(TEST_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: check-lock lint
	MUJOCO_GL=egl $(VENV)/bin/pytest -q

test-fast: check-lock $(TEST_STAMP)
	MUJOCO_GL=egl $(VENV)/bin/pytest -q -m 'unit or inprocess'

lock: | $(UV)
	$(UV) lock --upgrade
	@echo "uv.lock moved; run make test, then commit pyproject.toml and uv.lock together"

clean:
	rm -rf $(VENV) .uv
