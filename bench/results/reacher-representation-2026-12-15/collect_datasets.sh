#!/usr/bin/env bash
# dataset B: many short episodes (same frames as the bench's 30 x 500); P: a common probe dataset
set -e
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M=/work/main/.venv/bin/mvd
$M collect reacher_blind --policy expert --noise 0.5 --episodes 75 --episode-steps 100 --seed 100000 --root /work/exp/ds2 --repo-id b/short --quiet
$M collect reacher_blind --policy random --episodes 75 --episode-steps 100 --seed 200000 --root /work/exp/ds2 --repo-id b/short --quiet
$M collect reacher_blind --policy expert --noise 0.5 --episodes 20 --episode-steps 150 --seed 300000 --root /work/exp/ds2 --repo-id b/probe --quiet
$M collect reacher_blind --policy random --episodes 20 --episode-steps 150 --seed 400000 --root /work/exp/ds2 --repo-id b/probe --quiet
