#!/usr/bin/env bash
# seed 0's 4,000-update pretrain (../reacher-long-pretrain-2026-12-17/) finetuned 6k env steps as there, but with
# finetune.online_fraction=F (default 0.5): that share of every batch from the run's own episodes, where the
# actor's false-positive states are labelled 0. Then 30 evaluation seeds. One torch thread (it shared the machine).
set -e
export OMP_NUM_THREADS=${THREADS:-1} MKL_NUM_THREADS=${THREADS:-1} HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
F=${F:-0.5}; O=/work/exp/online$F; R=$(cd "$(dirname "$0")" && pwd); mkdir -p $O/ds/bench
D=$O/ds/bench/short; [ -d $D ] || { cp -r /work/exp/ds/bench/short $D; cp -r /work/exp/ds/bench/.short.mvd-cache $O/ds/bench/; }
cd /work/main
$M finetune --task reacher_blind --from /work/exp/long/pretrain --dataset $D --out $O/finetune --env-steps 6000 --recipe learn_small --quiet --device cpu \
  --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10 --set finetune.online_fraction=$F
cp $O/finetune/metrics.jsonl $R/finetune_online${F}_metrics.jsonl
$M eval $O/finetune --task reacher_blind --episodes 30 --json $R/eval30_finetune_online${F}.json
$M probe $O/finetune --dataset /work/exp/ds/b/probe --json $R/probe_finetune_online${F}.json --quiet
echo finished
