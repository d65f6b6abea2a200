# The two commands of the README: `make demo` (main job) and `make test` (the test suite).
# Each creates the virtual environment from nothing when it is missing or pyproject changed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean system

# The venv and the install (uv with pip's configuration, pip as the fallback): scripts/install.sh.
$(STAMP): pyproject.toml scripts/install.sh
	bash scripts/install.sh $(PYTHON)
	touch $(STAMP)

# When `make` began (read as the Makefile is parsed, before any recipe): the demo reports its set-up
# (venv, Debian packages) as a phase of its own.
MAKE_START := $(shell date +%s.%N)

# The steps and the time of each phase: scripts/demo.sh.
demo: $(STAMP) system
	bash scripts/demo.sh $(MAKE_START)

# Debian packages the tests and the demo need (PostgreSQL, Chromium, OSMesa), installed only when missing.
system:
	bash scripts/system_packages.sh

# Two pytest-xdist workers (this machine's two cores), one module per worker at a time, longest
# first (tests/xdist_plan.py); the 40 slowest tests' durations are printed at the end.
XDIST := -n 2 --dist loadgroup --no-loadscope-reorder

test: $(STAMP) system
	$(BIN)/python -m pytest $(XDIST) --durations=40

test-fast: $(STAMP) system
	$(BIN)/python -m pytest $(XDIST) -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check jumpstart_zoo eval_harness jumpstart_site tests benchmarks scripts

bench: $(STAMP)
	$(BIN)/python benchmarks/manifest_scale.py

clean:
	rm -rf $(VENV) .pytest_cache
