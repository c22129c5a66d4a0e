# cubeseg: the two commands of the README.
#   make run    creates .venv if missing, then runs the workflow on the embedded default
#               (results/metrics.csv and the report's figures) and writes results/report.html
#   make test   creates .venv if missing, then runs the linters and the test suite
#   (the install step compiles the C kernels, cubeseg/_ckernels.c, and runs again when they change)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
CORES ?= 2
STAMP := $(VENV)/.cubeseg-installed

.PHONY: run test lint env clean-results

env: $(STAMP)

$(STAMP): pyproject.toml setup.py cubeseg/_ckernels.c
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/snakemake -c$(CORES)
	$(BIN)/snakemake --report results/report.html

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check cubeseg tests workflow/scripts benchmarks
	$(BIN)/snakefmt --check Snakefile workflow/rules
	$(BIN)/snakemake --lint --cores 1

test: lint
	$(BIN)/python -m pytest

clean-results:
	rm -rf results .snakemake
