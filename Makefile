# Two commands on a fresh machine: `make build-cola` (the main job) and `make test`.
# Each sets up .venv on first use. torch is installed first, pinned to the CPU build these machines
# carry (an unpinned torch would pull a multi-GB CUDA build).

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.cola-installed
# A config naming real dataset roots (see README "Building COLA from real data"); empty = the demo world.
COLA_CONFIG ?=
OUT ?= data/cola

.PHONY: setup test build-cola bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2

build-cola: $(STAMP)
	$(BIN)/cola-etl build $(if $(COLA_CONFIG),$(COLA_CONFIG),--demo) --out $(OUT)

bench: $(STAMP)
	$(BIN)/cola-etl bench

lint: $(STAMP)
	$(BIN)/ruff check schema pipeline converters training tests

clean:
	rm -rf data/demo $(OUT) .pytest_cache
