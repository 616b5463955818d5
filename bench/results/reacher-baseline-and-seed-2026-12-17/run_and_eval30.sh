#!/usr/bin/env bash
# One more row of this folder: pipeline.sh for METHOD/SEED, then its finetuned model on the 30 evaluation
# seeds of eval30.sh, and its files copied here under the names table.py reads. Alone, 2 threads.
set -e
METHOD=${METHOD:?} SEED=${SEED:?}
R=$(cd "$(dirname "$0")" && pwd); RUN=$METHOD-seed$SEED; O=/work/exp/$RUN
"$R/pipeline.sh"
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 HF_HUB_OFFLINE=1 MUJOCO_GL=egl
cd /work/main
.venv/bin/python -m mvd_pipeline.cli eval $O/finetune --task reacher_blind --episodes 30 --json $R/eval30_$RUN.json
for s in pretrain finetune; do cp $O/${s}_eval.json $R/${RUN}_${s}_eval.json; cp $O/$s/metrics.jsonl $R/${RUN}_${s}_metrics.jsonl; done
cp $O/finetune_probe.json $R/${RUN}_finetune_probe.json
echo finished
