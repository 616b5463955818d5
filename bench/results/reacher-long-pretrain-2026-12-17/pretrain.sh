#!/usr/bin/env bash
# long pretrain on `short` with reward weight 10: 4,000 updates, a checkpoint every 1,000, each evaluated; alone, 2 threads
set -e
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/long; mkdir -p $O/ds/bench
D=$O/ds/bench/short; [ -d $D ] || { cp -r /work/exp/ds/bench/short $D; cp -r /work/exp/ds/bench/.short.mvd-cache $O/ds/bench/; }
cd /work/main
$M pretrain --dataset $D --method mvdreamingv2 --out $O/pretrain --steps ${STEPS:-4000} --recipe learn_small --quiet --device cpu \
  --set world_model.nce_standardize=true --set agent.bf16=false --set world_model.reward_loss_scale=10 \
  --set train.checkpoint_every=1000 --set train.keep_checkpoints=10
for c in $O/pretrain/checkpoints/step-*; do
  s=$(basename $c)
  $M eval $c --task reacher_blind --episodes 10 --json $O/eval-$s.json
  $M probe $c --dataset /work/exp/ds/b/probe --json $O/probe-$s.json --quiet
done
echo finished
