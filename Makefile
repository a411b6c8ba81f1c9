# make demo: simulated subject trial with the dashboard (embedded default: simulated HAL)
# make test: the whole suite (lint, types, tests; tests/test_benches.py runs every bench --quick)
# make bench: every bench/*.py in full (minutes; one JSON object each); make bench-quick: the smoke runs
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test check lint typecheck pytest install clean browser-deps postgres-deps bench bench-quick

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e ".[dev,cluster,conformance]"
	# every interpreter of the venv pins the CPU dispatch before numpy loads (framework/_numerics.py)
	printf '%s\n' 'import sys; exec("try:\n import framework._numerics\nexcept ImportError:\n pass")' > "$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/prosthesis_numerics.pth"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/prosthesis run configs/demo.yaml

browser-deps:
	@command -v chromium >/dev/null 2>&1 || [ -x /usr/bin/chromium ] || \
	  { echo "installing Debian chromium for the browser tests"; \
	    (apt-get update -qq && apt-get install -y -qq chromium) >/dev/null 2>&1 || \
	    (sudo apt-get update -qq && sudo apt-get install -y -qq chromium) >/dev/null 2>&1 || \
	    echo "could not install chromium: browser tests will fail"; }

# the trial-database tests start a real PostgreSQL server (initdb/pg_ctl in a temp dir)
postgres-deps:
	@ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1 || \
	  { echo "installing Debian postgresql for the trial-database tests"; \
	    (apt-get update -qq && apt-get install -y -qq postgresql) >/dev/null 2>&1 || \
	    (sudo apt-get update -qq && sudo apt-get install -y -qq postgresql) >/dev/null 2>&1 || \
	    echo "could not install postgresql: the PostgreSQL tests will fail"; }

lint: $(STAMP)
	$(BIN)/ruff check framework hal plugins dashboard tests bench

typecheck: $(STAMP)
	$(BIN)/mypy framework hal plugins dashboard

pytest: $(STAMP) browser-deps postgres-deps
	$(BIN)/pytest -q -p no:cacheprovider --durations=20

check: lint typecheck

test: check pytest

BENCHES := $(sort $(wildcard bench/*.py))

bench: $(STAMP)
	@for b in $(BENCHES); do echo "== $$b" >&2; nice -n 10 $(BIN)/python $$b || exit 1; done

bench-quick: $(STAMP)
	$(BIN)/pytest -q -p no:cacheprovider tests/test_benches.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
