# mocapd: `make demo` and `make test` set everything up from nothing, then run.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.mocapd-installed
# every other package at the version last tested (a fresh clone gets what CI ran)
PIN     := -c constraints.txt
# torch is pinned to the CPU build that lies on the machine's disk; an open
# range would pull a multi-GB CUDA build.
TORCH   := torch==2.13.0

.PHONY: setup test demo bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(PIN) $(TORCH)
	$(BIN)/python -m pip install -q $(PIN) -e '.[dev,refine,ray]'
	# compile the fitting kernels into numba's cache once, here (tens of seconds)
	$(BIN)/mocapd warm --all
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/mocapd demo $(DEMO_ARGS)

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
