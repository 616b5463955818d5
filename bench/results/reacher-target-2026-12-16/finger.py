"""Where does the trained policy put the finger? Final finger position vs target, eval seeds."""
import sys, glob, numpy as np, torch
from mvd_pipeline.runs.checkpoint import load_checkpoint, agent_from_checkpoint
from mvd_pipeline.stages.evaluate import evaluate_agent
torch.set_num_threads(1)
run = sys.argv[1]
agent = agent_from_checkpoint(load_checkpoint(sorted(glob.glob(run + "/checkpoints/step-*"))[-1]))
data = []
returns, _ = evaluate_agent(agent, "reacher_blind", ["blind_right", "blind_left"], 10, probe_data=data)
from mvd_pipeline.envs import make_env
env = make_env("reacher_blind", seed=0)
print(run)
for i, ((feat, state), ret) in enumerate(zip(data, returns)):
    env.reset(seed=1_000_000 + i)
    target = env._physics.named.data.geom_xpos["target"][:2].copy()
    finger = target[None] - state[:, 2:4]
    last = finger[-100:]
    print(f"seed {i}: return {ret:5.0f} target ({target[0]:+.2f},{target[1]:+.2f}) |t|={np.linalg.norm(target):.2f}  "
          f"finger last-100 mean ({last[:,0].mean():+.2f},{last[:,1].mean():+.2f}) spread {last.std(0).mean():.2f}  "
          f"dist {np.linalg.norm(last - target, axis=1).mean():.2f}")
