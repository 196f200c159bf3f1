# The two commands of the README:
#   make demo   install batchik in .venv and solve 10,000 Panda targets, printing a summary
#   make test   install batchik with its test extra in .venv and run the whole test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Pinned so that pip takes the CPU build on this project's machines' disk; an unpinned torch
# (or a range admitting a newer release) would pull a CUDA build of several GB.
TORCH  ?= torch==2.13.0

.PHONY: demo test bench install install-test install-bench install-browser clean-cache

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# The last step compiles batchik's numba kernels into numba's cache (1-2 min on 2 cores; a few seconds
# when the cache is already there): no solve, worker or test waits for the compiler afterwards.
install: $(PY)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e .
	$(VENV)/bin/batchik precompile

install-test: install install-browser
	$(PY) -m pip install --quiet -e ".[test]"

# The 3D viewer's screenshot test needs a headless browser: Debian's chromium, installed when absent
# and this runs as root with apt-get; elsewhere that test is skipped (and fails under CI=true).
install-browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing chromium (apt-get) for the viewer screenshot test"; \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >/dev/null \
	      || echo "warning: could not install chromium; the screenshot test will not run"; \
	  else echo "note: no chromium and not root with apt-get; the screenshot test will not run"; fi; }

install-bench: install
	$(PY) -m pip install --quiet -e ".[bench]"

demo: install
	$(VENV)/bin/batchik demo --robot panda --n 10000

# Two pytest workers (pytest-xdist), a test file each at a time: the suite is mostly single-threaded
# Python and process start-up, so the 2 cores of this project's machines halve its time. The files
# go out in tests/conftest.py's order (the slowest first, so that neither worker ends alone on one).
test: install-test
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

bench: install-bench
	$(PY) benchmarks/bench_ik.py

# numba's cache: a kernel's entry is invalidated when its own file changes, not when a kernel it calls
# from another file does (a stale entry can then fail as it loads: "NRT_adapt_ndarray_to_python
# 'descr' is NULL"). After editing kernels, drop every entry; the next solve or precompile rebuilds them.
clean-cache:
	find src -name "*.nbi" -delete -o -name "*.nbc" -delete
