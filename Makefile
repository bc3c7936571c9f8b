# Two commands from a fresh clone:
#   make demo   set up .venv if absent, build, run the main job on the built-in demo scene
#   make test   set up .venv if absent, build, run the test suite
# On a machine whose pip has a local CPU wheel of torch 2.13.0, that wheel is used when the venv has
# no torch (an unpinned `torch` would pull a multi-GB CUDA build).

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.irgspp-installed
PYTEST_ARGS ?=

.PHONY: demo test build venv lint clean

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml setup.py
	$(PY) -m pip install -q --upgrade "setuptools>=64" wheel ninja
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q --no-build-isolation -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

# Incremental (ninja): recompiles only what changed under csrc/.
build: $(STAMP)
	$(PY) setup.py -q build_ext --inplace

test: build
	$(PY) -m pytest -q -rs $(PYTEST_ARGS)

demo: build
	$(PY) scripts/demo.py

lint: $(STAMP)
	$(PY) -m pip install -q ruff
	$(PY) -m ruff check irgspp tests scripts benchmarks
	$(PY) -m ruff format --check irgspp tests scripts benchmarks

clean:
	rm -rf build irgspp/_C*.so
