# Two set-up commands (see README): `make demo` and `make test`. Both build .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export OPENBLAS_NUM_THREADS ?= 1

$(BIN)/rhjax: pyproject.toml
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "rhjax needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,bench,export,cluster]'
	touch $@

.PHONY: install demo test test-slow graph
install: $(BIN)/rhjax

demo: install        ## regenerate the paper's results into out/ (figures, HDF5, report.md)
	$(BIN)/rhjax reproduce --out out

# test files spread over the cores (pytest-xdist; a file's tests stay on one worker, so module fixtures are
# built once): 2 workers on the 2-core CI box took 10:28 against 15:13 serial
test: install        ## the default test tier (what CI runs)
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile

test-slow: install   ## long verification and hard-case checks
	$(BIN)/python -m pytest -q -m slow -n auto --maxprocesses 4 --dist loadfile

graph:               ## the import graph of rhjax/ (levels, edges; fails on a cycle), from the code
	$(PYTHON) tools/import_graph.py
