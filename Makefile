# The two commands of the README: `make run` and `make test`. Both set up what they need.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
WEB_STAMP := web/node_modules/.installed-stamp

.PHONY: run test lint bench browser clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

$(WEB_STAMP): web/package.json web/package-lock.json
	cd web && npm ci --no-audit --no-fund --loglevel=error
	touch $(WEB_STAMP)

run: $(STAMP) $(WEB_STAMP)
	$(BIN)/scooterdeck serve --config configs/escooter.yaml

# Debian's chromium for the browser tests (never a browser downloaded by Playwright).
browser:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian's chromium for the browser tests"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null); \
	  else \
	    echo "chromium is missing and this is not root: the browser tests will be skipped"; \
	  fi; \
	fi

lint: $(STAMP)
	$(BIN)/ruff check core server scooterdeck tests bench examples
	$(BIN)/mypy

# Two workers (pytest-xdist): the real-time tests in one group, every other module in its own
# (tests/conftest.py). `make test TEST_JOBS=` runs the suite in one process, as before.
TEST_JOBS ?= -n 2 --dist loadgroup --no-loadscope-reorder

test: $(STAMP) $(WEB_STAMP) browser lint
	$(BIN)/pytest $(TEST_JOBS)

bench: $(STAMP) $(WEB_STAMP) browser
	$(BIN)/python -m bench
	$(BIN)/pytest -m load -s -q tests/web/test_panel_day.py  # heartbeat trips per hour under load

clean:
	rm -rf $(VENV) web/node_modules .pytest_cache .mypy_cache .ruff_cache
