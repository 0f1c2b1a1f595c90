# Two entry points for a fresh clone: `make demo` and `make test`.
# Both create .venv when it is missing and install the project into it.
PYTHON ?= python3

# Python writes the bytecode of what it imports (the project's modules, pytest's rewritten
# test modules) in every recipe, even where the environment sets PYTHONDONTWRITEBYTECODE:
# without it each service, worker and command process the suite starts compiles the
# project's sources again (~0.3 s of CPU each) and each test worker rewrites every test
# module's assertions again. The files go to __pycache__ (ignored by git).
unexport PYTHONDONTWRITEBYTECODE
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-real test-long lint layers bench clean

# The install is uv's (parallel downloads, a wheel cache shared by every clone), with
# plain pip as the fallback when uv cannot be had or fails. uv reads neither pip.conf
# nor PIP_* variables, so UV_SOURCES hands it the indexes, find-links and constraints
# pip is set up with, and --index-strategy unsafe-best-match makes it pick the versions
# pip picks (the newest over all indexes, where uv's default stops at the first index
# that has the package). --compile-bytecode writes the .pyc files at install, as pip
# does: where PYTHONDONTWRITEBYTECODE is set, nothing writes them later, and every test's
# service and worker process would compile numpy, scipy, gtsam, ... from source again.
UV_SOURCES = $(BIN)/python -m pip config list 2>/dev/null \
	| sed -n "s/^[^.]*\.\(index-url\|extra-index-url\|find-links\|constraint\)='\(.*\)'$$/\1 \2/p" \
	| while read -r key values; do for v in $$values; do echo "--$$key $$v"; done; done \
	| awk '!seen[$$0]++'

# The front end's numba kernels are compiled into numba's cache beside their sources
# (cache=True) by one process before the demo or the tests start (a second or two once
# cached): compiled on first use instead, every process of a fresh clone (each test
# worker, each service worker process) would spend ten seconds and more of CPU compiling
# the same kernels until one of them had written the cache.
WARM_KERNELS = $(BIN)/python -c 'from monoslam.service.warmup import warm_up; warm_up(5)'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	{ $(BIN)/python -m pip install --quiet uv 2>/dev/null \
	  && $(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode \
	       --index-strategy unsafe-best-match $$($(UV_SOURCES)) -e '.[dev]'; } \
	|| $(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(WARM_KERNELS)
	$(BIN)/monoslam demo

MYPY := $(BIN)/mypy filters backends service tools
# WORKERS: pytest-xdist worker processes (auto: one per core).
WORKERS ?= auto
PYTEST := $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .
	$(MYPY)
	$(MAKE) --no-print-directory layers

# import-linter reads the source tree as a plain package; the editable install's folder
# mapping (pyproject.toml package-dir) is not visible to it, so link one.
layers: $(STAMP)
	rm -rf build/layers && mkdir -p build/layers/monoslam && touch build/layers/monoslam/__init__.py
	for d in filters backends service tools; do ln -s $(CURDIR)/$$d build/layers/monoslam/$$d; done
	cd build/layers && PYTHONPATH=. $(CURDIR)/$(BIN)/lint-imports $(CURDIR)/pyproject.toml

# `make lint` and the suite, with mypy beside the rest rather than before it: on a fresh
# clone (no mypy cache) it needs half a minute of one core. It starts first, on the core
# that the kernels' compilation (one process) leaves free, and goes on beside the test
# workers, which leave CPU free while they wait on service processes. Its report follows
# the tests'; any step failing fails the target. One worker process per core (two on the
# CI machine); a test file stays on one worker, so its module-scoped renders and runs are
# made once.
test: $(STAMP)
	@mkdir -p build; $(MYPY) > build/mypy.log 2>&1 & mypy=$$!; \
	$(WARM_KERNELS) & warm=$$!; echo "ruff and layers (mypy and the kernels' compilation beside them)"; \
	$(BIN)/ruff check . && $(MAKE) --no-print-directory layers; checks=$$?; \
	wait $$warm; tests=0; \
	if [ $$checks -eq 0 ]; then echo "$(PYTEST)  (mypy beside it: build/mypy.log)"; \
	  $(PYTEST); tests=$$?; fi; \
	wait $$mypy; typed=$$?; echo "mypy:"; cat build/mypy.log; \
	if [ $$checks -ne 0 ]; then exit $$checks; fi; \
	if [ $$tests -ne 0 ]; then exit $$tests; fi; exit $$typed

# Opt-in regression tier (not in `make test` or .ci/run): pins the real sequences of
# $(MONOSLAM_DATA) (default ../shared/data) to their measured figures; skips without them.
test-real: $(STAMP)
	$(BIN)/python -m pytest -q -m real tests/real

# Opt-in long service tests (soak: 100,000 frames; faults), minutes each.
test-long: $(STAMP)
	$(BIN)/python -m pytest -q -m long

bench: $(STAMP)
	$(BIN)/monoslam bench frontend

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
