#!/usr/bin/env bash
# The long-pretrain pipeline of reacher-long-pretrain-2026-12-17 for another method or seed:
# pretrain 4,000 updates on `short` (reward weight 10, standardised NCE, fp32), evaluate, finetune 6k env steps,
# evaluate and probe. METHOD=dreamingv2 SEED=0 is the stacked baseline; METHOD=mvdreamingv2 SEED=1 a second seed.
# Alone on the machine, 2 threads.
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
METHOD=${METHOD:?METHOD=dreamingv2 or mvdreamingv2} SEED=${SEED:-0}
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/$METHOD-seed$SEED; mkdir -p $O/ds/bench
D=$O/ds/bench/short; [ -d $D ] || { cp -r /work/exp/ds/bench/short $D; cp -r /work/exp/ds/bench/.short.mvd-cache $O/ds/bench/; }
SETTINGS="--recipe learn_small --quiet --device cpu --seed $SEED --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10"
cd /work/main
$M pretrain --dataset $D --method $METHOD --out $O/pretrain --steps 4000 $SETTINGS --set train.checkpoint_every=1000 --set train.keep_checkpoints=10
$M eval $O/pretrain --task reacher_blind --episodes 10 --json $O/pretrain_eval.json
$M finetune --task reacher_blind --from $O/pretrain --dataset $D --out $O/finetune --env-steps 6000 $SETTINGS
$M eval $O/finetune --task reacher_blind --episodes 10 --json $O/finetune_eval.json
$M probe $O/finetune --dataset /work/exp/ds/b/probe --json $O/finetune_probe.json --quiet
echo finished
