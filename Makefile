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
	# compile the kernels once (the caches of an older checkout name its modules otherwise),
	# SURF's and the estimator's and matcher's in two processes at once: 21 s instead of 34
	find shared -path '*/__pycache__/*.nb[ic]' -delete
	$(BIN)/python -c "from vservo.shared.vision import surf; surf.warm_up()" & surf=$$!; \
	$(BIN)/python -c "from vservo.shared.vision import matching, robust; robust.warm_up(); matching.warm_up()"; \
	rest=$$?; wait $$surf && test $$rest -eq 0
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/vservo run --scenario $(SCENARIO) $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check shared services deploy tests
	$(BIN)/ruff format --check shared services deploy tests

typecheck: $(STAMP)
	$(BIN)/mypy vservo tests  # the code by its installed name (vservo/ links to the folders)

# The suite on $(JOBS) workers (tests that share a costly module fixture on one), then the few
# marked `alone`, which need the machine to themselves (the kernel's CPU latency requests,
# and real-time pre-flight checks, whose probes a machine loaded three times over answers late).
JOBS ?= 3
test: lint typecheck
	$(BIN)/python -m pytest -q -n $(JOBS) --dist loadgroup -m "not alone" --durations=25 \
		--vservo-baselines tests/data/golden.rrd tests; \
	status=$$?; \
	$(BIN)/python -m pytest -q -n 0 -m alone tests || status=1; \
	exit $$status

# Everyday work: the tests not marked slow (no whole stack, no long bench), in a few minutes.
# CI runs `make test`, every test.
unit: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" tests

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
