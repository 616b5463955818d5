#!/usr/bin/env bash
set -e
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M=/work/main/.venv/bin/mvd
R=/work/exp/ds
$M collect reacher_blind --policy expert --noise 0.5 --episodes 15 --root $R --repo-id bench/mixed --quiet
$M collect reacher_blind --policy random --episodes 15 --root $R --repo-id bench/mixed --quiet
$M collect reacher_blind --policy expert --noise 0.5 --episodes 20 --episode-steps 150 --seed 300000 --root $R --repo-id b/probe --quiet
$M collect reacher_blind --policy random --episodes 20 --episode-steps 150 --seed 400000 --root $R --repo-id b/probe --quiet
echo done
