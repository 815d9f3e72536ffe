# Two commands: `make run` and `make test`. Both create .venv and install the project first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= deploy/beam-sim.toml

.PHONY: run test lint venv clean experiment

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

## run: the beam rig on the simulated backend, learning on-line in real time (Ctrl-C stops it cleanly)
run: $(STAMP)
	$(BIN)/hil run $(CONFIG) --summary var/run-summary.json

## test: lint and the whole test suite
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

## experiment: seed 000 Figs. 12/13 over 10 seeds in lockstep (summary and plots under var/)
experiment: $(STAMP)
	$(BIN)/hil experiment beam-learning --seeds 10 --summary var/beam-learning.json --plots var/plots

clean:
	rm -rf $(VENV) var build *.egg-info .pytest_cache .ruff_cache .hypothesis
