"""The gymnasium face of the tasks (lerobot's env convention), DMC tasks in this process."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import mvd_pipeline.envs.gym_env as gym_env
from mvd_pipeline.envs import TASKS


def test_every_task_is_registered():
    ids = {gym_env.gym_id(task) for task in TASKS}
    assert ids <= set(gym.registry)
    assert gym_env.gym_id("pendulum_dual") == "mvd/PendulumDual-v0"


@pytest.mark.parametrize("task", ["reacher_blind", "pendulum_dual", "pendulum_single"])
def test_observations_match_the_observation_space(task):
    env = gym.make(gym_env.gym_id(task), size=32, episode_steps=3)
    try:
        space = env.observation_space
        assert set(space["pixels"].spaces) == set(TASKS[task].default_views)
        obs, info = env.reset(seed=0)
        assert space.contains(obs)
        assert obs["agent_pos"].dtype == np.float32
        for image in obs["pixels"].values():
            assert image.shape == (32, 32, 3) and image.dtype == np.uint8
        assert env.action_space.shape == (TASKS[task].action_dim,)
        done = []
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert space.contains(obs) and isinstance(reward, float)
            done.append(truncated)
        assert done == [False, False, True]
        frame = env.render()
        assert np.array_equal(frame, obs["pixels"][TASKS[task].default_views[0]])
        assert env.metadata["render_fps"] == pytest.approx(25.0)
    finally:
        env.close()


@pytest.mark.filterwarnings("ignore:.*infinity:UserWarning", "ignore:.*alternative render modes:UserWarning")
def test_gym_env_passes_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym_env.make_gym_env("reacher_single", size=16, episode_steps=5)
    try:
        check_env(env, skip_render_check=False)  # includes: same seed -> same observation
    finally:
        env.close()


def test_views_and_seed_pass_through():
    env = gym_env.make_gym_env("pendulum_dual", views=["front"], size=16)
    try:
        a, _ = env.reset(seed=4)
        b, _ = env.reset(seed=4)
        assert list(a["pixels"]) == ["front"]
        assert np.array_equal(a["pixels"]["front"], b["pixels"]["front"])
        assert np.array_equal(a["agent_pos"], b["agent_pos"])
    finally:
        env.close()
