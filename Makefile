# skidsync_ros developer commands. Every target sets up .venv when it is missing.
# DDS discovery stays on this machine: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv demo offline test lint colcon-check bench stress stress-suite clean

$(STAMP): setup.py package.xml requirements-dev.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip 'setuptools<80' wheel
	$(PY) -m pip install --quiet -r requirements-dev.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

venv: $(STAMP)

## The main job: the paper's experiment end to end (offline phase, runs, report).
demo: $(STAMP)
	$(VENV)/bin/experiment --scenario config/paper_scenario.yaml --runs 10 --seed 1 \
		--output results

## Regenerate the shipped delays file from the shipped scenario. The shipped tube is
## certified for the linearised model only: the adversarial search of the nonlinear plant
## breaks it (docs/paper-deviations.md), so the check warns here instead of refusing.
offline: $(STAMP)
	$(VENV)/bin/offline config/paper_scenario.yaml -o config/paper_delays.yaml \
		--nonlinear-check warn --jobs 2

## The test suite (core tests without ROS, node tests on rclpy executors, lint).
test: $(STAMP)
	$(PY) -m pytest -q test

lint: $(STAMP)
	$(PY) -m flake8 skidsync_ros test benchmarks launch
	$(PY) -m pydocstyle skidsync_ros

## colcon build in a scratch workspace, and check the installed executables.
colcon-check: $(STAMP)
	bash .ci/colcon_check.sh

## The multi-process tests 20 rounds in a row, two copies at once, under a 2-core CPU load.
stress: $(STAMP)
	bash scripts/stress_tests.sh 20 2 2

## The whole suite 3 times in a row from a clean clone of HEAD, under a CPU load on every core.
stress-suite:
	bash scripts/stress_suite.sh 3

bench: $(STAMP)
	$(PY) benchmarks/bench_windows.py
	$(PY) benchmarks/bench_coordinator.py
	$(PY) benchmarks/bench_lockstep.py

clean:
	rm -rf build install log results .pytest_cache
