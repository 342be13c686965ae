# poclab task runner. `make lab` installs and opens the notebooks; `make test` installs and runs every test.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# Extra pip arguments, e.g. PIP_EXTRA="torch==2.13.0" to pin the CPU build of torch.
PIP_EXTRA ?=

.PHONY: install lab test test-fast bench notebooks docs site clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip

install: $(BIN)/python
	$(BIN)/python -m pip install -e ".[dev]" $(PIP_EXTRA)

lab: install
	$(BIN)/jupyter lab notebooks/00_quickstart.ipynb

# The environment nbval checks the notebooks' stored outputs in: one thread and the same x86 kernels on every CPU
# (tools/notebook_env.py says why; tools/run_notebooks.py stores the outputs in it).
NOTEBOOK_ENV := $(shell $(PYTHON) tools/notebook_env.py)

# Unit tests, then every notebook executed by nbval.
test: install
	$(BIN)/python -m pytest -n 2 tests
	$(NOTEBOOK_ENV) $(BIN)/python -m pytest --nbval notebooks

test-fast: install
	$(BIN)/python -m pytest -n 2 -x tests -m "not slow and not browser"

# Re-execute every notebook in place (after a library or weights change), without the saved widget state.
notebooks: install
	$(BIN)/python tools/run_notebooks.py

# A static HTML site of every executed notebook in build/site/ (docs/site.md): the 3D views orbit offline, with no
# kernel; npm fetches the pinned scripts of tools/site/package-lock.json on the first build.
site: install
	$(NOTEBOOK_ENV) $(BIN)/python tools/build_site.py --exercises

# Regenerate docs/cli.md from the command line's parsers (tests/test_docs.py checks that it is current).
docs: install
	$(BIN)/python tools/cli_docs.py

bench: install
	$(BIN)/poclab bench sdf
	$(BIN)/poclab bench --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
