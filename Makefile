# Two entry points: `make demo` (the main job on the embedded default) and `make test`.
# Each creates .venv and installs the project into it the first time.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/lsvdb: pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -c constraints.txt -e '.[dev]'
	touch $@

.PHONY: venv demo test
venv: $(BIN)/lsvdb

demo: venv
	$(BIN)/lsvdb demo

test: venv
	$(BIN)/python -m pytest tests
