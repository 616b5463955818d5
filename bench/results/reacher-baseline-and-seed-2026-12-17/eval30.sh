#!/usr/bin/env bash
# 30 evaluation seeds (0-29; the bench's 10 are 0-9) for the three finetuned models and for random and expert,
# so that one 10-seed draw does not decide a row. Alone, 2 threads.
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
R=/work/main/bench/results/reacher-baseline-and-seed-2026-12-17
cd /work/main
$M eval /work/exp/long/finetune --task reacher_blind --episodes 30 --baselines random,expert --json $R/eval30_mvdreamingv2-seed0.json
$M eval /work/exp/mvdreamingv2-seed1/finetune --task reacher_blind --episodes 30 --json $R/eval30_mvdreamingv2-seed1.json
$M eval /work/exp/dreamingv2-seed0/finetune --task reacher_blind --episodes 30 --json $R/eval30_dreamingv2-seed0.json
# the other two finetunes of ../reacher-long-pretrain-2026-12-17/ (from 6,000 updates; the 4,000 run's resumed to 12k env steps)
$M eval /work/exp/long6k/finetune --task reacher_blind --episodes 30 --json $R/eval30_mvdreamingv2-seed0-from6000.json
$M eval /work/exp/long12/finetune --task reacher_blind --episodes 30 --json $R/eval30_mvdreamingv2-seed0-12k.json
echo finished
