# Two commands on a fresh clone: `make demo` and `make test`.
# Both create .venv if missing, install torch==2.13.0 first (the CPU wheel; an unpinned torch
# would pull a multi-GB CUDA build), then the package with the extras the target needs.
# `make test-imitation` is CI's second job: imitation 1.0.1 on its own pins (gymnasium 0.29,
# SB3 2.2.1) in .venv-imitation (torch==2.13.0 first, then imitation, then the package): the
# library's non-slow tests (not the studies of benchmarks/, which the main job runs) plus every
# integration test; MetaWorld (gymnasium >= 1.1) is absent there.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
IMITATION_VENV ?= .venv-imitation
IMITATION_PY := $(IMITATION_VENV)/bin/python
PACKAGE_FILES := setup.cfg pyproject.toml

.PHONY: demo test test-imitation lint typecheck clean mutants reproduce

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0

$(VENV)/.installed-demo: $(PY) $(PACKAGE_FILES)
	$(PY) -m pip install --quiet -e ".[bench]"
	touch $@

$(VENV)/.installed-test: $(PY) $(PACKAGE_FILES)
	$(PY) -m pip install --quiet -e ".[bench,test,docs,dist,metaworld,minari,distributed,highway,export]" torch==2.13.0
	touch $@

$(IMITATION_PY):
	$(PYTHON) -m venv $(IMITATION_VENV)
	$(IMITATION_PY) -m pip install --quiet --upgrade pip
	$(IMITATION_PY) -m pip install --quiet torch==2.13.0

$(IMITATION_VENV)/.installed: $(IMITATION_PY) $(PACKAGE_FILES)
	$(IMITATION_PY) -m pip install --quiet imitation==1.0.1
	$(IMITATION_PY) -m pip install --quiet -e ".[test]"
	touch $@

demo: $(VENV)/.installed-demo
	$(VENV)/bin/sb3-decil demo --out runs/demo

# TEST_WORKERS pytest-xdist workers, each test file on one of them (tests/conftest.py)
TEST_WORKERS ?= 2
test: $(VENV)/.installed-test
	$(PY) -m pytest -p no:cacheprovider -n $(TEST_WORKERS) --dist loadgroup

test-imitation: $(IMITATION_VENV)/.installed
	$(IMITATION_PY) -m pip freeze | grep -iE "^(imitation|gymnasium|stable.baselines3|torch)=="
	$(IMITATION_PY) -m pytest -p no:cacheprovider -m "not slow" --ignore=tests/integrations \
		--ignore=tests/benchmarks
	$(IMITATION_PY) -m pytest -p no:cacheprovider tests/integrations

lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check sb3_decil tests benchmarks

# mypy over the library, its settings in pyproject.toml ([tool.mypy])
typecheck: $(VENV)/.installed-test
	$(PY) -m mypy

clean:
	rm -rf runs build *.egg-info .pytest_cache

# Every table and figure of the paper that we reproduce (resumable, both cores); QUICK=1 runs
# each study's smoke mode into benchmarks/data/reproduce_quick (minutes).
reproduce: $(VENV)/.installed-test
	$(PY) -m benchmarks.reproduce $(if $(QUICK),--quick)

mutants: $(VENV)/.installed-test
	$(PY) -m benchmarks.mutations

.PHONY: docs dist

# The documentation site (docs/, Sphinx + MyST) into docs/_build/html; any warning fails it
docs: $(VENV)/.installed-test
	$(PY) -m sphinx -W --keep-going -q -b html docs docs/_build/html

# An sdist and a wheel into dist/ (the wheel built from the sdist), their metadata checked
dist: $(VENV)/.installed-test
	rm -rf dist
	$(PY) -m build --outdir dist .
	$(PY) -m twine check dist/*
