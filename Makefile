# Two commands for a fresh machine: `make demo` and `make test`.
# Both create .venv if missing and install only what changed (stamp files), so a
# second run reinstalls nothing. torch is pinned to the CPU build that lies on disk here.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN := torch==2.13.0

.PHONY: demo test install clean browser js

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q "$(TORCH_PIN)"
	$(BIN)/python -m pip install -q -e . "$(TORCH_PIN)"
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed pyproject.toml
	$(BIN)/python -m pip install -q -e ".[test]" "$(TORCH_PIN)"
	touch $@

install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/neuralpuppet demo --out demo-output

# the browser tests drive Debian's chromium through chromedriver: installed here when missing
# and this is a Debian machine where we are root (otherwise those tests say what to install)
browser:
	@if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing chromium and chromium-driver for the browser tests"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver) >/dev/null; \
	  else echo "note: no chromium/chromedriver; the browser tests will skip (apt-get install chromium chromium-driver)"; fi; \
	fi

# the glTF export tests run the Khronos validator and three.js from tests/js (versions pinned in
# its package-lock.json): npm ci when node_modules is missing or older than the lock file
# (otherwise those tests say what to run)
JS := tests/js
$(JS)/node_modules/.package-lock.json: $(JS)/package-lock.json $(JS)/package.json
	@if command -v npm >/dev/null; then npm ci --prefix $(JS) --no-audit --no-fund --loglevel=error && touch $@; \
	else echo "note: no npm; the glTF validator and three.js tests will skip (apt-get install npm)"; fi

js: $(JS)/node_modules/.package-lock.json

test: $(VENV)/.installed-test browser js
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) demo-output
