# The first Python >= 3.11 on PATH: python3, then python3.13 ... python3.11 (override with `make PY=...`).
PY ?= $(shell for p in python3 python3.14 python3.13 python3.12 python3.11; do \
	command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
	&& { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= disable

.PHONY: demo test test-all bench install clean

$(BIN)/python:
	@test -n "$(PY)" || { echo "velheal needs Python >= 3.11: none found as python3, python3.14 ... python3.11 (set PY=...)" >&2; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# `make install`: the package and the test tools; the demo needs the package alone (`.runtime`).
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(VENV)/.runtime $@

$(VENV)/.runtime: $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e .
	touch $@

install: $(VENV)/.installed

demo: $(VENV)/.runtime
	$(BIN)/velheal demo --out out/demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

test-all: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m ''

bench: $(VENV)/.installed
	$(BIN)/python -m benchmarks.run_all

clean:
	rm -rf $(VENV) out build *.egg-info
