# The two commands: `make demo` (full pipeline on the embedded sample) and `make test` (the test suite).
# Each creates .venv when missing, installs recon with the pinned constraints, and installs the
# Debian packages the dependencies need where they are missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.recon-installed

.PHONY: demo test install system-deps clean

system-deps:
	@bash scripts/system_deps.sh

$(STAMP): pyproject.toml constraints.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "recon needs Python >= 3.11 (found " + sys.version.split()[0] + ")")'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[test,dask]"
	@touch $(STAMP)

install: system-deps $(STAMP)

demo: install
	$(VENV)/bin/recon run datasets/temple_sparse_ring -o out/demo
	$(VENV)/bin/recon info out/demo

test: install
	$(PY) -m pytest -q -ra -n 2 --dist loadgroup --no-loadscope-reorder

clean:
	rm -rf out .pytest_cache
