# The first Python >= 3.11 on PATH: python3, then python3.13 ... python3.11 (override with `make PY=...`).
PY ?= $(shell for p in python3 python3.14 python3.13 python3.12 python3.11; do \
	command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
	&& { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= disable
# Python caches the bytecode of what make's commands import (in each package's __pycache__), where the shell sets
# PYTHONDONTWRITEBYTECODE: every demo process then reads what the first compiled. This replaces compiling every
# installed package's bytecode at install time (12 s of the 23-33 s install with uv, for modules never imported).
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test test-all bench install clean

$(BIN)/python:
	@test -n "$(PY)" || { echo "velheal needs Python >= 3.11: none found as python3, python3.14 ... python3.11 (set PY=...)" >&2; exit 1; }
	$(PY) -m venv $(VENV)

# Installs into the venv with uv (from PyPI: 7 s with uv's cache filled, against pip's 69 s for the runtime set,
# measured), or with pip where uv cannot be had; the same pyproject.toml and lower bounds either way.
# uv does not read pip's configuration: behind a private index, `make INSTALLER=pip ...` installs with pip only.
INSTALLER ?= uv
PIP_INSTALL = $(BIN)/pip install --quiet --upgrade pip && $(BIN)/pip install --quiet $(1)
ifeq ($(INSTALLER),pip)
VENV_INSTALL = $(PIP_INSTALL)
else
VENV_INSTALL = { $(BIN)/python -m pip install --quiet --disable-pip-version-check "uv>=0.5" >/dev/null 2>&1 \
	&& $(BIN)/python -m uv pip install --quiet --python $(BIN)/python $(1); } \
	|| { echo "installing with pip (uv not available)"; $(PIP_INSTALL); }
endif

# `make install`: the package and the test tools; the demo needs the package alone (`.runtime`).
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(call VENV_INSTALL,-e '.[test]')
	touch $(VENV)/.runtime $@

$(VENV)/.runtime: $(BIN)/python pyproject.toml
	$(call VENV_INSTALL,-e .)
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
