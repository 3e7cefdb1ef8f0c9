# Two entry points, both self-contained on a fresh machine (Python 3.11+ with venv):
#   make run   - set up, then run the main job on the embedded default configuration
#   make test  - set up, then lint and run the test suite (the command .ci/run calls)
#   make lint  - ruff (lint and format check) and mypy, configured in pyproject.toml
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
VIEW_STAMP := $(VENV)/.installed-view

.PHONY: run test lint setup clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e '.[test,sweep]'
	touch $(STAMP)

# make test also installs the [view] extra (Rerun's viewer) for the browser tests; make run never needs it
$(VIEW_STAMP): $(STAMP)
	$(VENV)/bin/pip install --quiet -e '.[test,sweep,view]'
	touch $(VIEW_STAMP)

setup: $(STAMP)

run: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/handover up

# mypy reads the view's modules too, so lint needs the [view] extra installed
lint: $(VIEW_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint
	MUJOCO_GL=egl $(VENV)/bin/pytest -q

clean:
	rm -rf $(VENV)
