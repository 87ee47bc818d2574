# Two commands on a fresh machine:  `make demo` (install + run the demo)  and  `make test`.
# The venv is made with the newest of python3.13, python3.12, python3.11 that runs here, or with PYTHON=...
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHONS := python3.13 python3.12 python3.11
SUPPORTED := import sys; sys.exit(not (3, 11) <= sys.version_info[:2] < (3, 14))
ifeq ($(origin PYTHON),undefined)
# a name that exists but does not run (a pyenv shim of a version not selected) is skipped
PYTHON := $(firstword $(foreach p,$(PYTHONS),$(shell $(p) -c '$(SUPPORTED)' >/dev/null 2>&1 && echo $(p))))
endif

.PHONY: install demo test lint clean

$(VENV)/.installed: pyproject.toml constraints.txt
	@if [ -z "$(PYTHON)" ]; then \
	  echo "error: no Python 3.11, 3.12 or 3.13 found (tried $(PYTHONS)); install one, or name it: make PYTHON=/path/to/python3.12" >&2; \
	  exit 2; \
	fi
	@$(PYTHON) -c '$(SUPPORTED)' >/dev/null 2>&1 || { \
	  echo "error: PYTHON=$(PYTHON) does not run or is not Python 3.11, 3.12 or 3.13" >&2; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,export,cluster]'
	touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/online3r-app --demo --out runs/demo

test: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV)
