# qpg — every target installs what it needs first, so on a fresh clone `make test` alone works.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
QPG := $(VENV)/bin/qpg

.PHONY: install lint format test bench demo clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	# torch first: the CPU build on disk; the project's torch range then pulls nothing more.
	$(VENV)/bin/pip install -q torch==2.13.0
	$(VENV)/bin/pip install -q -e '.[dev,render,align]'
	touch $@

install: $(STAMP)

lint: install
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/ruff format --check src tests bench

format: install
	$(VENV)/bin/ruff check --fix src tests bench
	$(VENV)/bin/ruff format src tests bench

test: lint
	$(VENV)/bin/pytest -q

clean:
	rm -rf out build .pytest_cache .ruff_cache
