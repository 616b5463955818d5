#!/usr/bin/env bash
# finetune 6k env steps from a long pretrain's newest checkpoint, as the lanes; alone, 2 threads
# RUN=long (default): the 4,000-update run; RUN=long6k: the copy resumed to 6,000 (resume.sh)
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/${RUN:-long}; D=$O/ds/bench/short
cd /work/main
$M finetune --task reacher_blind --from $O/pretrain --dataset $D --out $O/finetune --env-steps ${ENV_STEPS:-6000} --recipe learn_small --quiet --device cpu \
  --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10
$M eval $O/finetune --task reacher_blind --episodes 10 --json $O/finetune_eval.json
$M probe $O/finetune --dataset /work/exp/ds/b/probe --json $O/finetune_probe.json --quiet
echo finished
