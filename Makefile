# The README's two commands: `make demo` and `make test`. Both build .venv when missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.objreg-installed

.PHONY: demo test bench lint install clean-workspace

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall only when the project metadata changed: quick when already installed.
# Bytecode is compiled by compileall on every core (pip would do it file by file, ~35 s more),
# and it must be: with PYTHONDONTWRITEBYTECODE set, nothing else writes it and every command
# would compile torch from source. A few wheels ship files for newer Pythons, which fail to
# compile here as they do under pip: hence `|| true`.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet --no-compile -e '.[dev]'
	$(BIN)/python -m compileall -qq -j 0 $(VENV)/lib || true
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/objreg demo

# Two workers (pytest-xdist), a test file each at a time: much of the suite waits on objreg
# subprocesses, servers and git/DVC. 573 s against 769 s in one process, back to back on the
# same 2 cores (at commit 9edd5cb). On the pretrained backbone (2026-12-18): 518-531 s, and 571 s
# in a fresh-clone .ci/run after a 5 min install; 888 s at 1eb21cc. tests/conftest.py then set
# OMP_NUM_THREADS=1 (and the tiny workspace train.num_threads: 1): two workers with a thread a
# core each had oversubscribed the 2 cores. Back to back, the learn faults and concurrency files
# took 129 s against 157 s; the whole suite 536 s (2026-12-19).
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile tests

bench: $(STAMP)
	$(BIN)/python -m benchmarks

lint: $(STAMP)
	$(BIN)/ruff check ml tasks flows tests benchmarks tools
