"""Every task as a `gymnasium.Env`, following lerobot's env convention.

Observation: `{"pixels": {view: (H, W, 3) uint8}, "agent_pos": (state_dim,) float32}` (like
gym-aloha's `pixels_agent_pos`, always a dict of views, even for one camera). Action: `Box(-1, 1)`.
`render()` returns the first view. Each task is registered as `mvd/<CamelName>-v0`:

    import gymnasium as gym
    import mvd_pipeline.envs.gym_env  # registers the ids (or: gym.make("mvd_pipeline.envs.gym_env:mvd/LiftSingle-v0"))
    env = gym.make("mvd/PendulumDual-v0", size=64, episode_steps=100)

or directly `make_gym_env("pendulum_dual", size=64)`. Keyword arguments are those of `make_env`.
gymnasium's own TimeLimit wrapper is not used: the task's `episode_steps` sets `truncated`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mvd_pipeline.envs import TASKS, get_task_spec, make_env
from mvd_pipeline.envs.base import StepResult


def gym_id(task: str) -> str:
    """`pendulum_dual` -> `mvd/PendulumDual-v0`."""
    get_task_spec(task)
    return "mvd/" + "".join(part.capitalize() for part in task.split("_")) + "-v0"


class MultiViewGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, task: str, render_mode: str | None = "rgb_array", **make_kwargs):
        self.task = task
        self._env = make_env(task, **make_kwargs)
        spec = self._env.spec
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": spec.fps(self._env.action_repeat)}
        size = self._env.size
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict(
                    {v: spaces.Box(0, 255, shape=(size, size, 3), dtype=np.uint8) for v in self._env.views}
                ),
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(self._env.state_dim,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(self._env.action_low, self._env.action_high, dtype=np.float32)
        self._last: StepResult | None = None

    @property
    def views(self) -> tuple[str, ...]:
        return self._env.views

    def _obs(self, result: StepResult) -> dict:
        return {"pixels": dict(result.images), "agent_pos": result.state.astype(np.float32, copy=False)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._last = self._env.reset(seed=seed)
        return self._obs(self._last), dict(self._last.info)

    def step(self, action):
        self._last = self._env.step(action)
        r = self._last
        return self._obs(r), float(r.reward), bool(r.terminated), bool(r.truncated), dict(r.info)

    def render(self):
        if self._last is None:
            raise RuntimeError("call reset() before render()")
        return self._last.images[self._env.views[0]]

    def close(self):
        self._env.close()


def make_gym_env(task: str, **kwargs) -> MultiViewGymEnv:
    return MultiViewGymEnv(task, **kwargs)


def register_all() -> None:
    for task in TASKS:
        env_id = gym_id(task)
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="mvd_pipeline.envs.gym_env:MultiViewGymEnv",
                kwargs={"task": task},
            )


register_all()
