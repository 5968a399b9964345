# Vial insertion stack: `make demo` and `make test` each do all set-up on a fresh machine.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV_STAMP := .venv/.requirements-installed
ENV := . tools/env.sh
COLCON_ARGS := --cmake-args -DPython3_EXECUTABLE=$(CURDIR)/.venv/bin/python -DBUILD_TESTING=OFF

.PHONY: help setup build demo test lint bench clean

help:
	@echo "make demo   - set up, build, and run the main job in the simulated cell"
	@echo "make test   - set up, build, and run every test"
	@echo "make setup  - create .venv from requirements.txt and build the workspace"
	@echo "make bench  - run the benchmarks of docs/benchmarks.md"

$(VENV_STAMP): requirements.txt tools/setup_venv.sh tools/fix_ros_wheel_cmake.py
	bash tools/setup_venv.sh

setup: $(VENV_STAMP) build

build: $(VENV_STAMP)
	$(ENV) && colcon build $(COLCON_ARGS)

# A short recorded campaign: 2 trials of each modality, the table, the figures, the bag.
DEMO_DIR := out/demo/$(shell date +%Y%m%d-%H%M%S)

demo: setup
	$(ENV) && ros2_run() { "install/$$1/lib/$$1/$$2" "$${@:3}"; } && \
	  ros2_run vial_insertion vial_campaign --modalities visual,force,tactile,force_tactile \
	    --trials 2 --seed 1000 --output $(DEMO_DIR) --paper

test: setup
	$(ENV) && pytest

lint:
	$(ENV) && flake8

bench: setup
	$(ENV) && python bench/cell_rtf.py

clean:
	rm -rf build install log out
