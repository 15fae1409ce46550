# Two entry points on a fresh clone: `make demo` (the main job) and `make test` (the test suite).
# Each creates the virtual environment .venv at the repository root when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean-venv

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The extensions are rebuilt when a C source changes, as when the project's settings do.
EXT_SOURCES := $(wildcard csweep_mj/*/*.c)
# TORCH_INDEX=https://download.pytorch.org/whl/cpu takes torch's CPU build (no CUDA download).
TORCH_INDEX ?=

$(STAMP): $(BIN)/python pyproject.toml $(EXT_SOURCES)
	$(BIN)/python -m pip install --quiet "torch==2.13.0" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet -e ".[test,ray,tensorboard,live,pettingzoo]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/csweep demo

# The fast tests again on the pure Python and torch paths (CSWEEP_NO_EXT=1: as where the
# extensions cannot be built); the whole suite passes that way too, in about twice the time.
NO_EXT_TESTS := tests/test_no_extensions.py tests/test_planner.py tests/test_gridworld.py \
	tests/test_agents.py tests/test_qnet.py tests/test_dm_env.py

# The tests run on every core (pytest-xdist); each test stands alone, so the split is free.
# worksteal: a worker that runs out takes queued tests from the other, so the long tests near
# the end of the suite do not leave a core idle (here: 681 s of wall for 1,318 s of tests on 2).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n auto --dist worksteal --durations=15
	CSWEEP_NO_EXT=1 $(BIN)/python -m pytest -n auto --dist worksteal $(NO_EXT_TESTS)

bench: $(STAMP)
	$(BIN)/csweep bench

clean-venv:
	rm -rf $(VENV)
