# gmmbo: `make test` and `make demo` create .venv when it is missing and install from pyproject.toml.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU torch wheel lies on disk on our machines; pip looks there first when it exists.
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)
STAMP := $(VENV)/.installed

DIST ?= dist

.PHONY: test lint typecheck pytest demo dist clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet $(FIND_LINKS) -e '.[all]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy gmmbo benchmarks

pytest: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

test: lint typecheck pytest

demo: $(STAMP)
	$(BIN)/gmmbo demo

# The wheel to install elsewhere: `pip install dist/gmmbo-*.whl` is the client (no torch).
# build/ is removed first: setuptools would otherwise pack files left from earlier builds.
dist: | $(BIN)/python
	rm -rf build
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation --wheel-dir $(DIST) .
	rm -rf build

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build $(DIST)
