# Two-command quick start: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv (and install gaitsam with its dependencies) when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint format install clean

$(STAMP): pyproject.toml setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,opensim]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/gaitsam demo

test: $(STAMP)
	$(BIN)/python -m pytest

# The slow tests include real-time live chains (LSL, replay): one process, so they are not starved of CPU.
test-all: $(STAMP)
	$(BIN)/python -m pytest -m '' -n 0

lint: $(STAMP)
	$(BIN)/ruff check src factors tests scripts
	$(BIN)/ruff format --check src factors tests scripts

format: $(STAMP)
	$(BIN)/ruff format src factors tests scripts
	$(BIN)/ruff check --fix src factors tests scripts

clean:
	rm -rf $(VENV) build dist src/*.egg-info
