# Two commands for a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint typecheck unit bench soak clean install

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,peers]'
	@if [ -f package.json ]; then npm install --no-audit --no-fund --silent; fi
	$(PY) -m compileall -q src  # the bytecode a pip-installed package has (with PYTHONDONTWRITEBYTECODE set, imports never write it)
	$(PY) -m lidarslam.cli.kernels  # compile the numba kernels into their on-disk cache now, not in the first match
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/lidarslam serve --demo

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

typecheck: $(STAMP)
	$(VENV)/bin/mypy

unit: $(STAMP)
	$(VENV)/bin/pytest

test: lint typecheck unit

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

soak: $(STAMP)
	$(PY) benchmarks/soak.py

clean:
	rm -rf $(VENV) build *.egg-info
