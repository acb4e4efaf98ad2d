# Two commands for a new user: `make run` (the main job) and `make test` (the test suite).
# Both build .venv on first use; torch is pinned to the CPU build that lies on this disk
# (an unpinned torch pulls a multi-GB CUDA build; on a GPU machine, install your torch first).

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.vrkit-installed
TORCH  ?= torch==2.13.0
RECIPE ?= recipes/pitch_sweep.yaml

.PHONY: run test plan bench gpu-check clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/vrkit run $(RECIPE)

test: $(STAMP)
	$(BIN)/python -m pytest -q

plan: $(STAMP)
	$(BIN)/vrkit run $(RECIPE) --plan

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# One table on a CUDA machine in at most 5 minutes (benchmarks/gpu_check.py); one line and exit 0 without CUDA.
gpu-check: $(STAMP)
	$(BIN)/python benchmarks/gpu_check.py

clean-venv:
	rm -rf $(VENV)
