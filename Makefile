# mocapd: `make demo` and `make test` set everything up from nothing, then run.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.mocapd-installed
# every other package at the version last tested (a fresh clone gets what CI ran)
PIN     := -c constraints.txt
# torch is pinned to the CPU build that lies on the machine's disk; an open
# range would pull a multi-GB CUDA build. That build is a Python 3.11 wheel: on
# another Python (3.12, 3.13) the same pin gets the registry's CUDA build (~4.6 GB
# in .venv, works on CPU). REFINE=0 leaves out torch and the refine extra (A-NeRF);
# the tests marked torch then skip.
TORCH   := torch==2.13.0
REFINE  ?= 1
ifeq ($(REFINE),0)
EXTRAS  := dev,ray
else
EXTRAS  := dev,refine,ray
endif

.PHONY: setup test demo bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	# a venv without pip (Debian/Ubuntu without python3-venv leave one behind) is made again
	$(BIN)/python -m pip --version >/dev/null 2>&1 || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
ifneq ($(REFINE),0)
	$(BIN)/python -m pip install -q $(PIN) $(TORCH)
else
	@echo "REFINE=0: torch and the refine extra left out (tests marked torch skip)"
endif
	$(BIN)/python -m pip install -q $(PIN) -e '.[$(EXTRAS)]'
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
