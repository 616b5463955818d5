#!/usr/bin/env bash
# seed 0's 4,000-update pretrain (../reacher-long-pretrain-2026-12-17/) resumed to 5,000 updates on the same
# `short` with world_model.reward_overshooting=K (default 5), then finetuned 6k env steps as there; every model
# evaluated on 30 seeds and probed. Alone, 2 threads. The control: the same run resumed without it (long6k).
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
K=${K:-5}; O=/work/exp/ro$K; R=$(cd "$(dirname "$0")" && pwd); mkdir -p $O/ds/bench
D=$O/ds/bench/short; [ -d $D ] || { cp -r /work/exp/ds/bench/short $D; cp -r /work/exp/ds/bench/.short.mvd-cache $O/ds/bench/; }
[ -d $O/pretrain ] || { mkdir -p $O/pretrain/checkpoints; cp -r /work/exp/long/pretrain/checkpoints/step-000004000 $O/pretrain/checkpoints/; cp /work/exp/long/pretrain/metrics.jsonl $O/pretrain/; }
SET="--set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10 --set world_model.reward_overshooting=$K"
cd /work/main
$M pretrain --dataset $D --method mvdreamingv2 --out $O/pretrain --steps 5000 --resume --override --recipe learn_small --quiet --device cpu \
  $SET --set train.checkpoint_every=500 --set train.keep_checkpoints=20
cp $O/pretrain/metrics.jsonl $R/pretrain_ro${K}_metrics.jsonl
$M eval $O/pretrain --task reacher_blind --episodes 30 --json $R/eval30_pretrain_ro${K}.json
$M finetune --task reacher_blind --from $O/pretrain --dataset $D --out $O/finetune --env-steps 6000 --recipe learn_small --quiet --device cpu $SET
cp $O/finetune/metrics.jsonl $R/finetune_ro${K}_metrics.jsonl
$M eval $O/finetune --task reacher_blind --episodes 30 --json $R/eval30_finetune_ro${K}.json
$M probe $O/finetune --dataset /work/exp/ds/b/probe --json $R/probe_finetune_ro${K}.json --quiet
echo finished
