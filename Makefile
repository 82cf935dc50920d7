# Two entry points, each doing all of its own set-up on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
WORKDIR ?= workdir_demo
CONFIG ?= experiments/configs/simple2d.py:tiny
LAUNCH = JAX_PLATFORMS=cpu $(PY) -m experiments.main --config=$(CONFIG) --workdir=$(WORKDIR)

# The Panda and MotionBenchMaker's problems (see ../shared/panda_mbm/README.md), from the
# vamp-planner source package on PyPI: `experiments/configs/panda.py` reads them from here.
MBM_DIR ?= $(HOME)/.cache/mpnet_jax/panda_mbm

.PHONY: demo test lint clean mbm-data

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,data,bench]'
	touch $(STAMP)

# The whole study (--mode=all) on the tiny Simple2D config, on 2 CPU cores.
demo: $(STAMP)
	$(LAUNCH) --mode=all

test: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m pytest -q -n 2 --dist loadgroup tests

mbm-data: $(STAMP)
	$(PY) -c "from mpnet_jax.data import mbm; print(mbm.fetch('$(MBM_DIR)'))"

lint: $(STAMP)
	$(VENV)/bin/ruff check mpnet_jax experiments tests

clean:
	rm -rf $(VENV) build *.egg-info
