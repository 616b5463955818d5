#!/usr/bin/env bash
# WM-only pretrain: ab.sh NAME STEPS [--set k=v ...]; then probe on the common probe set
set -e
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
NAME=$1; STEPS=$2; shift 2
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
DS=${DS:-/work/exp/ds/bench/mixed}
cd /work/main
$M pretrain --dataset $DS --out /work/exp/runs/$NAME --method mvdreamingv2 --recipe learn_small --steps $STEPS --seed 0 --quiet \
  --set train.train_behavior=false --set world_model.nce_standardize=true "$@"
$M probe /work/exp/runs/$NAME --dataset /work/exp/ds/b/probe --json /work/exp/runs/$NAME/probe.json --quiet
echo finished
