# gtl-pipeline: `make test` and `make iteration` work on a fresh machine (Python 3.11, pip, gcc).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN     = $(VENV)/bin
CONFIG ?= configs/swingup.yaml
RUN_DIR ?= runs/$(basename $(notdir $(CONFIG)))
STAMP   = $(VENV)/.installed

.PHONY: setup test test-fast iteration evaluate inspect bench clean-venv

$(BIN)/python:
	@test -n "$(PYTHON)" || { echo "need python3.11 (or PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# torch is pinned to 2.13.0 (the CPU build on this machine's disk); any other spec pulls GBs of CUDA wheels.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)

# the whole suite on two processes (pytest-xdist): CI's machine has 2 cores, and one process left one idle
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2

# the edit-test loop: everything but the end-to-end runs and the walking solves (tests marked slow),
# spread over two processes (pytest-xdist); `make test` is the whole suite, as CI runs it
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -n 2

iteration: $(STAMP)
	$(BIN)/gtl iteration --config $(CONFIG) --run-dir $(RUN_DIR)
	$(BIN)/gtl inspect $(RUN_DIR)

evaluate: $(STAMP)
	$(BIN)/gtl evaluate --run-dir $(RUN_DIR)

inspect: $(STAMP)
	$(BIN)/gtl inspect $(RUN_DIR)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_orchestration.py

clean-venv:
	rm -rf $(VENV)
