# Everything a fresh machine with Python 3.11+ needs: `make demo`, `make test`, `make bench`.
# The venv is made from the distribution's Python where it is 3.11+ with venv (Debian's is linked
# statically and built with PGO and LTO: on it an agent costs 35-50 % less CPU than on a default
# source build such as pyenv's, docs/benchmarks.md), else from the first python3 on PATH;
# `make PYTHON=...` chooses another.
SYSTEM_PYTHON := $(shell /usr/bin/python3 -c 'import sys, ensurepip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null && echo /usr/bin/python3)
PYTHON ?= $(or $(SYSTEM_PYTHON),python3)
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: demo test test-fast lint bench soak clean

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv --clear $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# MAVProxy, the ground station tests/integration/test_ground_station.py drives, without the
	# GUI stack (vtk, opencv) its wheel pulls in: headless it needs only these.
	$(PY) -m pip install --quiet --no-deps MAVProxy==1.8.75 pynmeagps defusedxml pyserial
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/fleet demo

# The house's static checks: lint and format (ruff), the layers (import-linter: a forbidden
# import fails and names itself), types (mypy).
lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports
	$(PY) -m mypy

test: lint
	$(PY) -m pytest -q --durations=20  # the slowest twenty: where the suite's time goes

# The unit and property layers alone, no process started: under 2 minutes (50 s of CPU), to check a
# change in seconds. `make test`, every layer with the multi-process integration tests, is the gate.
test-fast: $(VENV)/.installed
	$(PY) -m pytest -q tests/unit tests/property

# Benchmarks report, they do not judge: each writes bench/results/<name>.json and one line;
# report.py writes the table of docs/benchmarks.md (between its markers) from them. latency.py and
# scale.py measure the bare-zenoh floor (bench/floor.py) in the same run and give their figures as
# ratios to it.
# About 25 minutes on 2 cores.
bench: $(VENV)/.installed
	cat /proc/loadavg
	$(PY) bench/sim_throughput.py
	$(PY) bench/wire_cost.py
	$(PY) bench/latency.py
	$(PY) bench/accuracy.py
	$(PY) bench/scale.py
	$(PY) bench/agent_cost.py
	$(PY) bench/agent_cost.py --watch-references
	$(PY) bench/fleet_time.py
	$(PY) bench/links.py
	$(PY) bench/safety.py
	$(PY) bench/ros2_gateway.py
	$(PY) bench/planner.py
	nice -n 10 $(PY) bench/record_cost.py
	nice -n 10 $(PY) bench/watch.py
	$(PY) bench/watch_cost.py
	$(PY) bench/report.py

# The chaos run (bench/chaos.py): Example 1, then the 31-robot fleet, each SOAK_S seconds under
# fleet launch --record while a seeded schedule kills, stops, cuts and garbles; bench/results/chaos.json.
SOAK_S ?= 600
SOAK_SEED ?= 1
soak: $(VENV)/.installed
	cat /proc/loadavg
	nice -n 10 $(PY) bench/chaos.py --config configs/example1.toml --config configs/fleet31.toml --duration $(SOAK_S) --seed $(SOAK_SEED)

clean:
	rm -rf $(VENV) out build *.egg-info
