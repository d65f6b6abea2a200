# The two commands of the README: `make demo` (main job) and `make test` (the test suite).
# Each creates the virtual environment from nothing when it is missing or pyproject changed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean system

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	$(BIN)/python -m pip check
	touch $(STAMP)

DEMO_ID := bc/demo-invertedpendulum-expert/p95
DEMO_HOME = $${JUMPSTART_ZOO_HOME:-$$HOME/.cache/jumpstart_zoo}
DEMO_LOG = $(DEMO_HOME)/audit/demo-bc-p95.mcap

demo: $(STAMP) system
	$(BIN)/jumpstart-zoo demo
	$(BIN)/jumpstart-zoo analyze leaderboard --zoo $(DEMO_HOME)/zoo --by action_space --plot $(DEMO_HOME)/leaderboard.png
	$(BIN)/jumpstart-zoo baseline $(DEMO_ID)
	$(BIN)/jumpstart-eval run $(DEMO_ID) --episodes 20 --mcap $(DEMO_LOG) --record \
	  --video $(DEMO_HOME)/zoo/videos/$(DEMO_ID) --video-episodes 1
	$(BIN)/jumpstart-eval audit $(DEMO_LOG) --replay
	$(BIN)/jumpstart-eval run bc/demo-pointmaze-umaze/best --record

# Debian packages the tests and the demo need (PostgreSQL, Chromium, OSMesa), installed only when missing.
system:
	bash scripts/system_packages.sh

test: $(STAMP) system
	$(BIN)/python -m pytest

test-fast: $(STAMP) system
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check jumpstart_zoo eval_harness jumpstart_site tests benchmarks scripts

bench: $(STAMP)
	$(BIN)/python benchmarks/manifest_scale.py

clean:
	rm -rf $(VENV) .pytest_cache
