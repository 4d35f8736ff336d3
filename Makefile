# Single entry point. `make demo` and `make test` each run the idempotent set-up first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: setup demo test test-fast lint bench clean

setup:
	@bash scripts/setup_env.sh

demo: setup
	@$(PY) -m ocr_nodes.ros.demo

test: setup
	@$(PY) -m pytest -q test

test-fast: setup
	@$(PY) -m pytest -q test/unit

lint: setup
	@$(PY) -m pytest -q test/ros/test_lint.py

bench: setup
	@$(VENV)/bin/ocr bench all

clean:
	rm -rf build install log out .pytest_cache
