# fsjax: two commands for a newcomer.  `make demo` and `make test`.
SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.fsjax-installed

# Find a Python >= 3.12: $(PYTHON) if given, else python3.13/python3.12/python3 on PATH,
# else pyenv's or /usr/local's installs.  Each candidate is run, not just looked up.
PYTHON ?= $(shell for c in python3.14 python3.13 python3.12 python3 \
            $$HOME/.pyenv/versions/3.1[2-9]*/bin/python3 /root/.pyenv/versions/3.1[2-9]*/bin/python3 \
            /usr/local/bin/python3.1[2-9] /usr/bin/python3.1[2-9]; do \
            $$c -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1 \
            && { echo $$c; break; }; done)

.PHONY: demo test venv bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml requirements-tested.txt
	@if [ -z "$(PYTHON)" ]; then \
	  echo "error: fsjax needs Python >= 3.12 (jax >= 0.11 requires it) and none was found."; \
	  echo "       Install python3.12 or pass PYTHON=/path/to/python3.12 to make."; exit 1; fi
	@echo "Using $(PYTHON) ($$($(PYTHON) --version))"
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements-tested.txt
	$(PY) -m pip install -q --no-deps -e .
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/fsjax demo --object bunny --out out/demo

# Two worker processes, a test file each at a time (a file's fixtures and compiles stay in one
# process): the suite is mostly single-threaded XLA compiles.  TEST_WORKERS=0 runs it in one.
# --no-loadscope-reorder: the workers take the files longest first (tests/conftest.py).
TEST_WORKERS ?= 2

test: $(STAMP)
	@set +e; $(VENV)/bin/python -m pytest $$( [ "$(TEST_WORKERS)" = 0 ] || echo "-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder" ) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

bench: $(STAMP)
	$(VENV)/bin/fsjax bench --out experiments/results

clean:
	rm -rf $(VENV) out .pytest_cache
