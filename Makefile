# The two commands of the README:
#   make demo   install batchik in .venv and solve 10,000 Panda targets, printing a summary
#   make test   install batchik with its test extra in .venv and run the whole test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Pinned so that pip takes the CPU build on this project's machines' disk; an unpinned torch
# (or a range admitting a newer release) would pull a CUDA build of several GB.
TORCH  ?= torch==2.13.0

.PHONY: demo test bench install install-test install-bench

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

install: $(PY)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e .

install-test: install
	$(PY) -m pip install --quiet -e ".[test]"

install-bench: install
	$(PY) -m pip install --quiet -e ".[bench]"

demo: install
	$(VENV)/bin/batchik demo --robot panda --n 10000

test: install-test
	$(PY) -m pytest -q

bench: install-bench
	$(PY) benchmarks/bench_ik.py
