# Set-up and entry points. `make bench`, `make test`, `make test-fast` and `make lint` create the virtual
# environment on first use. `make test` (what CI runs) lints, then runs every test; `make test-fast` leaves
# out the tests marked `slow`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BENCH_ARGS ?=
PYTEST_ARGS ?=

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: bench test test-fast lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

bench: $(STAMP)
	$(BIN)/formation-bench compare --scenario case3 $(BENCH_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check --extend-exclude "$(VENV)" .

test: lint
	MPLBACKEND=Agg $(BIN)/python -m pytest $(PYTEST_ARGS)

test-fast: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python -m pytest -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
