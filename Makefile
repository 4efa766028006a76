# Every target sets itself up on a fresh machine: a .venv with the locked versions of
# requirements.lock and bevjax installed editable (re-installed when pyproject.toml or the
# lock changes). `make lock` refreshes the lock from a fresh install of pyproject.toml.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo lint format bench clean lock

$(STAMP): pyproject.toml requirements.lock
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	touch $(STAMP)

lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install -q --upgrade pip
	.lock-venv/bin/python -m pip install -q -e '.[dev]'
	sed -n '1,3p' requirements.lock > requirements.lock.new
	.lock-venv/bin/python -m pip freeze --exclude-editable | grep -v '^#' >> requirements.lock.new
	mv requirements.lock.new requirements.lock
	rm -rf .lock-venv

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
