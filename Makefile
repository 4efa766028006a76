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

# The issue-16 numbers, each section a program of experiments/benchmarks (CPU sizes; the GPU
# ones are scripts/gpu_check.py): the deformable op at the tiny and base shapes with the
# torch grid_sample side by side (base: one run per round, seconds each), the tiny head
# against the official PyTorch head at BEV 50 and 200 (both need torch: the `bench` extra
# or ../shared/reference/setup.sh's venv; each prints a skip line without it), and peak
# host memory of the demo's training process and a base forward. About 25 min on 2 cores.
bench: $(STAMP)
	@echo "== deformable attention op, tiny shapes (bevjax vs torch grid_sample) =="
	$(PY) -m experiments.benchmarks.ops --ops_shapes=tiny --ops_reps=5
	@echo "== deformable attention op, base shapes (library path only) =="
	$(PY) -m experiments.benchmarks.ops --ops_shapes=base --ops_impls=chunked --ops_reps=1 --ops_rounds=2
	@echo "== tiny head vs the official PyTorch head (CPU), BEV 50 and BEV 200 =="
	$(PY) -m experiments.benchmarks.head
	$(PY) -m experiments.benchmarks.head --head_bev=200
	@echo "== peak host memory =="
	$(PY) -m experiments.benchmarks.memory

clean:
	rm -rf $(VENV) .jax_cache .pytest_cache
