# Set-up and the two entry points. `make run` and `make test` create the virtual environment in
# .venv and install the locked dependencies (requirements.lock) the first time, then reuse it.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean

$(STAMP): requirements.lock pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is required")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

## run: the main job on the embedded default (MuJoCo Nigel plant, local runner)
run: $(STAMP)
	$(BIN)/testbed calibrate

## test: lint, then the whole test suite
test: $(STAMP)
	$(BIN)/ruff check testbed tests benchmarks
	$(BIN)/ruff format --check testbed tests benchmarks
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/plant_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
