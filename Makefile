# autoil — the two commands that work on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup run check test test-long test-multihost test-faults bench clean help lerobot-venv

help:
	@echo "make run    - set up .venv, then run the recipe on configs/lift_smoke.toml (~12-16 min)"
	@echo "make test   - set up .venv, make check, then the test suite (TEST_WORKERS=3 workers)"
	@echo "make check  - style (ruff check, ruff format --check), types (mypy), layering (lint-imports)"
	@echo "make test-long - the long variants that make test leaves out (marker: long)"
	@echo "make test-multihost - the multi-host tests on network namespaces, long variant (root)"
	@echo "make test-faults - fault injection, fuzzing, security: long variants; rewrites RELIABILITY.md"
	@echo "make bench  - set up .venv, then run the benchmarks in bench/"
	@echo "make lerobot-venv - a side venv with lerobot 0.4.4 (~8 GB) for the LeRobot format tests"

# Machines of this kind set PYTHONDONTWRITEBYTECODE=1, so no process writes a .pyc and every
# process compiles every module it imports from source (measured: a simulator cell's imports 13
# CPU-s, 5.7 of them compiling; a learner's first optimizer 7.1 CPU-s instead of 2.4, loading
# torch._dynamo from source). Every command here writes them, once, into .venv and the
# repository's __pycache__ (git-ignored); CPython writes each atomically, so concurrent
# processes are safe.
unexport PYTHONDONTWRITEBYTECODE

PACKAGES := autoil actors bus episodes learner policies replay_store reset_service success telemetry
WARM_IMPORTS := torch, torch.optim, torch._dynamo, safetensors.torch, mujoco, zenoh, rerun, numpy, \
	scipy.spatial, matplotlib.pyplot, mcap.reader, PIL.Image, msgpack, zstandard, hypothesis, \
	pytest, xdist, autoil.cli, autoil.commands.run_cmd, autoil.commands.eval_cmd, actors.actor, actors.demo, \
	learner.service, learner.train_cli, success.service, replay_store.service, reset_service.service

LOCKS := requirements/heavy.lock requirements/rest.lock

$(STAMP): pyproject.toml Makefile $(LOCKS)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# Every package pinned (requirements/*.lock: pyproject.toml's pins plus what they pull, frozen
	# from one resolve), installed with --no-deps as two concurrent pip runs: unpacking is what
	# takes the time (measured: 45 s instead of 19 + 56 s serial plus ~10 s of resolving).
	# --no-compile: byte-compiling every file of torch took ~85 of its ~110 s of install here;
	# the bytecode step below compiles what is imported. torch==2.13.0 is the CPU wheel on this
	# kind of machine's disk. robosuite is in the lock without its numpy<2 pin (mink).
	$(BIN)/python -m pip install -q --no-compile --no-deps -r requirements/heavy.lock & heavy=$$!; \
	$(BIN)/python -m pip install -q --no-compile --no-deps -r requirements/rest.lock; rest=$$?; \
	wait $$heavy && test $$rest -eq 0
	$(BIN)/python -m pip install -q --no-compile --no-deps --no-build-isolation -e .
	# Bytecode, once, for what the services import at start (compiling all of site-packages
	# took ~50 s): our packages and the dependencies' modules, on the second core while the
	# numba step runs. What is imported later (torch._dynamo, which torch.optim loads at the
	# first optimizer; plotting, inductor) gets its .pyc from the first process that imports it:
	# PYTHONDONTWRITEBYTECODE is unexported below.
	# robosuite's numba kernels, compiled once and cached beside its source (actors/sim/warm.py):
	# without the cache each new simulator process spent ~22 CPU-s compiling them. Runs beside
	# the bytecode step.
	$(BIN)/python -m actors.sim.warm & warm=$$!; \
	$(BIN)/python -m compileall -q -j 0 $(PACKAGES) && \
	$(BIN)/python -c "from actors.sim.quiet import import_robosuite; \
	import_robosuite(); import $(WARM_IMPORTS)"; rc=$$?; \
	wait $$warm && test $$rc -eq 0
	touch $(STAMP)

setup: $(STAMP)

RUN_CONFIG ?= configs/lift_smoke.toml
RUN_OUT ?= runs/lift-smoke

# A second `make run` resumes (or, when finished, just rewrites the report of) the first.
run: $(STAMP)
	$(BIN)/python -m autoil.cli run $(RUN_CONFIG) --out $(RUN_OUT) \
		$(if $(wildcard $(RUN_OUT)/state.json),--resume,)

# Three workers: most tests wait on processes, the bus or the simulator of another process, so
# three keep a 2-core machine busy (docs/testing.md has the measurements).
TEST_WORKERS ?= 3
PYTEST_PAR := -n $(TEST_WORKERS) --dist loadscope --no-loadscope-reorder
# scopes: tests/conftest.py (pytest_xdist_make_scheduler); order: its SLOW_FIRST (xdist would sort by test count)

# Style, types and layering, in a few seconds (pyproject.toml: [tool.ruff], [tool.mypy] strict on
# bus/ and episodes/, [tool.importlinter]: the floors of docs/design-notes.md's map, no circles).
check: $(STAMP)
	$(BIN)/ruff check --no-cache .
	$(BIN)/ruff format --check --no-cache .
	$(BIN)/mypy
	$(BIN)/lint-imports --no-cache

test: check
	$(BIN)/python -m pytest -q $(PYTEST_PAR) -m "not long" --durations=30

# lerobot's own LeRobotDataset, to check autoil's LeRobot export/import against it: a side venv
# (lerobot 0.4.4 pins torch<2.11, which the registry serves as a CUDA build: ~8 GB, ~5 min; not
# part of make test, whose lerobot tests then run instead of skipping). docs/formats.md
lerobot-venv:
	test -x .venv-lerobot/bin/python || $(PY) -m venv .venv-lerobot
	.venv-lerobot/bin/pip install -q --no-compile lerobot==0.4.4

test-long: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_PAR) -m long --durations=30

# Router, store and actor hosts as Linux network namespaces (needs root; skips otherwise).
test-multihost: $(STAMP)
	AUTOIL_MULTIHOST_LONG=1 $(BIN)/python -m pytest -q -m multihost tests/multihost

# Long fault-injection / fuzzing runs, the ACL wildcard attacks and at-least-once tagging; the
# suites render RELIABILITY.md from what they ran. The list is tests/faults/recorder.py's SUITES.
test-faults: $(STAMP)
	AUTOIL_LONG_FAULTS=1 AUTOIL_WRITE_RELIABILITY=1 $(BIN)/python -m pytest -q \
	  $$($(BIN)/python -c 'from tests.faults.recorder import SUITES; print(*SUITES)')

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache
