# Entry points: `make serve` (install the lab, run it), `make test-all` (install everything, run the whole
# suite, as CI does) and `make test` (the same without the tests marked slow: a developer's quick run).
# Both run the tests on PYTEST_WORKERS processes (pytest-xdist), each test file whole in one of them so a
# module's fixtures are built once; PYTEST_WORKERS=0 runs them in this process.
PYTHON ?= python3.11
PYTEST_WORKERS ?= 2
PYTEST_PARALLEL := -n $(PYTEST_WORKERS) --dist loadfile
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test test-all lint bench clean

$(VENV)/.base: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e .
	touch $@

$(VENV)/.dev: pyproject.toml $(VENV)/.base
	$(BIN)/pip install --quiet -e ".[train,sweep,dev]"
	touch $@

serve: $(VENV)/.base
	$(BIN)/khepera-lab serve $(ARGS)

test: $(VENV)/.dev
	$(BIN)/ruff check .
	$(BIN)/pytest -m "not slow" $(PYTEST_PARALLEL) $(PYTEST_ARGS)

test-all: $(VENV)/.dev
	bash scripts/ensure-chromium.sh
	$(BIN)/ruff check .
	$(BIN)/pytest $(PYTEST_PARALLEL) $(PYTEST_ARGS)

lint: $(VENV)/.dev
	$(BIN)/ruff check .

bench: $(VENV)/.dev
	$(BIN)/python benchmarks/sim_throughput.py

clean:
	rm -rf $(VENV)
