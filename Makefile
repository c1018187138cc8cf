# Two entry points: `make repro` (install + run the study) and `make test` (install + tests).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: install repro test bench
install: .install-stamp

.install-stamp: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip wheel
	$(BIN)/pip install -q -e '.[dev]'
	touch .install-stamp

repro: install
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro

test: install
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/python -m pytest -q --durations=10

bench: install
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done
