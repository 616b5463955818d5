# mvd-pipeline. Two commands matter on a fresh machine: `make demo` and `make test`; each does the
# whole set-up (system packages, Python >= 3.12 venv, pinned dependencies) by itself.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM := false

DEMO_ROOT ?= datasets
DEMO_REPO ?= local/demo_pendulum_dual

.PHONY: install test demo collect bench clean help

help:
	@echo "make demo    - set up, then collect a small two-camera dataset (the main job, small default)"
	@echo "make test    - set up, then run the test suite"
	@echo "make collect TASK=pendulum_dual EPISODES=10 REPO=local/NAME - collect a dataset"
	@echo "make bench   - benchmarks (print figures)"

install: $(STAMP)

$(STAMP): pyproject.toml scripts/find_python.sh scripts/install_system_deps.sh
	scripts/install_system_deps.sh
	@test -x $(PY) || $$(scripts/find_python.sh) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	$(PY) -m pip check
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/mvd collect pendulum_dual --episodes 4 --episode-steps 100 --root $(DEMO_ROOT) --repo-id $(DEMO_REPO)
	@echo "dataset: $(DEMO_ROOT)/$(DEMO_REPO)  (load it with LeRobotDataset('$(DEMO_REPO)', root='$(DEMO_ROOT)/$(DEMO_REPO)'))"

TASK ?= pendulum_dual
EPISODES ?= 10
REPO ?= local/$(TASK)
WORKERS ?= 1
collect: $(STAMP)
	$(VENV)/bin/mvd collect $(TASK) --episodes $(EPISODES) --root $(DEMO_ROOT) --repo-id $(REPO) --workers $(WORKERS)

bench: $(STAMP)
	$(PY) bench/bench_envs.py
	$(PY) bench/bench_collect.py
	$(PY) bench/bench_update.py

clean:
	rm -rf $(VENV) .pytest_cache bench/out
