#!/usr/bin/env bash
# the 4,000-update run's finetune, copied and resumed from 6k to 12k env steps; alone, 2 threads
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/long12; mkdir -p $O/ds/bench
[ -d $O/ds/bench/short ] || { cp -r /work/exp/long/ds/bench/short $O/ds/bench/; cp -r /work/exp/long/ds/bench/.short.mvd-cache $O/ds/bench/ 2>/dev/null || true; }
[ -d $O/finetune ] || cp -r /work/exp/long/finetune $O/finetune
cd /work/main
$M finetune --task reacher_blind --dataset $O/ds/bench/short --out $O/finetune --resume --override --env-steps 12000 --recipe learn_small --quiet --device cpu \
  --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10
$M eval $O/finetune --task reacher_blind --episodes 10 --json $O/finetune_eval.json
$M probe $O/finetune --dataset /work/exp/ds/b/probe --json $O/finetune_probe.json --quiet
echo finished
