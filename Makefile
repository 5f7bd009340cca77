# The two commands of the README: `make demo` and `make test`. Both set everything up first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.hostpg-installed

.PHONY: setup demo test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile deploy/install_system_deps.sh
	bash deploy/install_system_deps.sh
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "hostpg needs Python >= 3.11, found " + sys.version.split()[0]'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: here it is the CPU build on disk, elsewhere a normal torch.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/hostpg demo

test: setup
	$(PY) -m pytest

bench: setup
	$(PY) benchmarks/ingest.py

clean:
	rm -rf .hostpg .pytest_cache
