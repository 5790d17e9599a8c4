# The two commands of the README: `make demo` (the main job) and `make test`. Both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-slow lint bench table clean browser

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,pettingzoo,grids,cluster,web]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dvf demo --out runs/demo

# Headless Chromium for tests/test_web.py (Debian's package; the tests speak its DevTools protocol, so no driver
# must match it). Where apt-get is missing or we are not root, nothing is installed and those tests skip, saying why.
browser:
	@command -v chromium >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-liberation; } || \
		echo "make: chromium could not be installed: tests/test_web.py's browser tests will skip"

test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The tests that start no Zenoh session and no grid of processes: for the edit-test loop (see CONTRIBUTING.md).
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not distributed and not slow"

# The tests marked slow (docker-compose grids, large grids, namespaces; see CONTRIBUTING.md); CI runs them after `make test`.
# The images are built first, so that a slow machine's first build (debootstrap, zenohd with cargo) counts
# against no test's timeout; a build that fails is reported by tests/test_docker.py, which tries again.
test-slow: $(STAMP) browser
	-PY=$(BIN)/python timeout 2400 bash deploy/build-images.sh
	$(BIN)/python -m pytest -q -m slow

table: $(STAMP)
	$(BIN)/dvf table --out runs/table

bench: $(STAMP)
	$(BIN)/python bench/engine.py

clean:
	rm -rf runs .pytest_cache
