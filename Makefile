# upq_jax — the whole set-up is `make test` or `make run TASK=...` on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TASK   ?= walker2d-medium-replay
PRESET ?= paper
ARGS   ?=

.PHONY: install test run bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

# one pytest worker per core, at most 4 (each holds ~4 GB of compiled programs); ARGS="-n 0" runs serially
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --maxprocesses 4 $(ARGS)

run: $(STAMP)
	$(BIN)/python -m upq_jax run --task $(TASK) --preset $(PRESET) $(ARGS)

bench: $(STAMP)
	$(BIN)/python -m upq_jax bench all $(ARGS)

lint: $(STAMP)
	$(BIN)/python -m ruff check upq_jax tests experiments

clean:
	rm -rf $(VENV) .pytest_cache
