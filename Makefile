# Every target sets itself up on a fresh machine: a .venv with bevjax installed
# editable (re-installed only when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo lint format bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest tests

demo: $(STAMP)
	$(PY) -m experiments.demo

lint: $(STAMP)
	$(PY) -m ruff check bevjax experiments scripts tests
	$(PY) -m ruff format --check bevjax experiments scripts tests

format: $(STAMP)
	$(PY) -m ruff format bevjax experiments scripts tests
	$(PY) -m ruff check --fix bevjax experiments scripts tests

bench: $(STAMP)
	$(PY) -m experiments.benchmarks.ops

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache
