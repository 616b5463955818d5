"""The lift expert, measured in a process of its own (robosuite never shares one with dm_control);
test_experts.py asserts on the JSON line it prints. By hand: `python tests/envs/lift_expert_probe.py`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

import mvd_pipeline  # noqa: E402,F401  (sets MUJOCO_GL before mujoco is imported)
from mvd_pipeline.envs import make_env  # noqa: E402
from mvd_pipeline.stages.policies import make_policy  # noqa: E402


def episode(env, policy, seed: int) -> dict:
    """Actions, the cube's highest rise above its start, and whether the last step succeeded."""
    policy.reset(seed)
    outcome = env.reset(seed=seed)
    start_z = env.expert_state()["cube_pos"][2]
    actions, rise, total = [], 0.0, 0.0
    while not outcome.done:
        actions.append(policy.act(outcome))
        outcome = env.step(actions[-1])
        rise = max(rise, env.expert_state()["cube_pos"][2] - start_z)
        total += outcome.reward
    return {
        "actions": np.stack(actions),
        "rise": float(rise),
        "success": bool(outcome.info["success"]),
        "return": total,
    }


def main() -> dict:
    env = make_env("lift_single", size=16, seed=0, episode_steps=80)
    expert, random = episode(env, make_policy("expert", env), 5), episode(env, make_policy("random", env), 5)
    noisy = make_policy("expert", env, noise=0.3)
    a, b, c = (episode(env, noisy, seed) for seed in (7, 7, 8))
    plain = episode(env, make_policy("expert", env, noise=0.0), 7)
    env.close()
    return {
        "expert_rise": expert["rise"],
        "expert_success": expert["success"],
        "expert_return": expert["return"],
        "random_rise": random["rise"],
        "random_return": random["return"],
        "noisy_same_seed_same": bool(np.array_equal(a["actions"], b["actions"])),
        "noisy_other_seed_differs": not np.array_equal(a["actions"][:10], c["actions"][:10]),
        "noisy_differs_from_plain": not np.array_equal(a["actions"][:10], plain["actions"][:10]),
        "actions_in_bounds": bool(np.all(np.abs(a["actions"]) <= 1.0)),
        "robosuite_only": "dm_control" not in sys.modules,
    }


if __name__ == "__main__":
    print("PROBE " + json.dumps(main()))
