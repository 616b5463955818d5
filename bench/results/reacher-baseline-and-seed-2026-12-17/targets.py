"""Why 30 evaluation seeds lower every row: each seed's target distance from the arena's centre, and
the returns of eval30.sh's models split at 0.1 (the finger reaches targets nearer than that,
../reacher-long-pretrain-2026-12-17/finger_finetune*.txt). usage: python targets.py > targets.txt"""

import json
from pathlib import Path

import numpy as np

from mvd_pipeline.envs import make_env
from mvd_pipeline.stages.evaluate import EVAL_SEED

here = Path(__file__).parent
runs = {p.stem.removeprefix("eval30_"): json.loads(p.read_text()) for p in sorted(here.glob("eval30_*.json"))}
returns = {name: s["results"][0]["returns"] for name, s in runs.items()}
returns["random"] = runs["mvdreamingv2-seed0"]["baselines"]["random"]["returns"]
env = make_env("reacher_blind", seed=0)
distance = []
for i in range(30):
    env.reset(seed=EVAL_SEED + i)
    distance.append(float(np.linalg.norm(env._physics.named.data.geom_xpos["target"][:2])))
distance = np.array(distance)
near = distance < 0.1
print(f"target distance from the centre: seeds 0-9 mean {distance[:10].mean():.3f}, 10-29 {distance[10:].mean():.3f}")
print(f"targets nearer than 0.1: {near[:10].sum()} of seeds 0-9, {near[10:].sum()} of seeds 10-29")
for name, r in returns.items():
    r = np.array(r)
    print(
        f"{name:30s} target < 0.1: {r[near].mean():6.1f} ({near.sum()} seeds)   >= 0.1: {r[~near].mean():6.1f} ({(~near).sum()})"
    )
