# Quick start: `make run` and `make test` bootstrap .venv from pyproject.toml on a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test chromium lint docs bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/dualservo run

test: $(STAMP) chromium
	$(BIN)/python -m pytest -q

# tests/test_browser.py opens the reports in Debian's Chromium (never a browser download).
CHROMIUM := /usr/bin/chromium
chromium:
	@if [ ! -x $(CHROMIUM) ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian's chromium for tests/test_browser.py"; \
	    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium; \
	  else \
	    echo "warning: $(CHROMIUM) is missing and this is not root; tests/test_browser.py will fail" \
	         "(apt-get install --no-install-recommends chromium)" >&2; \
	  fi; \
	fi

# ruff over everything; mypy over the files [tool.mypy] lists in pyproject.toml
# mypy checks design/ and validation/ as dualservo.design / dualservo.validation, the
# names they install as, through links in .mypy_tree (see [tool.mypy] in pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check design validation dualservo tests benchmarks
	mkdir -p .mypy_tree/dualservo
	ln -sfn ../../design .mypy_tree/dualservo/design
	ln -sfn ../../validation .mypy_tree/dualservo/validation
	ln -sfn ../../dualservo/__init__.py .mypy_tree/dualservo/__init__.py
	$(BIN)/mypy

docs: $(STAMP)
	$(BIN)/python -m dualservo.docs > docs/problems.md

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_engine.py
	$(BIN)/python benchmarks/bench_redesign.py

clean:
	rm -rf $(VENV) .mypy_tree reports/*/ reports/index.html reports/plotly.min.js
