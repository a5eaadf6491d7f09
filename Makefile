# Two commands do all the set-up on a fresh machine with Python 3.11:
#   make demo   creates .venv, installs torch==2.13.0 (CPU build) first, then the project,
#               then runs the whole pipeline on the embedded default configuration.
#   make test   the same install if needed, then the fast test suite.
PYTHON ?= python3.11
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
TORCH  ?= torch==2.13.0
DEMO_OUT ?= runs/demo
# Extra arguments for the demo, e.g. `make demo DEMO_ARGS=--quick`.
DEMO_ARGS ?=

.PHONY: install demo test test-slow test-all lint format typecheck bench clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first: otherwise pip resolves `torch` to a multi-GB CUDA build.
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev]"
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

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
