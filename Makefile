# Two commands: `make run` and `make test`. Both create .venv and install the project first: `make run`
# the daemon alone (what a rig needs), `make test` also the extras the tests use (pybullet, Gymnasium,
# the test tools). pip shows what it downloads and installs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
STAMP_TEST := $(VENV)/.installed-test
CONFIG ?= deploy/beam-sim.toml
# Extra options for the hil run of `make run` and `make emulate`, e.g. ARGS="--fresh --no-api".
ARGS   ?=

.PHONY: run test lint venv clean experiment emulate bench-wire screenshots

$(VENV)/bin/python:
	@echo "make: creating $(VENV) with $(PYTHON)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip

$(STAMP): pyproject.toml | $(VENV)/bin/python
	@echo "make: installing hil into $(VENV) (the daemon and its dependencies)"
	$(BIN)/python -m pip install -e .
	@echo "make: compiling the fast core's kernels (numba, cached on disk: once per machine)"
	$(BIN)/hil kernels --quiet
	touch $(STAMP)

$(STAMP_TEST): $(STAMP) pyproject.toml
	@echo "make: installing the extras the tests use: bullet (pybullet, about 280 MB installed), gym, cluster (Ray, about 250 MB), test"
	$(BIN)/python -m pip install -e '.[bullet,gym,cluster,test]'
	touch $(STAMP_TEST)

venv: $(STAMP)

TOKEN ?= var/dashboard.token

## run: the beam rig on the simulated backend, learning on-line in real time, telemetry on Zenoh
## (tcp/127.0.0.1:7447) and the dashboard on http://127.0.0.1:8080/ (Ctrl-C stops it cleanly)
run: $(STAMP) $(TOKEN)
	@echo "dashboard: http://127.0.0.1:8080/  (e-stop/clear token: $$(cat $(TOKEN)))"
	$(BIN)/hil run $(CONFIG) --token-file $(TOKEN) --summary var/run-summary.json $(ARGS)

$(TOKEN):
	mkdir -p $(dir $(TOKEN))
	umask 077 && $(BIN)/python -c 'import secrets; print(secrets.token_urlsafe(24))' > $(TOKEN)

## test: lint, the type check and the whole test suite
test: $(STAMP_TEST)
	$(BIN)/ruff check .
	$(BIN)/python -m mypy
	$(BIN)/python -m pytest -q --durations=25

lint: $(STAMP_TEST)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m mypy

## experiment: seed 000 Figs. 12/13 over 10 seeds in lockstep (summary and plots under var/)
experiment: $(STAMP)
	$(BIN)/hil experiment beam-learning --seeds 10 --summary var/beam-learning.json --plots var/plots

## emulate: the beam rig emulated behind slcan on a pty, and the daemon running against it over the wire
## (Ctrl-C stops the daemon first, safe command and checkpoint, then the emulator)
emulate: $(STAMP)
	mkdir -p var/emulator
	@# The emulator runs in the background, where the shell ignores SIGINT for it (and hil emulate keeps
	@# it ignored): Ctrl-C reaches the daemon, which stops cleanly; then the EXIT trap stops the emulator.
	$(BIN)/hil emulate deploy/beam-sim.toml --transport can:slcan:pty --link var/emulator/beam-slcan \
		--summary var/emulator/emulator.json & emu=$$!; \
	trap 'kill -TERM $$emu 2>/dev/null; wait $$emu' EXIT; trap 'exit 130' INT TERM; \
	for i in $$(seq 1 500); do [ -e var/emulator/beam-slcan ] && break; sleep 0.02; done; \
	$(BIN)/hil run deploy/beam-emulated.toml --summary var/emulator/run-summary.json $(ARGS)

## bench-wire: command-to-sensor round trip over slcan-pty, udp-multicast (in a network namespace), serial-pty
bench-wire: $(STAMP)
	mkdir -p var
	unshare -rn sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && \
		$(BIN)/hil bench wire-roundtrip --summary var/bench-wire.json'

## screenshots: docs/img/dashboard.png and docs/img/plot.png from a 40 s run of the simulated beam
## (headless Chromium on the dashboard, hil record and hil plot; see deploy/screenshots.py)
screenshots: $(STAMP_TEST)
	$(BIN)/python deploy/screenshots.py --out docs/img

clean:
	rm -rf $(VENV) var build *.egg-info .pytest_cache .ruff_cache .mypy_cache .hypothesis
