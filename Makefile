# Two entry points: `make serve` (install the lab, run it) and `make test` (install everything, run the suite).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test lint bench clean

$(VENV)/.base: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e .
	touch $@

$(VENV)/.dev: pyproject.toml $(VENV)/.base
	$(BIN)/pip install --quiet -e ".[train,dev]"
	touch $@

serve: $(VENV)/.base
	$(BIN)/khepera-lab serve $(ARGS)

test: $(VENV)/.dev
	bash scripts/ensure-chromium.sh
	$(BIN)/ruff check .
	$(BIN)/pytest $(PYTEST_ARGS)

lint: $(VENV)/.dev
	$(BIN)/ruff check .

bench: $(VENV)/.dev
	$(BIN)/python benchmarks/sim_throughput.py

clean:
	rm -rf $(VENV)
