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
DEMO_REPO ?= local/demo_reacher_blind

.PHONY: install test test-fast lint demo collect bench bench-learn clean help

help:
	@echo "make demo    - set up, then collect -> pretrain -> finetune -> eval on a small two-camera default"
	@echo "make test    - set up, then run the test suite"
	@echo "make test-fast - the suite without the tests marked slow (the inner loop, under 2 min on 2 cores; it keeps the six-method learning test)"
	@echo "make lint    - ruff lint and format check"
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

# Two pytest workers with one torch thread each: two one-thread processes do nearly twice the work of
# one two-thread process on 2 cores (the brief's 87-97 ms an update each against 78 ms alone). Work
# stealing keeps the long tests from ending on one worker. test-fast: 177 s serial -> 84-92 s over three
# runs. The whole suite, which CI runs: 819 s on a quiet machine (2 AMD EPYC cores), where CI's serial
# run took about 1,700 s with its set-up and lint.
PYTEST_2 := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist worksteal --durations=15

test: $(STAMP)
	$(PYTEST_2)

test-fast: $(STAMP)
	$(PYTEST_2) -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

DEMO_RUN ?= runs/demo
# The whole path on a small embedded default (under 2 min on 2 CPU cores), ending in numbers that mean
# something: a blind-reacher dataset of scripted-expert (noisy) and random episodes -> a short pretrain
# -> the linear probe of the true state (all cameras and each alone) -> a short finetune -> eval of the
# agent beside the random and expert policies on the same seeds (and with each camera left out).
# Re-running appends a few episodes and starts fresh runs.
demo: $(STAMP)
	$(VENV)/bin/mvd collect reacher_blind --policy expert --noise 0.5 --episodes 6 --episode-steps 100 --root $(DEMO_ROOT) --repo-id $(DEMO_REPO) --quiet
	$(VENV)/bin/mvd collect reacher_blind --policy random --episodes 4 --episode-steps 100 --root $(DEMO_ROOT) --repo-id $(DEMO_REPO) --quiet
	rm -rf $(DEMO_RUN) $(DEMO_RUN)-ft
	$(VENV)/bin/mvd pretrain --dataset $(DEMO_ROOT)/$(DEMO_REPO) --method mvdreamingv2 --recipe learn_small --steps 120 --set train.eval_every=60 --out $(DEMO_RUN) --quiet
	$(VENV)/bin/mvd probe $(DEMO_RUN) --dataset $(DEMO_ROOT)/$(DEMO_REPO) --quiet
	$(VENV)/bin/mvd finetune --task reacher_blind --from $(DEMO_RUN) --dataset $(DEMO_ROOT)/$(DEMO_REPO) --recipe learn_small --env-steps 200 --episode-steps 100 --out $(DEMO_RUN)-ft --quiet
	$(VENV)/bin/mvd eval $(DEMO_RUN)-ft --task reacher_blind --episodes 3 --episode-steps 100 --baselines random,expert --video $(DEMO_RUN)-ft/eval.mp4 --drop-each-view
	$(VENV)/bin/mvd plot $(DEMO_RUN)
	@echo "dataset:  $(DEMO_ROOT)/$(DEMO_REPO)   (LeRobotDataset('$(DEMO_REPO)', root='$(DEMO_ROOT)/$(DEMO_REPO)'))"
	@echo "pretrain: $(DEMO_RUN)/checkpoints, $(DEMO_RUN)/metrics.jsonl, $(DEMO_RUN)/pictures/, $(DEMO_RUN)/curves.png, $(DEMO_RUN)/probe/"
	@echo "finetune: $(DEMO_RUN)-ft/checkpoints, video $(DEMO_RUN)-ft/eval.mp4"

TASK ?= pendulum_dual
EPISODES ?= 10
REPO ?= local/$(TASK)
WORKERS ?= 1
collect: $(STAMP)
	$(VENV)/bin/mvd collect $(TASK) --episodes $(EPISODES) --root $(DEMO_ROOT) --repo-id $(REPO) --workers $(WORKERS)

bench: $(STAMP)
	$(PY) bench/bench_envs.py
	$(PY) bench/bench_collect.py
	$(PY) bench/bench_sampler.py
	$(PY) bench/bench_pretrain.py
	$(PY) bench/profile_update.py --time-only
	$(PY) bench/bench_update.py

# Learning check (not a test): mvdreamingv2 and dreamingv2 on reacher_blind and pendulum_dual, pretrain
# (1,500 updates) -> finetune (7k env steps) and from scratch (the same updates), beside random and expert
# on the same seeds. Budgets in updates and env steps; the wall-clock and the CPU are printed beside them.
bench-learn: $(STAMP)
	$(PY) bench/bench_learn.py

clean:
	rm -rf $(VENV) .pytest_cache bench/out

# Table 1, the learning curves (Figs. 5-7) and Fig. 8 (docs/reproduce.md): every cell x
# seed through collect -> pretrain -> finetune -> eval, JOBS runs at a time, resumable (start it again
# after a crash or Ctrl-C). PROFILE=paper: paper-size, for a GPU; PROFILE=smoke: minutes on 2 CPU cores.
# Outputs in results/$(PROFILE)/. CELLS='pendulum_dual_*' runs a subset.
PROFILE ?= paper
JOBS ?= 1
CELLS ?=
.PHONY: reproduce
reproduce: $(STAMP)
	$(VENV)/bin/mvd reproduce --profile $(PROFILE) --jobs $(JOBS) $(if $(CELLS),--cells '$(CELLS)')
