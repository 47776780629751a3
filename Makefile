# The two commands of the README: `make demo` (the sim profile) and `make test`; `make check`
# runs the style and type gates. Each bootstraps .venv from pyproject.toml on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: demo test test-fast check format references clean

# Independent LLRP client for the conformance tests. sllurp is GPL-3.0, so it lives in its own
# environment, is run as a separate process, and is never imported by rfidnav.
SLLURP := .venv-sllurp
$(SLLURP)/bin/.installed:
	$(PYTHON) -m venv $(SLLURP)
	$(SLLURP)/bin/pip install --quiet sllurp==3.0.5
	touch $@

# Foxglove's published JSON Schemas (npm @foxglove/schemas), which tests/test_foxglove.py
# validates rfidnav's Foxglove messages against; fetched with the machine's npm, not committed.
FOXGLOVE_SCHEMAS := $(VENV)/foxglove-schemas-2.1.0.json
$(FOXGLOVE_SCHEMAS):
	mkdir -p $(VENV)
	tools/foxglove_schemas.sh 2.1.0 $@

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "rfidnav needs Python >= 3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/rfidnav up --profile sim

test: $(BIN)/.installed $(SLLURP)/bin/.installed $(FOXGLOVE_SCHEMAS)
	$(BIN)/python -m pytest

test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -m 'not slow'

check: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	PYTHON=$(BIN)/python tools/typecheck.sh

format: $(BIN)/.installed
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# Regenerate the stored replay references on purpose (after a deliberate change to a core's maths).
references: $(BIN)/.installed
	$(BIN)/python -m tests.replay_references

clean:
	rm -rf $(VENV) $(SLLURP) runs .pytest_cache .hypothesis .mypy_cache .ruff_cache build
