# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Both create .venv with Python 3.12 and install fm-il into it if that has not been done yet.

VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.fm_il_installed
export HF_HUB_OFFLINE ?= 1

.PHONY: demo test lint venv

# Python 3.12: `python3.12` on PATH if it runs, else a pyenv-installed 3.12.
PYTHON312 := $(shell (python3.12 -c 'import sys' >/dev/null 2>&1 && command -v python3.12) || ls -d $$HOME/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null | tail -n 1)

$(STAMP): pyproject.toml
	@test -n "$(PYTHON312)" || (echo "Python 3.12 not found: install python3.12 (lerobot 0.6.1 needs it)" >&2; exit 1)
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip>=24" "setuptools>=69" wheel
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/fm-il demo --overwrite

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

test: lint
	$(PY) -m pytest -q -n auto --dist worksteal --durations=25
