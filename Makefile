# upq_jax — the whole set-up is `make test` or `make run TASK=...` on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
LOCK   := requirements.lock
TASK   ?= walker2d-medium-replay
PRESET ?= paper
ARGS   ?=
# pytest workers: one per core, at most 4 (each holds a few GB of compiled programs); each test
# file runs on one worker, so the programs its tests share compile once (the fast tier on 2
# cores: 4 min 43 s against 5 min 35 s with the tests dealt out one by one)
WORKERS ?= -n auto --maxprocesses 4 --dist loadfile

.PHONY: install lock test test-all mutants run table1 bench lint clean

# the exact versions the suite passed with (requirements.lock), then the package itself
$(STAMP): $(LOCK) pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

# regenerate the lock after changing a dependency range in pyproject.toml (then run make test-all)
lock: $(STAMP)
	$(BIN)/python -m uv pip compile pyproject.toml --extra dev --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_28 -o $(LOCK)

# the fast tier: every module's core behaviour (tests not marked slow)
test: $(STAMP)
	$(BIN)/python -m pytest $(WORKERS) -m "not slow" $(ARGS)

# everything: every test, then the mutation check (its killing tests have just passed unmodified)
test-all: $(STAMP)
	$(BIN)/python -m pytest $(WORKERS) $(ARGS)
	$(BIN)/python tests/mutants.py --no-clean-check

# the mutation check alone (tests/mutants.py): each listed one-line bug must fail the fast tier
mutants: $(STAMP)
	$(BIN)/python tests/mutants.py

run: $(STAMP)
	$(BIN)/python -m upq_jax run --task $(TASK) --preset $(PRESET) $(ARGS)

# Table 1, Figure 2 and the aggregate (experiments/table1.py): runs what is missing, then tabulates;
# ARGS=--collect-only rebuilds them from existing results alone
table1: $(STAMP)
	$(BIN)/python experiments/table1.py $(ARGS)

bench: $(STAMP)
	$(BIN)/python -m upq_jax bench all $(ARGS)

lint: $(STAMP)
	$(BIN)/python -m ruff check upq_jax tests experiments

clean:
	rm -rf $(VENV) .pytest_cache
