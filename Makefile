# Everything a fresh machine with Python 3.11+ needs: `make demo`, `make test`, `make bench`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: demo test typecheck bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/fleet demo

test: $(VENV)/.installed
	$(PY) -m pytest -q
	$(PY) -m mypy

clean:
	rm -rf $(VENV) out build *.egg-info
