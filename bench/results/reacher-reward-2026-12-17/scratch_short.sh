#!/usr/bin/env bash
# from scratch, 17k env steps, online episodes of 100 agent steps (85 targets instead of 17), reward weight 10; alone, 2 threads
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/lanes/scratch_short_rs10; mkdir -p $O
cd /work/main
$M finetune --task reacher_blind --from-scratch --method mvdreamingv2 --dataset $O/ds/bench/scratch --out $O/scratch --env-steps 17000 --episode-steps 100 \
  --recipe learn_small --quiet --device cpu --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10
$M eval $O/scratch --task reacher_blind --episodes 10 --json $O/scratch_eval.json
echo finished
