"""Where a reacher actor puts the finger: `finger.py RUN` plays the 10 evaluation seeds with the
run's deterministic actor (as `mvd eval`) and prints, per seed, the target and the finger's mean
position and distance to the target over the last 100 steps (finger = target - to_target)."""

import glob
import sys

import numpy as np
import torch

from mvd_pipeline.envs import make_env
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint
from mvd_pipeline.stages.evaluate import EVAL_SEED, evaluate_agent

torch.set_num_threads(1)
run = sys.argv[1]
agent = agent_from_checkpoint(load_checkpoint(sorted(glob.glob(run + "/checkpoints/step-*"))[-1]))
data = []
returns, _ = evaluate_agent(agent, "reacher_blind", ["blind_right", "blind_left"], 10, probe_data=data)
env = make_env("reacher_blind", seed=0)
print(run)
for i, ((_, state), ret) in enumerate(zip(data, returns)):
    env.reset(seed=EVAL_SEED + i)
    target = env._physics.named.data.geom_xpos["target"][:2].copy()
    last = (target[None] - state[:, 2:4])[-100:]  # to_target = target - finger
    print(
        f"seed {i}: return {ret:5.0f} target ({target[0]:+.2f},{target[1]:+.2f}) |t|={np.linalg.norm(target):.2f}  "
        f"finger last-100 mean ({last[:, 0].mean():+.2f},{last[:, 1].mean():+.2f}) spread {last.std(0).mean():.2f}  "
        f"dist {np.linalg.norm(last - target, axis=1).mean():.2f}"
    )
