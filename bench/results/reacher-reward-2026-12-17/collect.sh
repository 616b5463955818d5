#!/usr/bin/env bash
# The two datasets of this study, beside the bench's bench/mixed (../reacher-fusion-rule-2026-12-16/collect.sh):
#   bench/seg:   the same 15 + 15 episodes of 500 steps, the expert's with half its segments held random actions;
#   bench/short: 75 + 75 episodes of 100 steps (the same 15,000 frames, five times the targets), expert as in seg.
set -e
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
R=/work/exp/ds
$M collect reacher_blind --policy expert --noise 0.5 --random-segments 0.5 --episodes 15 --root $R --repo-id bench/seg --quiet
$M collect reacher_blind --policy random --episodes 15 --root $R --repo-id bench/seg --quiet
$M collect reacher_blind --policy expert --noise 0.5 --random-segments 0.5 --episodes 75 --episode-steps 100 --root $R --repo-id bench/short --quiet
$M collect reacher_blind --policy random --episodes 75 --episode-steps 100 --root $R --repo-id bench/short --quiet
echo finished
