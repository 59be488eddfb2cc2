# autoil — the two commands that work on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup run test bench clean help

help:
	@echo "make run    - set up .venv, then run the embedded default job"
	@echo "make test   - set up .venv, then run the test suite"
	@echo "make bench  - set up .venv, then run the benchmarks in bench/"

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# CPU torch first, pinned: a looser request would pull a multi-GB CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[test]"
	# robosuite without its numpy<2 pin (mink); its run-time needs are in pyproject.toml.
	$(BIN)/python -m pip install -q --no-deps robosuite==1.5.2
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/python -m autoil.embedded_default

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache
