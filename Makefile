# torchsph: the two set-up commands are `make run` and `make test`; both create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch is pinned for this install path (the CPU wheel on disk); the package itself asks for a range
TORCH ?= torch==2.13.0
ARGS ?=

.PHONY: install run test test-all lint format bench clean

$(BIN)/torchsph: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[dev,mpi]"
	@touch $@

install: $(BIN)/torchsph  ## create .venv and install torchsph with the test tools

# `make run`: the first run, the 2D dam break at dx = 0.02 m to t = 0.7 s through the wall
# impact (conf/experiment/first_run.yaml); `make run ARGS='...'` runs `torchsph ...` instead
# (the config's defaults with those overrides: ARGS='experiment=first_run ...' keeps the first
# run's settings)
FIRST_RUN := experiment=first_run

run: install  ## the first run: the 2D dam break through the wall impact (~80 s CPU with install)
	$(BIN)/torchsph $(if $(strip $(ARGS)),$(ARGS),$(FIRST_RUN))

test: install  ## the default test run (fast tests; slow/gpu ones are deselected)
	$(BIN)/python -m pytest -q $(ARGS)

test-all: install  ## everything that runs without a GPU, slow validations included
	$(BIN)/python -m pytest -q -m "not gpu" $(ARGS)

lint: install
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

bench: install  ## throughput benchmark (writes runs/bench/throughput.json)
	$(BIN)/python benchmarks/throughput.py $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .ruff_cache
