# The two commands of the README: `make demo` (the main job) and `make test` (the whole test suite).
# Each creates .venv when it is missing; the CPU build of torch comes from TORCH_SPEC
# (override it, e.g. TORCH_SPEC=torch, to take a CUDA build on a GPU machine).

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast bench setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e ".[formats,eval,ros,viewer,test,camera]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/event3r-stream demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
