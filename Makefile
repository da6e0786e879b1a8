# Two commands for a fresh machine: `make demo` and `make test`.
# Both create .venv if missing and install only what changed (stamp files), so a
# second run reinstalls nothing. torch is pinned to the CPU build that lies on disk here.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_PIN := torch==2.13.0

.PHONY: demo test install clean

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

test: $(VENV)/.installed-test
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) demo-output
