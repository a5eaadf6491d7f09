# Two commands do all the set-up on a fresh machine with Python 3.11:
#   make demo   creates .venv, installs torch==2.13.0 (CPU build) first, then the project,
#               then runs the whole pipeline on the embedded default configuration.
#   make test   the same install if needed, then the fast test suite.
# Every install goes through the lock (constraints.txt): a fresh machine resolves exactly the
# versions that were tested. `make lock` regenerates it from pyproject.toml.
PYTHON ?= python3.11
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
TORCH  ?= torch==2.13.0
LOCK    = constraints.txt
PIP     = $(PY) -m pip install -q -c $(LOCK)
DEMO_OUT ?= runs/demo
# Extra arguments for the demo, e.g. `make demo DEMO_ARGS=--quick`.
DEMO_ARGS ?=

.PHONY: install demo test test-slow test-all lint format typecheck bench clean lock check-lock

$(STAMP): pyproject.toml $(LOCK)
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) --upgrade pip setuptools
	# torch first: otherwise pip resolves `torch` to a multi-GB CUDA build.
	$(PIP) "$(TORCH)"
	# the build backend comes from the lock too (no isolated build env resolving its own)
	$(PIP) --no-build-isolation -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/motionlm demo --out $(DEMO_OUT) $(DEMO_ARGS)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -n 2 --dist loadfile

test-slow: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -m slow -n 2 --dist loadfile

test-all: test test-slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) -m bench.run --out bench/results

# Regenerate the lock: a clean venv resolves pyproject.toml afresh (newest releases inside its
# bounds), its `pip freeze` becomes constraints.txt. Then run the tests and commit both files.
lock:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3)"; exit 1; }
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install -q --upgrade pip setuptools
	.lock-venv/bin/python -m pip install -q "$(TORCH)"
	.lock-venv/bin/python -m pip install -q --no-build-isolation -e ".[dev,export]"
	.lock-venv/bin/python tools/lock.py write --python .lock-venv/bin/python > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	rm -rf .lock-venv
	@echo "wrote $(LOCK); now: make install test, then commit pyproject.toml and $(LOCK)"

# pyproject.toml, the lock and the installed venv agree (CI runs this).
check-lock: $(STAMP)
	$(PY) tools/lock.py check

clean:
	rm -rf $(VENV) .lock-venv runs .pytest_cache .ruff_cache
