# acv_ros: one command sets everything up from nothing and runs the main job or the tests.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# DDS discovery stays on this machine in every process started from here.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp
# OpenVINO's model converter reports usage over the network unless opted out.
export OPENVINO_TELEMETRY_OPTOUT := 1

.PHONY: all venv test lint typecheck demo gpu-check clean

all: test

$(STAMP): requirements.txt setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps -e .
	touch $@

venv: $(STAMP)

lint: venv
	$(BIN)/ruff check acv_core acv_ros test launch setup.py

typecheck: venv
	$(BIN)/mypy

test: venv
	$(BIN)/python -m pytest
	$(MAKE) lint
	$(MAKE) typecheck

demo: venv
	$(BIN)/python -m acv_ros.demo --out out/demo

# On an NVIDIA GPU (PyTorch built with CUDA): the whole output in fp16 at 384x1248 beside the
# official Fast-ACVNet, and its disparities against PyTorch fp32 on the CPU.
gpu-check: venv
	$(BIN)/python -m acv_core.cli bench --device cuda --precision fp16 --backend torch \
	    --height 384 --width 1248 --runs 10 --against-cpu --json

clean:
	rm -rf build install log out .pytest_cache .mypy_cache .ruff_cache *.egg-info
