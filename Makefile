# gmmbo: `make test` and `make demo` create .venv when it is missing and install from pyproject.toml,
# pinned by requirements/test.lock (`make lock` regenerates it).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU torch wheel lies on disk on our machines; pip looks there first when it exists.
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)
STAMP := $(VENV)/.installed
# Every package of the test environment at the version CI last passed with: a pip
# constraints file (`pip freeze` of a fresh install of '.[all]'), so pyproject.toml stays the
# list of what is needed and the lock only says which versions.
LOCK := requirements/test.lock
# Coverage of the gmmbo package, the servers the tests start included ([tool.coverage.run]);
# the run fails below the floor: 94.2 % measured (2026-12-17, session 6) by `.ci/run` on a
# fresh clone, the whole suite (1,044 tests, 29.4 min of pytest on a quiet 2-core machine),
# less 2.2 points of margin for tests that move between runs. `make pytest COVERAGE=
# PYTEST_ARGS=tests/bo` runs a slice without it.
COVERAGE_FLOOR := 92
COVERAGE ?= --cov --cov-report=term --cov-fail-under=$(COVERAGE_FLOOR)
# The suite on every core (pytest-xdist): most tests keep one core busy (torch on one thread,
# a server in the same process), so one process left the other core idle. worksteal: a
# worker that runs out takes queued tests from the other, so the long tests do not leave
# one worker running alone at the end. `make pytest WORKERS=` runs it in one process.
# Measured 2026-12-25 (session 12, 1,248 tests, beside two nice-19 benchmarks): 25.8 min of
# pytest on 2 workers for 50.2 min of summed test time; coverage 94.9 % as in one process.
WORKERS ?= -n auto --dist worksteal

DIST ?= dist

.PHONY: test lint imports typecheck pytest demo dist lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --constraint $(LOCK) --upgrade pip

$(STAMP): pyproject.toml $(LOCK) | $(BIN)/python
	$(BIN)/python -m pip install --quiet $(FIND_LINKS) --constraint $(LOCK) -e '.[all]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The layer contracts in pyproject.toml's [tool.importlinter].
imports: $(STAMP)
	$(BIN)/lint-imports --no-cache

typecheck: $(STAMP)
	$(BIN)/mypy gmmbo benchmarks tests

pytest: $(STAMP)
	$(BIN)/python -m pytest $(WORKERS) $(COVERAGE) $(PYTEST_ARGS)

test: lint imports typecheck pytest

demo: $(STAMP)
	$(BIN)/gmmbo demo

# Resolve pyproject.toml's ranges afresh (newest releases inside the bounds) in a throwaway
# venv and freeze it. torch's local label (+cpu) is dropped: `torch==2.13.0` matches the
# wheel on disk and, elsewhere, PyPI's release of the same version.
lock:
	set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	$(PYTHON) -m venv "$$tmp/venv"; \
	"$$tmp/venv/bin/python" -m pip install --quiet --upgrade pip; \
	"$$tmp/venv/bin/python" -m pip install --quiet $(FIND_LINKS) -e '.[all]'; \
	{ echo "# The test environment's versions: a pip constraints file written by \`make lock\`"; \
	  echo "# (pip freeze of a fresh install of '.[all]'; CPython 3.11, Linux x86_64)."; \
	  "$$tmp/venv/bin/python" -m pip freeze --all --exclude-editable \
	    | grep -v '^gmmbo' | sed 's/^\(torch==[^+]*\)+.*/\1/'; } > $(LOCK).new; \
	mv $(LOCK).new $(LOCK)

# The wheel to install elsewhere: `pip install dist/gmmbo-*.whl` is the client (no torch).
# build/ is removed first: setuptools would otherwise pack files left from earlier builds.
dist: | $(BIN)/python
	rm -rf build
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation --wheel-dir $(DIST) .
	rm -rf build

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build $(DIST) .coverage .coverage.*
