# `make train` and `make test` create .venv on first use and install hybridq into it
# with constraints.txt (the tested versions; it says where the CPU torch wheel comes from).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# pytest-xdist workers: one per CPU (the suite takes about half as long on 2 cores as on 1)
TEST_WORKERS ?= auto
STAMP := $(VENV)/.installed

.PHONY: train test lint format bench clean clean-kernels venv

$(STAMP): pyproject.toml constraints.txt Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,joblib,submitit,gym,sb3,tune]'
	touch $(STAMP)

venv: $(STAMP)

train: $(STAMP)
	$(PY) -m hybridq.train $(ARGS)

test: $(STAMP)
	$(PY) -m ruff check hybridq tests notebooks
	$(PY) -m ruff format --check hybridq tests notebooks
	$(PY) -m pytest -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check hybridq tests notebooks

format: $(STAMP)
	$(PY) -m ruff format hybridq tests notebooks
	$(PY) -m ruff check --fix hybridq tests notebooks

bench: $(STAMP)
	$(PY) -m hybridq.bench $(ARGS)

# the compiled kernels' cache only (hybridq drops it itself when a kernel module changes:
# world/kernels.py drop_stale_kernels); `clean` also removes the venv
clean-kernels:
	find hybridq -name '*.nbi' -delete -o -name '*.nbc' -delete -o -name 'kernel-sources.sha256' -delete

clean: clean-kernels
	rm -rf $(VENV) .pytest_cache .ruff_cache
