# Two entry points (see README): `make run` trains the default config, `make test` runs the suite.
# Both create .venv from the pinned constraints.txt on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
CONFIG ?= configs/quick.yaml
# Extras installed into .venv: CI adds "sweep" (Ray Tune, ~520 MB) so the cluster test runs.
EXTRAS ?= dev

.PHONY: run test test-slow test-all lint docs clean-venv

# Set-up: the venv, then the numba kernels compiled once into the user cache (1-3 min on a
# fresh clone), so that neither the first run nor the test suite sits through the compile.
$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	$(PY) -m torchrl_falcon.warmup
	touch $@

run: $(VENV)/.installed
	$(PY) scripts/train.py --config $(CONFIG)

# The fast set (a few minutes on 2 cores; it keeps real learning checks, e.g. the README snippet
# reaching CliffWalking's optimum); test-slow: the tests marked slow; test-all: both.
# The fast set runs one worker per core (pytest-xdist); the slow set runs in one process (its
# Ray cluster tests start local clusters that must not meet). The 15 slowest tests are printed.
PYTEST := $(PY) -m pytest -q --durations=15

test: $(VENV)/.installed
	$(PYTEST) -n auto -m "not slow"

test-slow: $(VENV)/.installed
	$(PYTEST) -m slow

test-all: test test-slow

# The documentation site (docs/ + the API reference from the docstrings) into site/; --strict
# fails on a broken link, a missing reference or a docstring the generator cannot read. The docs
# extra is installed on first use, whatever EXTRAS the venv was made with.
$(VENV)/.docs-installed: $(VENV)/.installed
	$(PY) -m pip install -q -c constraints.txt -e ".[$(EXTRAS),docs]"
	touch $@

docs: $(VENV)/.docs-installed
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

clean-venv:
	rm -rf $(VENV)
