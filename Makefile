# Two entry points, both self-contained on a fresh machine (Python 3.11+ with venv and pip):
#   make run       - install from uv.lock, then run the main job on the embedded default configuration
#   make test      - install from uv.lock (test extras too), check the lock, lint, and run the whole suite
#   make test-fast - install and check the lock as make test, no lint, then only the unit and inprocess tiers
#                    (no process started, no Zenoh session; docs/testing.md)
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
# bytecode cached (__pycache__/, ignored by git) even where the shell turns it off: every test process and
# service child would otherwise compile the project and rewrite the tests' asserts again (14.5 s of CPU per
# pytest process measured, 3.9 s cached)
unexport PYTHONDONTWRITEBYTECODE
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

# the unit and inprocess tiers on two pytest-xdist workers (--dist loadgroup: a module, or a group of modules
# that share a session run, stays on one worker); the live tier after them, serially (its tests time real
# processes), also when the first run failed; make test prints the first run's tier lines again after the
# live tier's and fails when either run failed (docs/testing.md)
FAST := -n 2 --dist loadgroup -m 'unit or inprocess'
FAST_TIERS := .pytest_cache/tiers-unit-inprocess.txt

test: check-lock lint
	rm -f $(FAST_TIERS); MUJOCO_GL=egl $(VENV)/bin/pytest -q $(FAST) --tiers-file $(FAST_TIERS); fast=$$?; \
	MUJOCO_GL=egl $(VENV)/bin/pytest -q -m live; live=$$?; \
	echo "make test: unit and inprocess (two workers) exit $$fast, live exit $$live"; cat $(FAST_TIERS); \
	[ $$fast -eq 0 ] && [ $$live -eq 0 ]

test-fast: check-lock $(TEST_STAMP)
	MUJOCO_GL=egl $(VENV)/bin/pytest -q $(FAST)

lock: | $(UV)
	$(UV) lock --upgrade
	@echo "uv.lock moved; run make test, then commit pyproject.toml and uv.lock together"

clean:
	rm -rf $(VENV) .uv
