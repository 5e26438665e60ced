# Two commands on a fresh machine:
#   make run    train, evaluate and report the double integrator into runs/double_integrator
#   make test   the whole test suite, on every core (pytest-xdist, see TEST_WORKERS below)
#   make mutate mutation testing of the verifier core (mutmut, tens of minutes; tests/MUTANTS.md)
# Both create the virtual environment .venv when it is missing. constraints.txt pins
# torch==2.13.0, the CPU build on local disk (any other version downloads a CUDA build).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
RUN_DIR ?= runs/double_integrator
# make test runs the suite on every core with pytest-xdist: one worker per logical CPU (tests/conftest.py
# gives each worker its share of torch threads); tests go to whichever worker is free, except those
# marked @pytest.mark.xdist_group(name) (one worker each; none needed so far). A module's fixtures
# are then built once per worker that runs its tests; on a loaded 2-core machine the CPU time was
# within the run-to-run noise of whole files per worker (--dist loadfile: 657 s; loadgroup: 649 s
# and 704 s) and the two workers' busy times within 1 % of each other. TEST_WORKERS=0: one process.
# test-slow stays in one process: its benchmark scripts time themselves and start processes of their own.
TEST_WORKERS ?= logical
XDIST := -n $(TEST_WORKERS) --dist loadgroup

.PHONY: run test test-slow lint venv mutate

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[baselines,plot,export,control,progress,tensorboard,casadi,gym,ray,dev]'
	touch $@

run: $(VENV)/.installed
	$(VENV)/bin/nldpc --threads 1 run --out $(RUN_DIR) --overwrite

test: $(VENV)/.installed
	$(PY) -m pytest $(XDIST)

test-slow: $(VENV)/.installed
	$(PY) -m pytest -m slow

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests benchmarks

mutate: $(VENV)/.installed
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[mutation]'
	PYTHON=$(PY) benchmarks/mutation_run.sh
