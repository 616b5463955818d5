#!/usr/bin/env bash
# [SRC=DATASET] lanes.sh NAME pf|scratch [--set k=v ...] (SRC: a dataset under /work/exp/ds/bench, default mixed): the bench's lanes at the old bench row's update/env-step counts
# (pretrain 1,300 updates + finetune 6k env steps; scratch 17k env steps), from /work/exptree
set -e
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
NAME=$1; LANE=$2; shift 2
M="/work/main/.venv/bin/python -m mvd_pipeline.cli"
O=/work/exp/lanes/$NAME; mkdir -p $O
cd /work/exptree
COMMON="--recipe learn_small --quiet --device cpu --set world_model.nce_standardize=true --set agent.bf16=false"
if [ $LANE = pf ]; then
  SRC=${SRC:-mixed}; D=$O/ds/bench/$SRC; mkdir -p $O/ds/bench; [ -d $D ] || { cp -r /work/exp/ds/bench/$SRC $D; cp -r /work/exp/ds/bench/.$SRC.mvd-cache $O/ds/bench/; }
  $M pretrain --dataset $D --method mvdreamingv2 --out $O/pretrain --steps 1300 $COMMON "$@"
  $M eval $O/pretrain --task reacher_blind --episodes 10 --json $O/pretrain_eval.json
  $M probe $O/pretrain --dataset /work/exp/ds/b/probe --json $O/pretrain_probe.json --quiet
  $M finetune --task reacher_blind --from $O/pretrain --dataset $D --out $O/finetune --env-steps 6000 $COMMON "$@"
  $M eval $O/finetune --task reacher_blind --episodes 10 --json $O/finetune_eval.json
  $M probe $O/finetune --dataset /work/exp/ds/b/probe --json $O/finetune_probe.json --quiet
else
  $M finetune --task reacher_blind --from-scratch --method mvdreamingv2 --dataset $O/ds/bench/scratch --out $O/scratch --env-steps 17000 $COMMON "$@"
  $M eval $O/scratch --task reacher_blind --episodes 10 --json $O/scratch_eval.json
  $M probe $O/scratch --dataset /work/exp/ds/b/probe --json $O/scratch_probe.json --quiet
fi
echo finished
