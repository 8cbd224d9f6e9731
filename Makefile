# The two commands a newcomer types: `make run` and `make test`.
# Both create or refresh .venv/ when pyproject.toml changed, then run.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCENARIO ?= paper-exp1
ARGS ?=

.PHONY: run test lint typecheck unit setup clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -c "from shared.vision import robust, surf; surf.warm_up(); robust.warm_up()"  # compile the kernels once
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/vservo run --scenario $(SCENARIO) $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check shared services deploy tests
	$(BIN)/ruff format --check shared services deploy tests

typecheck: $(STAMP)
	$(BIN)/mypy shared services deploy tests

test: lint typecheck
	$(BIN)/python -m pytest -q --durations=25 tests

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
