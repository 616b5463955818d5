"""Does a run's reward head know where the finger is relative to the target, on episodes it never saw?

usage: reward_head.py RUN [DATASET] [--per-episode]
Filters every episode of DATASET (default: the common probe set) with `mvd probe`'s
`episode_features` (posterior modes), predicts the reward at every step and compares it with the true reward, split by how far the
target lies from the arena's centre (where parking the finger pays), by finger-target distance, and
by the policy that played each episode (from the dataset's provenance). The finger's position comes from
the joint angles by the simulator's forward kinematics; the target's is finger + to_target.
"""

import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch

from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.envs import make_env
from mvd_pipeline.runs import probe as P
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint

torch.set_num_threads(1)
run = sys.argv[1]
args = [a for a in sys.argv[2:] if not a.startswith("--")]
dataset = Path(args[0] if args else "/work/exp/ds/b/probe")
agent = agent_from_checkpoint(load_checkpoint(sorted(glob.glob(run + "/checkpoints/step-*"))[-1]))
agent.eval()
wm = agent.world_model
views = ["blind_right", "blind_left"]
cache = EpisodeCache.load_or_build(dataset, views=views, image_size=64)
n = cache.num_episodes
states = P.read_states(dataset, range(n))
env = make_env("reacher_blind", seed=0)
env.reset(seed=0)
physics = env._physics


def finger_xy(angles: np.ndarray) -> np.ndarray:
    out = np.empty((len(angles), 2))
    for i, q in enumerate(angles):
        physics.data.qpos[:2] = q
        physics.forward()
        out[i] = physics.named.data.geom_xpos["finger"][:2]
    return out


episodes = [cache.episode(ep) for ep in range(n)]
# the probe's filtering (posterior modes, a_{t-1}, is_first at the start), all cameras
features = P.episode_features(agent, episodes, views, [("all", views)])["all"]
rows = []  # episode, true reward, predicted, |target|, |finger|, finger-target distance, joint speed
for ep, d in enumerate(episodes):
    reward = np.zeros(len(d["reward"]), np.float32)
    reward[1:] = d["reward"][:-1]  # the model's r_t is the reward received on arriving at x_t
    with torch.no_grad():
        predicted = wm.reward(torch.from_numpy(features[ep])).float().numpy()
    s = states[ep]
    finger = finger_xy(s[:, :2])
    target = finger + s[:, 2:4]
    for i in range(1, len(reward)):
        rows.append(
            (
                ep,
                reward[i],
                predicted[i],
                np.linalg.norm(target[i]),
                np.linalg.norm(finger[i]),
                np.linalg.norm(target[i] - finger[i]),
                np.abs(s[i, 4:6]).sum(),
            )
        )
ep, r, p, target_r, finger_r, dist, speed = np.array(rows).T


def mean(x):
    return float(x.mean()) if x.size else float("nan")


print(run, f"({len(r)} frames of {n} episodes of {dataset})")
print(
    f"overall: true reward mean {r.mean():.3f}, predicted {p.mean():.3f}, corr {np.corrcoef(r, p)[0, 1]:+.2f}, "
    f"mse {((r - p) ** 2).mean():.4f} (mean predictor {r.var():.4f})"
)
near = target_r < 0.1
for name, sel in (("target near centre (<0.1)", near), ("target far (>=0.1)", ~near)):
    on, off = sel & (r > 0.5), sel & (r < 0.5)
    print(
        f"  {name}: frames {sel.sum()}, rewarded {on.sum()}: predicted when rewarded {mean(p[on]):.3f}, "
        f"when not {mean(p[off]):.3f}; corr {np.corrcoef(r[sel], p[sel])[0, 1]:+.2f}"
    )
for lo, hi in ((0, 0.03), (0.03, 0.06), (0.06, 0.1), (0.1, 0.2), (0.2, 1)):
    sel = (~near) & (dist >= lo) & (dist < hi)
    print(
        f"  target far, finger-target distance [{lo:.2f},{hi:.2f}): frames {sel.sum():5d}, "
        f"true {mean(r[sel]):.3f}, predicted {mean(p[sel]):.3f}"
    )
policies = []  # the policy of each episode, in order
for entry in json.loads((dataset / "meta" / "mvd_provenance.json").read_text()):
    policies += [entry["policy"]] * entry["episodes_added"]
expert = np.array([policies[int(e)] == "expert" for e in ep])
slow = speed < np.median(speed)
print("  unrewarded frames (finger >= 0.1 from the target), by policy and joint speed (median split):")
for policy, ps in (("expert", expert), ("random", ~expert)):
    for pace, ss in (("slow", slow), ("fast", ~slow)):
        sel = ps & ss & (dist >= 0.1)
        print(f"    {policy} {pace}: frames {sel.sum():5d}, true {mean(r[sel]):.3f}, predicted {mean(p[sel]):.3f}")
if "--per-episode" in sys.argv:
    for e in range(n):
        sel = ep == e
        print(
            f"    episode {e:2d}: true {r[sel].mean():.3f} predicted {p[sel].mean():.3f} "
            f"|target| {target_r[sel][0]:.2f} mse {((r[sel] - p[sel]) ** 2).mean():.3f}"
        )
