#!/usr/bin/env bash
# Which states anchor the multi-view NCE (world_model.nce_anchor = fused | per_view | both), compared
# by the linear state probe: one pretrain per option on the same dataset for MINUTES each, two at a
# time with one torch thread, then `mvd probe` (all cameras and each alone).
# Usage: bench/bench_nce_anchor.sh DATASET [MINUTES=4] [OUT=bench/out/nce_anchor]
set -euo pipefail
cd "$(dirname "$0")/.."
DATASET=${1:?a dataset folder, e.g. bench/out/learn/pendulum_dual/datasets/bench/mixed}
MINUTES=${2:-4}
OUT=${3:-bench/out/nce_anchor}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
printf '%s\n' fused per_view both | xargs -P 2 -I{} sh -c \
  ".venv/bin/mvd pretrain --dataset '$DATASET' --method mvdreamingv2 --recipe learn_small --out '$OUT/{}' \
   --quiet --device cpu --set world_model.nce_anchor={} --set train.max_minutes=$MINUTES > '$OUT/{}.log' 2>&1"
for anchor in fused per_view both; do
  echo "== nce_anchor = $anchor"
  .venv/bin/mvd probe "$OUT/$anchor" --dataset "$DATASET" --quiet | head -n -2
done
