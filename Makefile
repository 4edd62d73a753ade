# Two commands a fresh machine needs: `make demo` and `make test`. Both create .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-fast lint format bench clean

setup: $(STAMP)

# torch is installed first and by exact pin: pip then takes the CPU wheel on this machine's
# disk instead of resolving a multi-GB CUDA build for the unpinned request of a dependency.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/opfor validate behaviors/*.yaml arenas/*.yaml
	$(BIN)/opfor show behaviors/killbox_fsm.yaml
	$(BIN)/opfor run behaviors/killbox_fsm.yaml --episodes 5 --seed 0

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -n 2

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python tools/bench/arena.py

clean:
	rm -rf $(VENV) build *.egg-info
