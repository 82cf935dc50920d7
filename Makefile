# Two entry points, each doing all of its own set-up on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,data]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m experiments.demo --workdir=$(or $(WORKDIR),/tmp/mpnet_jax_demo)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 tests

lint: $(STAMP)
	$(VENV)/bin/ruff check mpnet_jax experiments tests

clean:
	rm -rf $(VENV) build *.egg-info
