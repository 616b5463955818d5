"""Checks of the robosuite Lift tasks, run as a separate process by test_lift_task.py.

robosuite must never be imported into the pytest process that renders DMC (two simulators' EGL use
in one process is the trap we keep out of the tests), so the checks run here and print one JSON
line with their measurements; the test asserts on it. Run by hand: `python tests/envs/lift_probe.py`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

import mvd_pipeline  # noqa: E402,F401  (sets MUJOCO_GL before mujoco is imported)
from mvd_pipeline.envs import TASKS, make_env  # noqa: E402


def frames_of(env, seed, steps=3):
    out = [env.reset(seed=seed).images]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1, 1, env.spec.action_dim)).images)
    return out


def same(a, b):
    return all(np.array_equal(x[v], y[v]) for x, y in zip(a, b, strict=True) for v in x)


def scripted_lift(env, seed, steps=60):
    """Move to the cube, close the gripper, go up: returns (rewards, successes, images, cube_z)."""
    env.reset(seed=seed)
    rs = env._env  # the robosuite env: the probe may peek at positions to script the policy
    rewards, successes, images = [], [], []
    for t in range(steps):
        obs = rs._get_observations()
        a = np.zeros(7)
        if t < 25:
            a[:3] = np.clip((obs["cube_pos"] - obs["robot0_eef_pos"]) * 10, -1, 1)
            a[6] = -1
        elif t < 32:
            a[6] = 1
        else:
            a[2], a[6] = 0.6, 1
        r = env.step(a)
        rewards.append(r.reward)
        successes.append(r.info["success"])
        images.append(r.images)
    return rewards, successes, images, float(rs._get_observations()["cube_pos"][2])


def main() -> dict:
    report: dict = {}
    lift = make_env("lift", size=64, seed=3)
    first = lift.reset()
    report["views"] = list(lift.views)
    report["shapes"] = {v: list(im.shape) for v, im in first.images.items()}
    report["dtypes"] = {v: str(im.dtype) for v, im in first.images.items()}
    report["state_dim"] = lift.state_dim
    report["state_shape"] = list(first.state.shape)
    report["state_dtype"] = str(first.state.dtype)
    report["action_low"] = lift.action_low.tolist()
    report["action_high"] = lift.action_high.tolist()
    report["first_reward"] = first.reward
    report["views_differ"] = not np.array_equal(first.images["front"], first.images["side"])
    report["min_std"] = min(float(im.std()) for im in first.images.values())

    a = frames_of(lift, seed=11)
    b = frames_of(lift, seed=11)
    c = frames_of(lift, seed=12)
    other = make_env("lift", size=64, seed=3)  # a second env built with the same seed
    d = frames_of(other, seed=11)
    report["same_seed_same_frames"] = same(a, b)
    report["same_seed_other_env_same_frames"] = same(a, d)
    report["other_seed_differs"] = not same(a, c)
    # the constructor's seed is the first reset's seed: a fresh env's reset() = its reset(seed=3)
    fresh = make_env("lift", size=64, seed=3)
    report["constructor_seed_first_reset"] = same([first.images], [fresh.reset().images])
    fresh.close()
    other.close()

    rewards, successes, images, cube_z = scripted_lift(lift, seed=5)
    report["scripted_max_reward"] = max(rewards)
    report["scripted_first_reward"] = rewards[0]
    report["scripted_success"] = any(successes)
    report["scripted_cube_z"] = cube_z
    # the cameras see the arm move: frames at the start and at the grasp differ in both views
    report["views_change"] = {
        v: float(np.abs(images[0][v].astype(int) - images[24][v].astype(int)).mean()) for v in lift.views
    }
    lift.close()

    capped = make_env("lift_single", size=32, seed=0, episode_steps=4)
    capped.reset()
    flags = [capped.step(np.zeros(7)).truncated for _ in range(4)]
    report["single_views"] = list(capped.views)
    report["single_shape"] = list(capped.reset().images["front"].shape)
    report["truncated_flags"] = flags
    capped.close()
    capped.close()  # idempotent

    from mvd_pipeline.envs.gym_env import make_gym_env

    genv = make_gym_env("lift", episode_steps=2)
    obs, _ = genv.reset(seed=0)
    report["gym_reset_in_space"] = bool(genv.observation_space.contains(obs))
    obs, *_ = genv.step(genv.action_space.sample())
    report["gym_step_in_space"] = bool(genv.observation_space.contains(obs))
    report["gym_render_shape"] = list(genv.render().shape)
    genv.close()
    report["declared_views"] = {t: list(TASKS[t].views) for t in ("lift", "lift_single")}
    report["robosuite_only"] = "dm_control" not in sys.modules
    return report


if __name__ == "__main__":
    print("PROBE " + json.dumps(main()))
